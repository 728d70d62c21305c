"""Replay memory of uint8 frames, each frame stored once.

Every environment step writes one *entry* per game, in lockstep: entry ``t`` of game ``e``
holds the newest frame of observation s_t, the action a_t taken from it, the reward r_t and
whether s_{t+1} is terminal. The last observation of an episode is an entry of its own with
``has_action = False`` (the vector env's next-step autoreset gives it a step of its own).
Stacked observations are rebuilt at sampling time from the last ``stack`` frames, indices
clamped to the first frame of the entry's episode, the same rule as ``FrameStacker``.

``sample`` draws transitions (memory = "none"); ``sample_sequences`` draws R2D2-style
sequences (memory = "lstm"): an anchor transition t is drawn uniformly, the sequence starts
``burn_in`` steps earlier from the recurrent state the actor stored there, and those burn-in
steps carry no loss. If the episode began less than ``burn_in`` steps before t, the sequence
starts at the episode's first step from the zero state instead (exact, so no burn-in). Steps
past the end of the episode are masked, so no sequence crosses an episode boundary. Both
samplers give n-step returns by one rule (``_n_step``): a sequence is unrolled ``n - 1``
steps further so that its last loss-bearing step has a whole n-step target too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class Batch:
    """Transitions: obs/next_obs [B,K,H,W] uint8; actions, rewards, terminated, next_actions
    and next_valid (whether next_actions is an action actually taken), discount [B].

    With n-step returns ``rewards`` is the discounted sum of up to n rewards, ``next_obs`` the
    observation m <= n steps later (m < n where the episode ended first) and ``discount`` is
    γ^m, so the target is always ``rewards + discount * (1 - terminated) * Q(next_obs, a')``."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    next_obs: torch.Tensor
    next_actions: torch.Tensor
    next_valid: torch.Tensor
    discount: torch.Tensor


@dataclass
class SequenceBatch:
    """Sequences, time-major, of L = burn_in + seq_len steps unrolled n - 1 steps further:
    obs [L+n,B,K,H,W]; per step [L,B]: actions, the n-step rewards, terminated, mask
    (loss-bearing steps), next_index (where in ``obs`` the step's target bootstraps: t + m),
    next_actions / next_valid (the action taken there) and discount (γ^m); state = (h, c)
    stored at acting time for the first step, each [1,B,hidden]. With n = 1 every step
    bootstraps from the next one (m = 1)."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    mask: torch.Tensor
    next_index: torch.Tensor
    next_actions: torch.Tensor
    next_valid: torch.Tensor
    discount: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]


class ReplayBuffer:
    """Per-game ring buffers of ``capacity // num_envs`` entries each."""

    def __init__(
        self,
        num_envs: int,
        capacity: int,
        frame_shape: tuple[int, int],
        stack: int,
        *,
        hidden_size: int = 0,
        seed: int = 0,
    ):
        self.num_envs = num_envs
        self.cap = max(capacity // num_envs, stack + 2)
        self.stack = stack
        self.hidden_size = hidden_size
        e, c = num_envs, self.cap
        self.frames = np.zeros((e, c, *frame_shape), dtype=np.uint8)
        self.actions = np.zeros((e, c), dtype=np.int64)
        self.rewards = np.zeros((e, c), dtype=np.float32)
        self.terminated = np.zeros((e, c), dtype=bool)
        self.has_action = np.zeros((e, c), dtype=bool)
        self.ep_start = np.zeros((e, c), dtype=np.int64)
        if hidden_size:
            self.h = np.zeros((e, c, hidden_size), dtype=np.float32)
            self.c = np.zeros((e, c, hidden_size), dtype=np.float32)
        self.t = 0  # entries written per game (absolute index of the next entry)
        self._cur_start = np.zeros(e, dtype=np.int64)
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        """Entries held, all games together."""
        return min(self.t, self.cap) * self.num_envs

    def add(
        self,
        frames: np.ndarray,
        *,
        first: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        has_action: np.ndarray,
        state: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Write one entry per game. ``first`` marks frames that start an episode; ``state``
        is the recurrent state the actor used *entering* this step ([B,hidden] each)."""
        i = self.t % self.cap
        self._cur_start[first] = self.t
        self.frames[:, i] = frames
        self.actions[:, i] = actions
        self.rewards[:, i] = rewards
        self.terminated[:, i] = terminated
        self.has_action[:, i] = has_action
        self.ep_start[:, i] = self._cur_start
        if self.hidden_size and state is not None:
            self.h[:, i], self.c[:, i] = state
        self.t += 1

    # --- sampling ----------------------------------------------------------------------
    @staticmethod
    def entries_needed(ahead: int = 1, lo_extra: int = 0) -> int:
        """Entries per game from which ``can_sample(ahead, lo_extra)`` holds (in a buffer
        that has not wrapped)."""
        return ahead + 1 + lo_extra

    def can_sample(self, ahead: int = 1, lo_extra: int = 0) -> bool:
        """Whether each game holds entries from ``lo_extra`` (plus the frame stack) before a
        transition to ``ahead`` after it: ``ahead = n_step`` for ``sample``, ``burn_in +
        seq_len`` (with ``lo_extra = burn_in``) for ``sample_sequences``."""
        return self.t - self._oldest() >= self.entries_needed(ahead, lo_extra)

    def _oldest(self) -> int:
        """The first absolute index whose entry and frame stack are still held."""
        return max(0, self.t - self.cap + self.stack - 1)

    def _draw(self, n: int, lo_extra: int = 0, ahead: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``n`` (game, absolute index) pairs of valid transitions t whose entries from
        ``t - lo_extra`` (less the frame stack) to ``t + ahead`` are all still held."""
        if not self.can_sample(ahead, lo_extra):
            raise ValueError("replay holds too few entries to sample from")
        lo = self._oldest() + lo_extra
        hi = self.t - 1 - ahead
        envs, ts = [], []
        got = 0
        for _ in range(100):
            e = self.rng.integers(0, self.num_envs, 2 * n + 8)
            t = self.rng.integers(lo, hi + 1, 2 * n + 8)
            s, s1 = t % self.cap, (t + 1) % self.cap
            ok = self.has_action[e, s] & (self.ep_start[e, s1] == self.ep_start[e, s])
            envs.append(e[ok])
            ts.append(t[ok])
            got += int(ok.sum())
            if got >= n:
                break
        else:
            raise ValueError("replay holds no valid transition to sample")
        return np.concatenate(envs)[:n], np.concatenate(ts)[:n]

    def _stacks(self, e: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Stacked frames for entries (e, t) of any matching shape -> [..., K, H, W]."""
        offs = np.arange(-(self.stack - 1), 1)
        idx = t[..., None] + offs
        start = self.ep_start[e, t % self.cap][..., None]
        idx = np.maximum(idx, start) % self.cap
        return self.frames[e[..., None], idx]

    def _n_step(self, e: np.ndarray, t: np.ndarray, n_step: int, gamma: float):
        """n-step returns from entries (e, t) of any matching shape: the discounted sum of
        the next m <= ``n_step`` rewards, cut where the episode ends (terminal: ``done``) or
        its last observation comes (time limit); returns (return, γ^m, done, m)."""
        s = t % self.cap
        ret = np.zeros(t.shape, dtype=np.float64)
        disc = np.ones(t.shape, dtype=np.float64)
        m = np.zeros(t.shape, dtype=np.int64)
        alive = np.ones(t.shape, dtype=bool)
        done = np.zeros(t.shape, dtype=bool)
        for k in range(n_step):
            sk = (t + k) % self.cap
            if k:  # the episode goes on only through entries that took an action
                alive &= self.has_action[e, sk] & (self.ep_start[e, sk] == self.ep_start[e, s])
            ret += np.where(alive, disc * self.rewards[e, sk], 0.0)
            disc = np.where(alive, disc * gamma, disc)
            m += alive
            ended = alive & self.terminated[e, sk]
            done |= ended
            alive &= ~ended
        return ret.astype(np.float32), disc.astype(np.float32), done, m

    def sample(self, batch_size: int, n_step: int = 1, gamma: float = 0.99) -> Batch:
        """``batch_size`` transitions (s, a, R, terminal, s', a', γ^m) drawn uniformly, with
        n-step returns cut at the end of the episode (see ``Batch``)."""
        e, t = self._draw(batch_size, ahead=n_step)
        ret, disc, done, m = self._n_step(e, t, n_step, gamma)
        s1 = (t + m) % self.cap
        return Batch(
            obs=torch.from_numpy(self._stacks(e, t)),
            actions=torch.from_numpy(self.actions[e, t % self.cap]),
            rewards=torch.from_numpy(ret),
            terminated=torch.from_numpy(done),
            next_obs=torch.from_numpy(self._stacks(e, t + m)),
            next_actions=torch.from_numpy(self.actions[e, s1]),
            next_valid=torch.from_numpy(self.has_action[e, s1]),
            discount=torch.from_numpy(disc),
        )

    def sample_sequences(
        self, n_seq: int, *, burn_in: int, seq_len: int, n_step: int = 1, gamma: float = 0.99
    ) -> SequenceBatch:
        """``n_seq`` sequences of ``burn_in + seq_len`` steps (see the module docstring),
        unrolled ``n_step - 1`` steps further so that every step has its n-step target."""
        length = burn_in + seq_len
        e, anchor = self._draw(n_seq, lo_extra=burn_in, ahead=length + n_step - 1)
        ep0 = self.ep_start[e, anchor % self.cap]
        t0 = np.maximum(anchor - burn_in, ep0)
        tt = t0[None, :] + np.arange(length + n_step)[:, None]  # [L+n, B] absolute indices
        ee = np.broadcast_to(e[None, :], tt.shape)
        slot = tt % self.cap
        same = self.ep_start[ee, slot] == self.ep_start[e, t0 % self.cap][None, :]
        t_l, e_l, step_slot = tt[:length], ee[:length], slot[:length]
        past_burn_in = (t_l >= anchor[None, :]) | (t0 == ep0)[None, :]
        mask = self.has_action[e_l, step_slot] & same[:length] & same[1 : length + 1]
        mask &= past_burn_in
        ret, disc, done, m = self._n_step(e_l, t_l, n_step, gamma)
        boot_slot = (t_l + m) % self.cap
        s0 = t0 % self.cap
        h = torch.from_numpy(self.h[e, s0]).unsqueeze(0)
        c = torch.from_numpy(self.c[e, s0]).unsqueeze(0)
        return SequenceBatch(
            obs=torch.from_numpy(self._stacks(ee, tt)),
            actions=torch.from_numpy(self.actions[e_l, step_slot]),
            rewards=torch.from_numpy(ret),
            terminated=torch.from_numpy(done),
            mask=torch.from_numpy(mask),
            next_index=torch.from_numpy(np.arange(length)[:, None] + m),
            next_actions=torch.from_numpy(self.actions[e_l, boot_slot]),
            next_valid=torch.from_numpy(self.has_action[e_l, boot_slot]),
            discount=torch.from_numpy(disc),
            state=(h, c),
        )

    # --- checkpointing -----------------------------------------------------------------
    _ARRAYS = ("frames", "actions", "rewards", "terminated", "has_action", "ep_start")

    def state_dict(self) -> dict:
        """Tensors and plain values only, so ``torch.load(weights_only=True)`` reads it."""
        names = self._ARRAYS + (("h", "c") if self.hidden_size else ())
        out: dict[str, Any] = {n: torch.from_numpy(getattr(self, n).copy()) for n in names}
        out["t"] = self.t
        out["rng"] = json.dumps(self.rng.bit_generator.state)
        return out

    def load_state_dict(self, d: dict) -> None:
        names = self._ARRAYS + (("h", "c") if self.hidden_size else ())
        for n in names:
            arr = getattr(self, n)
            src = d[n].numpy()
            if src.shape != arr.shape:
                raise ValueError(f"replay {n}: shape {src.shape} does not match {arr.shape}")
            arr[...] = src
        self.t = int(d["t"])
        self.rng.bit_generator.state = json.loads(d["rng"])
