"""The agent's training loop, shared by all four methods: act, store, learn, evaluate.

No MLflow here: what the loop measures goes into ``metrics`` as records, and its whole state
(nets, optimiser, counters, RNGs, replay, evaluations) comes out of ``state_dict`` and goes
back in with ``load_state_dict``. The run around it (``pongexp.runner``) logs, checkpoints
and registers.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from pongexp.agent.env import Acting, make_env
from pongexp.agent.learner import Learner, epsilon_at, epsilon_greedy
from pongexp.agent.nets import HIDDEN, QNetwork
from pongexp.agent.play import play_net
from pongexp.agent.replay import ReplayBuffer
from pongexp.config import RunConfig
from pongexp.runtime import (
    Progress,
    TrainingDiverged,
    check_interrupted,
    native_bf16,
    resolve_device,
)
from pongexp.stats import iqm, recent_mean, smoothed

# Evaluation games during training are seeded apart from the training games and from the
# report's test games (seeds from 0), so choosing the best snapshot never sees the test set.
EVAL_SEED = 1 << 30


@dataclass
class TrainResult:
    """What a training loop did."""

    status: str = "finished"  # or "skipped" when the cell's run had already finished
    episodes: int = 0
    steps: int = 0
    updates: int = 0
    wall_seconds: float = 0.0
    rewards: list[float] = field(default_factory=list)
    evals: list[tuple[int, float]] = field(default_factory=list)  # (agent step, eval mean)


def replay_margins(cfg: RunConfig) -> tuple[int, int]:
    """``(ahead, lo_extra)`` of one sample, for ``ReplayBuffer.can_sample``: an n-step
    transition needs ``n_step`` entries after it; a sequence ``burn_in + seq_len + n_step - 1``
    after its start and ``burn_in`` before it."""
    if cfg.memory == "lstm":
        return cfg.burn_in + cfg.seq_len + cfg.n_step - 1, cfg.burn_in
    return cfg.n_step, 0


def sample_batch(buffer: ReplayBuffer, cfg: RunConfig):
    """One update's batch: ``batch_size`` n-step transitions, or ``batch_size // seq_len``
    sequences with burn-in for an LSTM (``batch_size`` counts loss-bearing steps)."""
    if cfg.memory == "lstm":
        return buffer.sample_sequences(
            max(1, cfg.batch_size // cfg.seq_len), cfg.burn_in, cfg.seq_len, cfg.n_step, cfg.gamma
        )
    return buffer.sample(cfg.batch_size, cfg.n_step, cfg.gamma)


class Trainer:
    """One cell's agent and its training loop. ``env`` defaults to Pong, ``eval_env`` (the
    games of the evaluations during training) to Pong with up to 16 games. ``on_episode(index,
    rewards)`` is called after each episode and ``on_eval(evals)`` after each evaluation
    (``evals``: every ``(agent step, mean reward)`` so far); these are the tuner's pruning
    hooks, and raising ``StopTraining`` in one ends the loop early."""

    def __init__(
        self,
        cfg: RunConfig,
        env=None,
        progress: bool = True,
        on_episode: Callable[[int, list[float]], None] | None = None,
        eval_env=None,
        on_eval: Callable[[list[tuple[int, float]]], None] | None = None,
    ):
        self.cfg = cfg
        self.env = env if env is not None else make_env(cfg)
        self.progress_enabled = progress
        self.on_episode, self.on_eval = on_episode, on_eval
        self.device = resolve_device(cfg.device)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        obs_shape = (cfg.frame_stack, *self.env.frame_shape)
        self.net = QNetwork(obs_shape, self.env.n_actions, cfg.memory).to(self.device)
        self.target = QNetwork(obs_shape, self.env.n_actions, cfg.memory).to(self.device)
        self.learner = Learner(cfg, self.net, self.target, self.device)
        if cfg.precision == "bf16" and not native_bf16(self.device):
            print(
                f"pongexp: warning: precision bf16 on a {self.device.type.upper()} without bf16 "
                'in hardware: torch emulates it, 13-16x slower than fp32; precision = "auto" '
                "picks fp32 here",
                file=sys.stderr,
            )
        self.buffer = ReplayBuffer(
            self.env.num_envs,
            cfg.replay_size,
            self.env.frame_shape,
            cfg.frame_stack,
            HIDDEN if self.net.recurrent else 0,
            seed=cfg.seed,
        )
        self.rng = np.random.default_rng(cfg.seed)
        # the state that state_dict carries
        self.steps = 0
        self.episodes = 0
        self.wall_before = 0.0
        self.update_credit = 0.0
        self.next_sync = cfg.target_update
        self.rewards: list[float] = []
        self.best: dict = {}  # register = "best": the best-evaluated snapshot so far
        self.evals: list[tuple[int, float]] = []  # (agent step, eval_reward_mean) so far
        self.metrics: list[list] = []  # [name, value, step, ms] records not yet taken
        self._eval_env, self._made_eval_env = eval_env, False
        self._measured: dict[str, list[float]] = {}  # what updates measured since the last log
        self._t_start: float | None = None  # when run() started, while it runs

    # --- state ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything a resume needs, as tensors, numbers and JSON text."""
        return {
            "net": self.net.state_dict(),
            "target": self.target.state_dict(),
            "opt": self.learner.opt.state_dict(),
            "counters": {
                "steps": self.steps,
                "episodes": self.episodes,
                "updates": self.learner.updates,
                "wall_seconds": self.wall(),
                "update_credit": self.update_credit,
                "next_sync": self.next_sync,
            },
            "rng": {
                "numpy": json.dumps(self.rng.bit_generator.state),
                "torch": torch.get_rng_state(),
                "learner": self.learner.gen.get_state(),
            },
            "replay": self.buffer.state_dict(),
            "rewards": list(self.rewards),
            "best": dict(self.best),
            "evals": [list(e) for e in self.evals],
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from a verified state (``checkpoint.load``)."""
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.learner.opt.load_state_dict(state["opt"])
        counters = state["counters"]
        self.steps, self.episodes = int(counters["steps"]), int(counters["episodes"])
        self.learner.updates = int(counters["updates"])
        self.wall_before = float(counters["wall_seconds"])
        self.update_credit = float(counters["update_credit"])
        self.next_sync = int(counters["next_sync"])
        self.rng.bit_generator.state = json.loads(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        self.learner.gen.set_state(state["rng"]["learner"])
        self.buffer.load_state_dict(state["replay"])
        self.rewards = [float(r) for r in state["rewards"]]
        self.best = dict(state.get("best") or {})
        if self.best:  # the snapshot a finished run registers: it must fit, known now
            QNetwork(self.net.obs_shape, self.net.n_actions, self.cfg.memory).load_state_dict(
                self.best["net"]
            )
        self.evals = [(int(s), float(v)) for s, v in state.get("evals") or []]

    def wall(self) -> float:
        """Seconds of training so far, across resumes (the clock runs while ``run`` does)."""
        if self._t_start is None:
            return self.wall_before
        return self.wall_before + time.monotonic() - self._t_start

    def take_metrics(self) -> list[list]:
        """The metric records since the last call, handed over."""
        taken, self.metrics = self.metrics, []
        return taken

    def net_to_register(self) -> tuple[QNetwork, dict]:
        """The net a finished run registers (``register``: final, or the best-evaluated
        snapshot), and what to add to its metadata."""
        if self.cfg.register != "best" or not self.best:
            return self.net, {"snapshot": "final", "snapshot_steps": self.steps}
        net = QNetwork(self.net.obs_shape, self.net.n_actions, self.cfg.memory)
        net.load_state_dict(self.best["net"])
        extra = {"snapshot": "best", "snapshot_steps": int(self.best["steps"])}
        return net, {**extra, "snapshot_eval_reward": float(self.best["reward"])}

    # --- evaluation during training -----------------------------------------------------
    def evaluate(self, ts: int) -> float:
        """Play ``eval_games`` greedy games with the online net on the run's own evaluation
        env; record ``eval_reward_mean`` / ``eval_reward_iqm`` at this agent step and keep the
        best snapshot (ties: the later one). Returns the mean."""
        cfg = self.cfg
        if self._eval_env is None:  # made on first use, closed at the end of the loop
            self._eval_env = make_env(cfg.replace(num_envs=min(cfg.eval_games, 16)))
            self._made_eval_env = True
        rewards = play_net(self.net, self._eval_env, cfg.eval_games, EVAL_SEED + cfg.seed)
        mean = float(rewards.mean())
        self.metrics += [
            ["eval_reward_mean", mean, self.steps, ts],
            ["eval_reward_iqm", iqm(rewards), self.steps, ts],
        ]
        self.evals.append((self.steps, mean))
        if cfg.register == "best" and (not self.best or mean >= self.best["reward"]):
            state = {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()}
            self.best = {"reward": mean, "steps": self.steps, "net": state}
        if self.on_eval is not None:
            self.on_eval(list(self.evals))
        return mean

    def last_eval(self) -> float | None:
        """The mean reward of the latest evaluation during training, if any."""
        return self.evals[-1][1] if self.evals else None

    # --- the loop ----------------------------------------------------------------------
    def budget_left(self) -> bool:
        """Whether the run goes on: episodes and agent steps left, ``stop_reward`` not reached
        (the mean of the last ``stop_window`` episodes)."""
        cfg = self.cfg
        if cfg.episodes and self.episodes >= cfg.episodes:
            return False
        if cfg.total_steps and self.steps >= cfg.total_steps:
            return False
        window = cfg.stop_window
        return not (
            len(self.rewards) >= window and recent_mean(self.rewards, window) >= cfg.stop_reward
        )

    def can_learn(self) -> bool:
        """Whether replay holds a batch: enough entries, and per game enough for one n-step
        transition (or one sequence with its burn-in)."""
        if len(self.buffer) < self.cfg.batch_size:
            return False
        return self.buffer.can_sample(*replay_margins(self.cfg))

    def run(self, between_episodes: Callable[[], None] | None = None) -> TrainResult:
        """Train until the budget is spent, from the state loaded (if any).
        ``between_episodes()`` is called after each episode while budget is left: the run
        around the loop checkpoints there."""
        cfg, env, buf, learner = self.cfg, self.env, self.buffer, self.learner
        n = env.num_envs
        self._t_start = time.monotonic()
        ts_ms = lambda: int(time.time() * 1000)  # noqa: E731
        # Each (re)start begins fresh games, seeded by how many episodes are already done.
        frames = env.reset(seed=cfg.seed * 100_003 + self.episodes * 101)
        acting = Acting(n, cfg.frame_stack, env.frame_shape)
        state = self.net.initial_state(n, self.device) if self.net.recurrent else None
        ep_ret = np.zeros(n, dtype=np.float64)
        ep_len = np.zeros(n, dtype=np.int64)
        progress = Progress(cfg.episodes, cfg.run_name, self.progress_enabled)
        next_log = (self.steps // cfg.log_every + 1) * cfg.log_every
        every = cfg.eval_every or math.inf
        next_eval = (self.steps // every + 1) * every
        sps_t, sps_steps = time.monotonic(), self.steps
        try:
            while self.budget_left():
                check_interrupted()  # a Ctrl-C or SIGTERM that Python dropped ends the loop
                eps = epsilon_at(self.steps, cfg)
                stack = acting.observe(frames)
                state = acting.carry(state)
                state_in = None
                if state is not None:  # the state entering this step, stored with its entry
                    state_in = (state[0][0].cpu().numpy(), state[1][0].cpu().numpy())
                greedy, state = learner.greedy(torch.from_numpy(stack).to(self.device), state)
                actions = epsilon_greedy(greedy.cpu().numpy(), eps, self.rng, env.n_actions)
                next_frames, rew, term, trunc = env.step(actions)
                has_action = acting.has_action
                buf.add(frames, acting.first, actions, rew, term & has_action, has_action, state_in)
                n_new = int(has_action.sum())
                self.steps += n_new
                ep_ret += rew * has_action
                ep_len += has_action
                done = acting.advance(term, trunc)
                # learn: one update per train_every agent steps, once replay holds a batch
                if self.steps >= cfg.learning_starts and self.can_learn():
                    self.update_credit += n_new / cfg.train_every
                    while self.update_credit >= 1.0:
                        self.update_credit -= 1.0
                        measured = learner.update(sample_batch(buf, cfg), eps)
                        if not math.isfinite(measured["loss"]):
                            raise TrainingDiverged(
                                f"loss became {measured['loss']} at step {self.steps}"
                            )
                        for key, value in measured.items():
                            self._measured.setdefault(key, []).append(value)
                if cfg.target_update and self.steps >= self.next_sync:
                    learner.sync_target()
                    self.next_sync = self.steps + cfg.target_update
                for e in np.flatnonzero(done):
                    self._end_episode(float(ep_ret[e]), int(ep_len[e]), ts_ms())
                    ep_ret[e], ep_len[e] = 0.0, 0
                    if not self.budget_left():
                        break
                    if between_episodes is not None:
                        between_episodes()
                if done.any() and not cfg.target_update:
                    learner.sync_target()  # the paper: θ⁻ ← θ at each episode start
                if self.steps >= next_eval:
                    self.evaluate(ts_ms())
                    next_eval = (self.steps // every + 1) * every
                if self.steps >= next_log:
                    now = time.monotonic()
                    sps = (self.steps - sps_steps) / max(now - sps_t, 1e-9)
                    sps_t, sps_steps = now, self.steps
                    self._log_interval(eps, sps, ts_ms())
                    next_log = (self.steps // cfg.log_every + 1) * cfg.log_every
                    progress.update(
                        self.episodes, smoothed(self.rewards), self.steps, sps, self.last_eval()
                    )
                frames = next_frames
            if cfg.eval_every and (not self.evals or self.evals[-1][0] != self.steps):
                self.evaluate(ts_ms())  # the final net too, unless just evaluated
        finally:
            self.wall_before, self._t_start = self.wall(), None
            progress.close()
            if self._made_eval_env:
                self._eval_env.close()
                self._eval_env, self._made_eval_env = None, False
        return TrainResult(
            episodes=self.episodes,
            steps=self.steps,
            updates=learner.updates,
            wall_seconds=self.wall(),
            rewards=list(self.rewards),
            evals=list(self.evals),
        )

    def _end_episode(self, reward: float, length: int, ts: int) -> None:
        i = self.episodes
        self.episodes += 1
        self.rewards.append(reward)
        self.metrics += [
            ["episode_reward", reward, i, ts],
            ["episode_length", length, i, ts],
            ["episode_steps", self.steps, i, ts],
            ["episode_wall_seconds", self.wall(), i, ts],
        ]
        if self.on_episode is not None:
            self.on_episode(i, self.rewards)

    def _log_interval(self, eps: float, sps: float, ts: int) -> None:
        s = self.steps
        recs = [["epsilon", eps, s, ts], ["steps_per_second", sps, s, ts]]
        if self._measured:  # each quantity the learner measured, averaged over the interval
            recs += [[key, float(np.mean(v)), s, ts] for key, v in self._measured.items()]
            recs.append(["updates", self.learner.updates, s, ts])
            self._measured = {}
        self.metrics += recs
