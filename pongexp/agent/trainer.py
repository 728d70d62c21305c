"""The training loop shared by all four methods: the agent collects and learns; the loop keeps
the schedule (evaluations, metric intervals), the clock, the progress display and the
interrupt checks, and tells its ``Callbacks``.

No MLflow here: what the loop measures goes into ``metrics`` as ``MetricRecord``s, and its
whole state comes out of ``state`` and goes back in with ``load_state``. The run around it
(``pongexp.runner``) logs, checkpoints and registers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np

from pongexp.agent.agent import Agent
from pongexp.agent.callbacks import CallbackList, Callbacks
from pongexp.agent.env import VecEnv, make_env
from pongexp.agent.nets import QNetwork
from pongexp.agent.play import play_net
from pongexp.agent.state import TrainingState
from pongexp.config import RunConfig
from pongexp.runtime import Progress, check_interrupted
from pongexp.stats import iqm, smoothed

# Evaluation games during training are seeded apart from the training games and from the
# report's test games (seeds from 0), so choosing the best snapshot never sees the test set.
EVAL_SEED = 1 << 30


class MetricRecord(NamedTuple):
    """One metric value: its name, value, step (episode index or agent step) and time (ms)."""

    name: str
    value: float
    step: int
    timestamp: int


@dataclass
class TrainResult:
    """What a training loop did."""

    status: Literal["finished", "skipped"] = "finished"  # skipped: the run had finished
    episodes: int = 0
    steps: int = 0
    updates: int = 0
    wall_seconds: float = 0.0
    rewards: list[float] = field(default_factory=list)
    evals: list[tuple[int, float]] = field(default_factory=list)  # (agent step, eval mean)


class _Every:
    """Due at the first agent step at or past each multiple of ``every`` (inf: never)."""

    def __init__(self, every: float, steps: int):
        self.every = every
        self.next = (steps // every + 1) * every

    def due(self, steps: int) -> bool:
        if steps < self.next:
            return False
        self.next = (steps // self.every + 1) * self.every
        return True


def _now_ms() -> int:
    return int(time.time() * 1000)


class Trainer:
    """One cell's agent and its training loop. ``env`` defaults to Pong, ``eval_env`` (the
    games of the evaluations during training) to Pong with up to 16 games."""

    def __init__(
        self,
        cfg: RunConfig,
        *,
        env: VecEnv | None = None,
        eval_env: VecEnv | None = None,
        progress: bool = True,
        callbacks: Iterable[Callbacks] = (),
    ):
        self.cfg = cfg
        self.agent = Agent(cfg, env if env is not None else make_env(cfg))
        self.callbacks = CallbackList(callbacks)
        self.progress_enabled = progress
        self.wall_before = 0.0  # seconds trained before this run() (resumes)
        self.best: dict = {}  # register = "best": the best-evaluated snapshot so far
        self.evals: list[tuple[int, float]] = []  # (agent step, eval_reward_mean) so far
        self.metrics: list[MetricRecord] = []  # records not yet taken
        self._eval_env, self._made_eval_env = eval_env, False
        self._measured: dict[str, list[float]] = {}  # what updates measured since the last log
        self._t_start: float | None = None  # when run() started, while it runs

    # --- the loop ------------------------------------------------------------------------
    def run(self) -> TrainResult:
        """Train until the budget is spent, from the state loaded (if any)."""
        agent, cfg, callbacks = self.agent, self.cfg, self.callbacks
        agent.start()
        evaluation = _Every(cfg.eval_every or math.inf, agent.steps)
        interval = _Every(cfg.log_every, agent.steps)
        self._rate_from = (time.monotonic(), agent.steps)
        self._t_start = time.monotonic()
        progress = Progress(cfg.episodes, cfg.run_name, self.progress_enabled)
        try:
            while agent.budget_left():
                check_interrupted()  # a Ctrl-C or SIGTERM that Python dropped ends the loop
                ended = agent.collect()
                self._measure(agent.learn(agent.updates_due()))
                for reward, length in ended:
                    self._end_episode(reward, length)
                    if not agent.budget_left():
                        break
                    callbacks.between_episodes()
                if ended and not cfg.target_update:
                    agent.learner.sync_target()  # the paper: θ⁻ ← θ at each episode start
                if evaluation.due(agent.steps):
                    self.evaluate()
                if interval.due(agent.steps):
                    self._log_interval(progress)
            if cfg.eval_every and (not self.evals or self.evals[-1][0] != agent.steps):
                self.evaluate()  # the final net too, unless just evaluated
        finally:
            self.wall_before, self._t_start = self.wall(), None
            progress.close()
            self._close_eval_env()
        return self.result()

    def result(self) -> TrainResult:
        agent = self.agent
        return TrainResult(
            episodes=agent.episodes,
            steps=agent.steps,
            updates=agent.learner.updates,
            wall_seconds=self.wall(),
            rewards=list(agent.rewards),
            evals=list(self.evals),
        )

    def _end_episode(self, reward: float, length: int) -> None:
        agent, ts = self.agent, _now_ms()
        i = agent.end_episode(reward)
        self.metrics += [
            MetricRecord("episode_reward", reward, i, ts),
            MetricRecord("episode_length", length, i, ts),
            MetricRecord("episode_steps", agent.steps, i, ts),
            MetricRecord("episode_wall_seconds", self.wall(), i, ts),
        ]
        self.callbacks.on_episode(i, agent.rewards)

    def _measure(self, measured: list[dict[str, float]]) -> None:
        for m in measured:
            for key, value in m.items():
                self._measured.setdefault(key, []).append(value)

    def _log_interval(self, progress: Progress) -> None:
        """ε, steps/s since the last interval and the mean of what each update measured."""
        agent, s, ts = self.agent, self.agent.steps, _now_ms()
        now = time.monotonic()
        sps = (s - self._rate_from[1]) / max(now - self._rate_from[0], 1e-9)
        self._rate_from = (now, s)
        recs = [MetricRecord("epsilon", agent.epsilon, s, ts)]
        recs.append(MetricRecord("steps_per_second", sps, s, ts))
        if self._measured:
            recs += [MetricRecord(k, float(np.mean(v)), s, ts) for k, v in self._measured.items()]
            recs.append(MetricRecord("updates", agent.learner.updates, s, ts))
            self._measured = {}
        self.metrics += recs
        last = self.evals[-1][1] if self.evals else None
        progress.update(agent.episodes, smoothed(agent.rewards), s, sps, last)

    # --- evaluation during training ----------------------------------------------------
    def evaluate(self) -> float:
        """Play ``eval_games`` greedy games with the online net on the run's own evaluation
        env; record ``eval_reward_mean`` / ``eval_reward_iqm`` at this agent step and keep the
        best snapshot (ties: the later one). Returns the mean."""
        cfg, net, steps, ts = self.cfg, self.agent.net, self.agent.steps, _now_ms()
        if self._eval_env is None:  # made on first use, closed at the end of the loop
            self._eval_env = make_env(cfg.replace(num_envs=min(cfg.eval_games, 16)))
            self._made_eval_env = True
        rewards = play_net(net, self._eval_env, cfg.eval_games, seed=EVAL_SEED + cfg.seed)
        mean = float(rewards.mean())
        self.metrics += [
            MetricRecord("eval_reward_mean", mean, steps, ts),
            MetricRecord("eval_reward_iqm", iqm(rewards), steps, ts),
        ]
        self.evals.append((steps, mean))
        if cfg.register == "best" and (not self.best or mean >= self.best["reward"]):
            state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
            self.best = {"reward": mean, "steps": steps, "net": state}
        self.callbacks.on_eval(list(self.evals))
        return mean

    def _close_eval_env(self) -> None:
        if self._made_eval_env:
            self._eval_env.close()  # type: ignore[union-attr]  # made above: a PongVecEnv
            self._eval_env, self._made_eval_env = None, False

    # --- state ---------------------------------------------------------------------------
    def state(self) -> TrainingState:
        """Everything a resume needs."""
        return self.agent.state(wall_seconds=self.wall(), best=self.best, evals=self.evals)

    def load_state(self, state: TrainingState) -> None:
        """Continue from a verified state (``checkpoint.load``)."""
        self.agent.load_state(state)
        self.wall_before = float(state.counters.wall_seconds)
        self.best = dict(state.best)
        if self.best:  # the snapshot a finished run registers: it must fit, known now
            net = self.agent.net
            QNetwork(net.obs_shape, net.n_actions, self.cfg.memory).load_state_dict(
                self.best["net"]
            )
        self.evals = [(int(s), float(v)) for s, v in state.evals]

    def wall(self) -> float:
        """Seconds of training so far, across resumes (the clock runs while ``run`` does)."""
        if self._t_start is None:
            return self.wall_before
        return self.wall_before + time.monotonic() - self._t_start

    def take_metrics(self) -> list[MetricRecord]:
        """The metric records since the last call, handed over."""
        taken, self.metrics = self.metrics, []
        return taken

    def net_to_register(self) -> tuple[QNetwork, dict]:
        """The net a finished run registers (``register``: final, or the best-evaluated
        snapshot), and what to add to its metadata."""
        net, steps = self.agent.net, self.agent.steps
        if self.cfg.register != "best" or not self.best:
            return net, {"snapshot": "final", "snapshot_steps": steps}
        best = QNetwork(net.obs_shape, net.n_actions, self.cfg.memory)
        best.load_state_dict(self.best["net"])
        extra = {"snapshot": "best", "snapshot_steps": int(self.best["steps"])}
        return best, {**extra, "snapshot_eval_reward": float(self.best["reward"])}
