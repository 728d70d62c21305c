"""TD targets, loss and optimisation: one learner for all four methods.

``algorithm`` changes only the bootstrap action a' (``next_actions``); ``memory`` changes only
how a batch is unrolled (``_q_transitions`` vs ``_q_sequences``).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import torch.nn.functional as F

from pongexp.agent.nets import QNetwork
from pongexp.agent.replay import Batch, SequenceBatch
from pongexp.config import RunConfig
from pongexp.runtime import resolve_precision


def epsilon_at(step: int, cfg: RunConfig) -> float:
    """Linear ε schedule from ``eps_start`` to ``eps_end`` over ``eps_decay_steps`` agent steps."""
    frac = min(1.0, step / cfg.eps_decay_steps)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def next_actions(
    q_next: torch.Tensor,
    algorithm: str,
    epsilon: float,
    generator: torch.Generator | None = None,
    stored: torch.Tensor | None = None,
    stored_valid: torch.Tensor | None = None,
    sarsa_next_action: str = "epsilon_greedy",
) -> torch.Tensor:
    """The bootstrap action a' for each row of ``q_next`` ([..., A]).

    dqn: argmax. sarsa / epsilon_greedy: ε-greedy over ``q_next`` at update time (the paper's
    Algorithm 2). sarsa / stored: the action actually taken in s' (greedy where none was).
    """
    greedy = q_next.argmax(-1)
    if algorithm == "dqn":
        return greedy
    if sarsa_next_action == "stored":
        return torch.where(stored_valid, stored, greedy)
    shape, n = greedy.shape, q_next.shape[-1]
    explore = torch.rand(shape, generator=generator) < epsilon
    random = torch.randint(0, n, shape, generator=generator)
    return torch.where(explore.to(greedy.device), random.to(greedy.device), greedy)


def td_targets(
    q_next: torch.Tensor,
    a_next: torch.Tensor,
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float | torch.Tensor,
) -> torch.Tensor:
    """y = r + γ (1 - terminal) Q(s', a'); ``gamma`` may be a per-sample γ^m (n-step)."""
    v = q_next.gather(-1, a_next.unsqueeze(-1)).squeeze(-1)
    return rewards + gamma * (~terminated).float() * v


def td_loss(q_sa: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None, kind: str):
    """Mean squared (paper) or Huber error over the unmasked elements."""
    fn = F.mse_loss if kind == "mse" else F.smooth_l1_loss
    err = fn(q_sa, y, reduction="none")
    if mask is None:
        return err.mean()
    m = mask.float()
    return (err * m).sum() / m.sum().clamp_min(1.0)


def epsilon_greedy(
    greedy: np.ndarray, eps: float, rng: np.random.Generator, n_actions: int
) -> np.ndarray:
    """``greedy`` with each entry replaced, with probability ``eps``, by a uniform action."""
    explore = rng.random(len(greedy)) < eps
    if explore.any():
        greedy = greedy.copy()
        greedy[explore] = rng.integers(0, n_actions, int(explore.sum()))
    return greedy


class Learner:
    """Online and target nets, Adam, and one update step from a replay batch."""

    def __init__(self, cfg: RunConfig, net: QNetwork, target: QNetwork, device: torch.device):
        self.cfg = cfg
        self.net, self.target = net, target
        self.device = device
        self.precision = resolve_precision(cfg.precision, device)  # "fp32" or "bf16"
        self.opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.updates = 0
        self._compiled: dict[torch.nn.Module, torch.nn.Module] = {}
        self.sync_target()

    def sync_target(self) -> None:
        """θ⁻ ← θ."""
        self.target.load_state_dict(self.net.state_dict())

    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def greedy(self, obs: torch.Tensor, state=None):
        """Greedy actions [B] of the online net for one step of stacked uint8 observations
        [B,C,H,W], in the run's precision; an LSTM's state goes in and comes back."""
        with torch.no_grad(), self._autocast():
            if self.net.recurrent:
                q, state = self.net(obs.unsqueeze(0), state)
                q = q[0]
            else:
                q = self.net(obs)
        return q.argmax(1), state

    def _forward(self, net: torch.nn.Module, *args):
        """``net(*args)``, through one torch.compile'd graph per net when ``cfg.compile``; the
        graph reads the net's parameters in place, so ``sync_target`` and checkpoint loads
        reach it."""
        if not self.cfg.compile:
            return net(*args)
        if net not in self._compiled:
            self._compiled[net] = torch.compile(net, dynamic=False)
        return self._compiled[net](*args)

    def _q_transitions(self, b: Batch):
        with self._autocast():
            q = self._forward(self.net, b.obs)
            with torch.no_grad():
                q_next = self._forward(self.target, b.next_obs)
        q_sa = q.float().gather(1, b.actions.unsqueeze(1)).squeeze(1)
        return q_sa, q_next.float(), None

    def _q_sequences(self, b: SequenceBatch):
        length = b.actions.shape[0]
        with self._autocast():
            with torch.no_grad():
                q_t, _ = self._forward(self.target, b.obs, b.state)  # [L+n,B,A]
            # burn-in steps are masked in the loss
            q, _ = self._forward(self.net, b.obs[:length], b.state)
        q_sa = q.float().gather(-1, b.actions.unsqueeze(-1)).squeeze(-1)
        index = b.next_index.unsqueeze(-1).expand(-1, -1, q_t.shape[-1])
        q_next = q_t.gather(0, index)  # Q_target at step t + m of each step t
        return q_sa, q_next.float(), b.mask

    def q_values(self, batch: Batch | SequenceBatch):
        """(Q(s, a) of the online net, Q_target at each sample's bootstrap observation, loss
        mask or None) for a replay batch; ``memory`` decides only how it is unrolled."""
        if isinstance(batch, SequenceBatch):
            return self._q_sequences(batch)
        return self._q_transitions(batch)

    def td_target(self, q_next: torch.Tensor, b: Batch | SequenceBatch, epsilon: float):
        """y = r + γ^m (1 - terminal) Q_target(s', a') for a replay batch, a' by the
        algorithm's rule (``next_actions``)."""
        a_next = next_actions(
            q_next,
            self.cfg.algorithm,
            epsilon,
            self.gen,
            b.next_actions,
            b.next_valid,
            self.cfg.sarsa_next_action,
        )
        return td_targets(q_next, a_next, b.rewards, b.terminated, b.discount)

    def update(self, batch: Batch | SequenceBatch, epsilon: float) -> dict[str, float]:
        """One gradient step; returns what it measured by name: ``loss`` and ``q_mean`` (the
        mean Q of the taken actions)."""
        b = _to_device(batch, self.device)
        q_sa, q_next, mask = self.q_values(b)
        y = self.td_target(q_next, b, epsilon)
        loss = td_loss(q_sa, y, mask, self.cfg.loss)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.updates += 1
        return {"loss": loss.item(), "q_mean": q_sa.detach().mean().item()}


def _to_device(b, device: torch.device):
    if device.type == "cpu":
        return b
    out = {}
    for k, v in vars(b).items():
        if isinstance(v, tuple):
            out[k] = tuple(x.to(device, non_blocking=True) for x in v)
        else:
            out[k] = v.to(device, non_blocking=True)
    return type(b)(**out)
