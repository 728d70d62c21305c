"""The training loop shared by all four methods: act, store, learn, log, checkpoint, resume."""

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
from pongexp.agent.replay import ReplayBuffer
from pongexp.config import RunConfig
from pongexp.runtime import (
    Progress,
    StopTraining,
    Terminated,
    TrainingDiverged,
    cpu_name,
    native_bf16,
    resolve_device,
    stop_signals,
    uninterrupted,
)
from pongexp.stats import recent_mean, smoothed
from pongexp.tracking import checkpoint

# Evaluation games during training are seeded apart from the training games and from the
# report's test games (seeds from 0), so choosing the best snapshot never sees the test set.
EVAL_SEED = 1 << 30


@dataclass
class TrainResult:
    """What a call to ``train`` did."""

    status: str  # "finished", or "skipped" when the cell's run had already finished
    run_id: str = ""
    episodes: int = 0
    steps: int = 0
    updates: int = 0
    wall_seconds: float = 0.0
    rewards: list[float] = field(default_factory=list)
    evals: list[tuple[int, float]] = field(default_factory=list)  # (agent step, eval mean)
    model_version: str | None = None
    resumed_from: int | None = None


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
    """One run of one cell. ``env`` defaults to Pong, ``eval_env`` (the games of the
    evaluations during training) to Pong with up to 16 games; ``tracker`` (a RunTracker) may
    be None to train without MLflow. ``on_episode(index, rewards)`` is called after each
    episode and ``on_eval(evals)`` after each evaluation during training (``evals``: every
    ``(agent step, mean reward)`` so far); these are the tuner's pruning hooks, and raising
    ``StopTraining`` in one ends the run early."""

    def __init__(
        self,
        cfg: RunConfig,
        env=None,
        tracker=None,
        progress: bool = True,
        on_episode: Callable[[int, list[float]], None] | None = None,
        eval_env=None,
        on_eval: Callable[[list[tuple[int, float]]], None] | None = None,
    ):
        self.cfg = cfg
        self.env = env if env is not None else make_env(cfg)
        self.tracker = tracker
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
        # counters that a checkpoint carries
        self.steps = 0
        self.episodes = 0
        self.wall_before = 0.0
        self.update_credit = 0.0
        self.next_sync = cfg.target_update
        self.rewards: list[float] = []
        self.best: dict = {}  # register = "best": the best-evaluated snapshot so far
        self.evals: list[tuple[int, float]] = []  # (agent step, eval_reward_mean) so far
        self._eval_env, self._made_eval_env = eval_env, False
        self.pending: list[list] = []  # metric records not yet confirmed in MLflow
        self._checkpointed_at = time.monotonic()  # when the last checkpoint was taken
        self._measured: dict[str, list[float]] = {}  # what updates measured since the last log

    # --- checkpoint --------------------------------------------------------------------
    def _training_state(self, wall: float) -> dict:
        return checkpoint.training_state(
            self.cfg.config_hash,
            net=self.net.state_dict(),
            target=self.target.state_dict(),
            opt=self.learner.opt.state_dict(),
            counters={
                "steps": self.steps,
                "episodes": self.episodes,
                "updates": self.learner.updates,
                "wall_seconds": wall,
                "update_credit": self.update_credit,
                "next_sync": self.next_sync,
            },
            rng={
                "numpy": json.dumps(self.rng.bit_generator.state),
                "torch": torch.get_rng_state(),
                "learner": self.learner.gen.get_state(),
            },
            replay=self.buffer.state_dict(),
            rewards=list(self.rewards),
            pending=list(self.pending),
            best=dict(self.best),
            evals=[list(e) for e in self.evals],
        )

    def _restore(self, state: dict) -> None:
        """Continue from a verified checkpoint (``checkpoint.load``)."""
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
        self.pending = [list(r) for r in state["pending"]]
        self.best = dict(state.get("best") or {})
        self.evals = [(int(s), float(v)) for s, v in state.get("evals") or []]

    def flush_metrics(self) -> None:
        """Log the metric records held since the last checkpoint to the run."""
        if self.tracker is not None and self.tracker.run_id and self.pending:
            self.tracker.log_records([tuple(r) for r in self.pending])
        self.pending = []

    def _checkpoint(self, wall: float) -> None:
        if self.tracker is None:
            return
        state = self._training_state(wall)
        with uninterrupted():  # the checkpoint and the metrics it covers go in whole
            checkpoint.save(self.tracker.client, self.tracker.run_id, state, self.episodes)
            self._checkpointed_at = time.monotonic()
            self.flush_metrics()
            smooth = smoothed(self.rewards)
            self.tracker.set_tags(
                {"pongexp.progress": f"episode {self.episodes}, reward(ewma) {smooth:+.2f}"}
            )

    @uninterrupted()
    def _finish(self, result: TrainResult, wall: float) -> None:
        """The last checkpoint, the registered model and status FINISHED, done whole."""
        self._checkpoint(wall)
        totals = {
            "total_steps": self.steps,
            "total_episodes": self.episodes,
            "wall_seconds": wall,
            "total_updates": self.learner.updates,
        }
        if self.cfg.register_model:
            from pongexp.tracking.registry import log_policy, policy_meta

            net, snapshot = self._net_to_register()
            meta = {**policy_meta(self.cfg, self.env.frame_shape, self.env.n_actions), **snapshot}
            result.model_version = log_policy(self.tracker, net, meta)
        self.tracker.finish(totals)

    # --- acting ------------------------------------------------------------------------
    def _act(self, stack: np.ndarray, state, eps: float):
        greedy, state = self.learner.greedy(torch.from_numpy(stack).to(self.device), state)
        return epsilon_greedy(greedy.cpu().numpy(), eps, self.rng, self.env.n_actions), state

    def can_learn(self) -> bool:
        """Whether replay holds a batch: enough entries, and per game enough for one n-step
        transition (or one sequence with its burn-in)."""
        if len(self.buffer) < self.cfg.batch_size:
            return False
        return self.buffer.can_sample(*replay_margins(self.cfg))

    def _learn(self, n_new: int, eps: float) -> None:
        cfg = self.cfg
        if self.steps < cfg.learning_starts or not self.can_learn():
            return
        self.update_credit += n_new / cfg.train_every
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            measured = self.learner.update(sample_batch(self.buffer, cfg), eps)
            if not math.isfinite(measured["loss"]):
                raise TrainingDiverged(f"loss became {measured['loss']} at step {self.steps}")
            for key, value in measured.items():
                self._measured.setdefault(key, []).append(value)

    # --- evaluation during training -----------------------------------------------------
    def evaluate(self, ts: int) -> float:
        """Play ``eval_games`` greedy games with the online net on the run's own evaluation
        env; log ``eval_reward_mean`` / ``eval_reward_iqm`` at this agent step and keep the
        best snapshot (ties: the later one). Returns the mean."""
        from pongexp.agent.play import play_net
        from pongexp.stats import iqm

        cfg = self.cfg
        if self._eval_env is None:  # made on first use, closed at the end of the loop
            self._eval_env = make_env(cfg.replace(num_envs=min(cfg.eval_games, 16)))
            self._made_eval_env = True
        rewards = play_net(self.net, self._eval_env, cfg.eval_games, EVAL_SEED + cfg.seed)
        mean = float(rewards.mean())
        self.pending += [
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

    def _net_to_register(self) -> tuple[QNetwork, dict]:
        """The net a finished run registers, and what to add to its metadata."""
        if self.cfg.register != "best" or not self.best:
            return self.net, {"snapshot": "final", "snapshot_steps": self.steps}
        net = QNetwork(self.net.obs_shape, self.net.n_actions, self.cfg.memory)
        net.load_state_dict(self.best["net"])
        extra = {"snapshot": "best", "snapshot_steps": int(self.best["steps"])}
        return net, {**extra, "snapshot_eval_reward": float(self.best["reward"])}

    # --- the loop ----------------------------------------------------------------------
    def run(self) -> TrainResult:
        """Train until the budget is spent; resume first if the cell's run has a checkpoint.

        Ctrl-C and SIGTERM end the run KILLED (``pongexp.stopped``), a failure ends it FAILED
        (``pongexp.failure``); either way its last checkpoint is kept for a resume."""
        with stop_signals():
            result = TrainResult(status="finished")
            try:
                if self.tracker is not None and not self._open(result):
                    return result
                self._loop(result)
            except StopTraining as e:
                self.flush_metrics()  # the run ends here for good: keep its curve
                if self.tracker is not None:
                    self.tracker.stop(str(e))
                raise
            except KeyboardInterrupt as e:  # metrics since the checkpoint are redone on resume
                if self.tracker is not None and self.tracker.started:
                    self.tracker.stop(str(e) if isinstance(e, Terminated) else "interrupted")
                raise
            except Exception as e:  # a run not yet started (a bad checkpoint) is left as it was
                if self.tracker is not None and self.tracker.started:
                    self.tracker.fail(f"{type(e).__name__}: {e}")
                raise
            finally:
                if self.tracker is not None:  # the cell is free for another process
                    self.tracker.release()
            return result

    @uninterrupted()
    def _open(self, result: TrainResult) -> bool:
        """Find the cell's run and start it, restored from its checkpoint when it has one
        (read and verified before the run is touched). False if it had finished already.
        Done whole: Ctrl-C waits for it (seconds, for a large checkpoint), then stops the
        run it started."""
        status = self.tracker.find()
        result.run_id = self.tracker.run_id
        if status == "finished":
            result.status = "skipped"
            return False
        state = None
        if status == "resume":
            state = checkpoint.load(self.tracker.client, self.tracker.run_id, self.cfg.config_hash)
        self.tracker.start()
        result.run_id = self.tracker.run_id
        self._tag_compute()
        if state is not None:
            self._restore(state)
            result.resumed_from = self.episodes
        return True

    def _tag_compute(self) -> None:
        """Tag how this run computes: its torch thread count (``pongexp.torch_threads``),
        precision (``pongexp.precision``, ``auto`` resolved) and CPU (``pongexp.cpu``); a
        resume that differs appends its value (``2, then 1``). With the seed they decide the
        run bit for bit: kernels split their sums by thread, so another count rounds
        differently from the first update on and the run takes its own course."""
        now = {
            "pongexp.torch_threads": str(torch.get_num_threads()),
            "pongexp.precision": self.learner.precision,
            "pongexp.cpu": cpu_name(),
        }
        tags = self.tracker.client.get_run(self.tracker.run_id).data.tags
        changed = {}
        for key, value in now.items():
            before = tags.get(key)
            if before is None or before.rsplit(", then ", 1)[-1] != value:
                changed[key] = value if before is None else f"{before}, then {value}"
        if changed:
            self.tracker.set_tags(changed)

    def _budget_left(self) -> bool:
        cfg = self.cfg
        if cfg.episodes and self.episodes >= cfg.episodes:
            return False
        if cfg.total_steps and self.steps >= cfg.total_steps:
            return False
        return not self.reached_stop_reward()

    def reached_stop_reward(self) -> bool:
        """Whether the mean of the last ``stop_window`` episodes reached ``stop_reward``."""
        window = self.cfg.stop_window
        return (
            len(self.rewards) >= window
            and recent_mean(self.rewards, window) >= self.cfg.stop_reward
        )

    def _loop(self, result: TrainResult) -> None:
        cfg, env, buf = self.cfg, self.env, self.buffer
        n = env.num_envs
        t_start = time.monotonic()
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
            while self._budget_left():
                eps = epsilon_at(self.steps, cfg)
                stack = acting.observe(frames)
                state_in = None
                if state is not None:
                    keep = torch.from_numpy(~acting.first).to(self.device).float().view(1, n, 1)
                    state = (state[0] * keep, state[1] * keep)
                    state_in = (state[0][0].cpu().numpy(), state[1][0].cpu().numpy())
                actions, state = self._act(stack, state, eps)
                next_frames, rew, term, trunc = env.step(actions)
                has_action = acting.has_action
                buf.add(frames, acting.first, actions, rew, term & has_action, has_action, state_in)
                n_new = int(has_action.sum())
                self.steps += n_new
                ep_ret += rew * has_action
                ep_len += has_action
                done = acting.advance(term, trunc)
                self._learn(n_new, eps)
                if cfg.target_update and self.steps >= self.next_sync:
                    self.learner.sync_target()
                    self.next_sync = self.steps + cfg.target_update
                for e in np.flatnonzero(done):
                    self._end_episode(float(ep_ret[e]), int(ep_len[e]), t_start, ts_ms())
                    ep_ret[e], ep_len[e] = 0.0, 0
                    if not self._budget_left():
                        break
                if done.any() and not cfg.target_update:
                    self.learner.sync_target()  # the paper: θ⁻ ← θ at each episode start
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
            progress.close()
            if self._made_eval_env:
                self._eval_env.close()
                self._eval_env, self._made_eval_env = None, False
        wall = self.wall_before + time.monotonic() - t_start
        if self.tracker is not None:
            self._finish(result, wall)
        result.episodes, result.steps = self.episodes, self.steps
        result.updates, result.wall_seconds = self.learner.updates, wall
        result.rewards = list(self.rewards)
        result.evals = list(self.evals)

    def _end_episode(self, reward: float, length: int, t_start: float, ts: int) -> None:
        i = self.episodes
        self.episodes += 1
        self.rewards.append(reward)
        wall = self.wall_before + time.monotonic() - t_start
        self.pending += [
            ["episode_reward", reward, i, ts],
            ["episode_length", length, i, ts],
            ["episode_steps", self.steps, i, ts],
            ["episode_wall_seconds", wall, i, ts],
        ]
        if self.on_episode is not None:
            self.on_episode(i, self.rewards)
        if self._checkpoint_due() and self._budget_left():
            self._checkpoint(wall)

    def _checkpoint_due(self) -> bool:
        """Every ``checkpoint_every`` episodes, or ``checkpoint_minutes`` after the last one."""
        minutes = self.cfg.checkpoint_minutes
        late = minutes > 0 and time.monotonic() - self._checkpointed_at >= 60 * minutes
        return late or self.episodes % self.cfg.checkpoint_every == 0

    def _log_interval(self, eps: float, sps: float, ts: int) -> None:
        s = self.steps
        recs = [["epsilon", eps, s, ts], ["steps_per_second", sps, s, ts]]
        if self._measured:  # each quantity the learner measured, averaged over the interval
            recs += [[key, float(np.mean(v)), s, ts] for key, v in self._measured.items()]
            recs.append(["updates", self.learner.updates, s, ts])
            self._measured = {}
        self.pending += recs


def train(cfg: RunConfig, tracking_uri: str | None = None, progress: bool = True, **kw):
    """Train one cell with MLflow tracking; see ``Trainer``."""
    from pongexp.tracking.store import RunTracker

    tracker = RunTracker(cfg, tracking_uri)
    return Trainer(cfg, tracker=tracker, progress=progress, **kw).run()
