"""TD targets, loss and optimisation: one learner for all four methods.

``algorithm`` changes only the bootstrap action a' (``next_actions``); ``memory`` changes only
how a batch is unrolled (``transition_loss`` vs ``sequence_loss``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

from pongexp.agent.actor import LSTMState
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
    *,
    epsilon: float,
    generator: torch.Generator | None = None,
    stored: torch.Tensor | None = None,
    stored_valid: torch.Tensor | None = None,
    rule: str = "epsilon_greedy",
) -> torch.Tensor:
    """The bootstrap action a' for each row of ``q_next`` ([..., A]).

    dqn: argmax. sarsa with ``rule`` epsilon_greedy: ε-greedy over ``q_next`` at update time
    (the paper's Algorithm 2); with ``rule`` stored: the action actually taken in s' (greedy
    where none was).
    """
    greedy = q_next.argmax(-1)
    if algorithm == "dqn":
        return greedy
    if rule == "stored":
        assert stored is not None and stored_valid is not None
        return torch.where(stored_valid, stored, greedy)
    shape, n = greedy.shape, q_next.shape[-1]
    explore = torch.rand(shape, generator=generator) < epsilon
    random = torch.randint(0, n, shape, generator=generator)
    return torch.where(explore.to(greedy.device), random.to(greedy.device), greedy)


def td_targets(
    q_next: torch.Tensor,
    a_next: torch.Tensor,
    *,
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float | torch.Tensor,
) -> torch.Tensor:
    """y = r + γ (1 - terminal) Q(s', a'); ``gamma`` may be a per-sample γ^m (n-step)."""
    v = q_next.gather(-1, a_next.unsqueeze(-1)).squeeze(-1)
    return rewards + gamma * (~terminated).float() * v


def td_loss(
    q_sa: torch.Tensor, y: torch.Tensor, *, mask: torch.Tensor | None = None, kind: str = "mse"
) -> torch.Tensor:
    """Mean squared (paper) or Huber error over the unmasked elements."""
    fn = F.mse_loss if kind == "mse" else F.smooth_l1_loss
    err = fn(q_sa, y, reduction="none")
    if mask is None:
        return err.mean()
    m = mask.float()
    return (err * m).sum() / m.sum().clamp_min(1.0)


class TDTerms(NamedTuple):
    """One update's loss and its terms: Q(s, a) of the online net, Q_target at each sample's
    bootstrap observation ([..., A]) and the TD target y."""

    loss: torch.Tensor
    q_sa: torch.Tensor
    q_next: torch.Tensor
    y: torch.Tensor


class Learner:
    """Online and target nets, Adam, and one update step from a replay batch."""

    def __init__(self, cfg: RunConfig, net: QNetwork, target: QNetwork, *, device: torch.device):
        self.cfg = cfg
        self.net, self.target = net, target
        self.device = device
        self.precision = resolve_precision(cfg.precision, device)  # "fp32" or "bf16"
        self.opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.updates = 0
        self._compiled: dict[torch.nn.Module, Callable[..., Any]] = {}
        self.sync_target()

    def sync_target(self) -> None:
        """θ⁻ ← θ."""
        self.target.load_state_dict(self.net.state_dict())

    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def acting_q(self, obs: torch.Tensor, state: LSTMState | None = None):
        """Q-values [B, A] of the online net for one step of stacked uint8 observations
        [B,C,H,W], in the run's precision; an LSTM's state goes in and comes back."""
        with torch.no_grad(), self._autocast():
            if self.net.recurrent:
                q, state = self.net(obs.unsqueeze(0), state)
                return q[0], state
            return self.net(obs), state

    def _forward(self, net: torch.nn.Module, *args):
        """``net(*args)``, through one torch.compile'd graph per net when ``cfg.compile``; the
        graph reads the net's parameters in place, so ``sync_target`` and checkpoint loads
        reach it."""
        if not self.cfg.compile:
            return net(*args)
        if net not in self._compiled:
            self._compiled[net] = torch.compile(net, dynamic=False)
        return self._compiled[net](*args)

    def _bootstrap_actions(
        self, q_next: torch.Tensor, b: Batch | SequenceBatch, epsilon: float
    ) -> torch.Tensor:
        """a' of each sample by the algorithm's rule (``next_actions``)."""
        cfg = self.cfg
        return next_actions(
            q_next,
            cfg.algorithm,
            epsilon=epsilon,
            generator=self.gen,
            stored=b.next_actions,
            stored_valid=b.next_valid,
            rule=cfg.sarsa_next_action,
        )

    def transition_loss(self, b: Batch, epsilon: float) -> TDTerms:
        """The TD loss of a batch of n-step transitions (memory = "none")."""
        cfg = self.cfg
        with self._autocast():
            q = self._forward(self.net, b.obs)  # [B, A]
            with torch.no_grad():
                q_next = self._forward(self.target, b.next_obs).float()  # Q_target(s_{t+m})
        q_sa = q.float().gather(1, b.actions.unsqueeze(1)).squeeze(1)
        a_next = self._bootstrap_actions(q_next, b, epsilon)
        # y = R + γ^m (1 - terminal) Q_target(s_{t+m}, a')
        y = td_targets(q_next, a_next, rewards=b.rewards, terminated=b.terminated, gamma=b.discount)
        return TDTerms(td_loss(q_sa, y, kind=cfg.loss), q_sa, q_next, y)

    def sequence_loss(self, b: SequenceBatch, epsilon: float) -> TDTerms:
        """The TD loss of a batch of sequences (memory = "lstm"), burn-in steps masked."""
        cfg = self.cfg
        length = b.actions.shape[0]  # L = burn_in + seq_len steps; obs is unrolled n further
        with self._autocast():
            with torch.no_grad():
                q_t, _ = self._forward(self.target, b.obs, b.state)  # [L + n, B, A]
            q, _ = self._forward(self.net, b.obs[:length], b.state)  # [L, B, A]
        q_sa = q.float().gather(-1, b.actions.unsqueeze(-1)).squeeze(-1)
        index = b.next_index.unsqueeze(-1).expand(-1, -1, q_t.shape[-1])
        q_next = q_t.gather(0, index).float()  # Q_target at step t + m of each step t
        a_next = self._bootstrap_actions(q_next, b, epsilon)
        # y = R + γ^m (1 - terminal) Q_target(s_{t+m}, a'), the loss only where b.mask
        y = td_targets(q_next, a_next, rewards=b.rewards, terminated=b.terminated, gamma=b.discount)
        return TDTerms(td_loss(q_sa, y, mask=b.mask, kind=cfg.loss), q_sa, q_next, y)

    def td_terms(self, batch: Batch | SequenceBatch, epsilon: float) -> TDTerms:
        """The loss of a replay batch: ``memory`` decides only how it is unrolled."""
        if isinstance(batch, SequenceBatch):
            return self.sequence_loss(batch, epsilon)
        return self.transition_loss(batch, epsilon)

    def update(self, batch: Batch | SequenceBatch, epsilon: float) -> dict[str, float]:
        """One gradient step; returns what it measured by name: ``loss`` and ``q_mean`` (the
        mean Q of the taken actions)."""
        loss, q_sa, _, _ = self.td_terms(_to_device(batch, self.device), epsilon)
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
