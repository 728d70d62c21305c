"""One cell's MLflow run around the agent's training loop (``agent.trainer``): find or resume
the run, checkpoint between episodes with the metrics since the last checkpoint, register the
trained model, and end the run FINISHED, KILLED or FAILED."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import torch

from pongexp.agent.callbacks import Callbacks
from pongexp.agent.state import TrainingState
from pongexp.agent.trainer import MetricRecord, Trainer, TrainResult
from pongexp.config import RunConfig
from pongexp.runtime import StopTraining, Terminated, cpu_name, stop_signals, uninterrupted
from pongexp.stats import smoothed
from pongexp.tracking import checkpoint
from pongexp.tracking.run import RunTracker


@dataclass
class RunResult(TrainResult):
    """What a call to ``Runner.run`` did: the loop's result and the run's."""

    run_id: str = ""
    model_version: str | None = None
    resumed_from: int | None = None  # episodes done when the run resumed


class Runner(Callbacks):
    """The run of one cell: ``tracker`` (a RunTracker) owns the MLflow run, and
    ``Trainer(cfg, **trainer_args)`` trains (``runner.trainer``; ``env``, ``eval_env``,
    ``progress``). ``callbacks`` watch the loop, and the runner is one of them: it checkpoints
    between episodes. Their ``on_resume`` is called once when the run resumes from a
    checkpoint, with the episodes it holds (a progress display starts there, not at 0)."""

    def __init__(
        self,
        cfg: RunConfig,
        tracker: RunTracker,
        *,
        callbacks: Iterable[Callbacks] = (),
        **trainer_args: Any,
    ):
        self.cfg, self.tracker = cfg, tracker
        self.trainer = Trainer(cfg, callbacks=[*callbacks, self], **trainer_args)
        self.pending: list[MetricRecord] = []  # metric records not yet confirmed in MLflow
        self._checkpointed_at = time.monotonic()

    def run(self) -> RunResult:
        """Train until the budget is spent; resume first if the cell's run has a checkpoint.

        Ctrl-C and SIGTERM end the run KILLED (``pongexp.stopped``), a failure ends it FAILED
        (``pongexp.failure``); either way its last checkpoint is kept for a resume."""
        with stop_signals():
            result = RunResult()
            try:
                if not self._open(result):
                    return result
                trained = self.trainer.run()
                self._finish(result)
                result = replace(result, **vars(trained))
            except StopTraining as e:
                self.flush_metrics()  # the run ends here for good: keep its curve
                self.tracker.stop(str(e))
                raise
            except KeyboardInterrupt as e:  # metrics since the checkpoint are redone on resume
                if self.tracker.started:
                    self.tracker.stop(str(e) if isinstance(e, Terminated) else "interrupted")
                raise
            except Exception as e:  # a run not yet started (a bad checkpoint) is left as it was
                if self.tracker.started:
                    self.tracker.fail(f"{type(e).__name__}: {e}")
                raise
            finally:
                self.tracker.release()  # the cell is free for another process
            return result

    @uninterrupted()
    def _open(self, result: RunResult) -> bool:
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
            if state is None:  # only a run that never checkpointed starts from episode 0
                checkpoint.check_never_checkpointed(self.tracker.client, self.tracker.run_id)
            else:
                self._restore(state)
        self.tracker.start()
        result.run_id = self.tracker.run_id
        self._tag_compute()
        if state is not None:
            agent = self.trainer.agent
            result.resumed_from = agent.episodes
            self.trainer.callbacks.on_resume(agent.episodes, list(agent.rewards))
        return True

    def _restore(self, state: dict) -> None:
        """Load ``state`` into the trainer before the run is touched: a checkpoint whose nets,
        optimiser or replay do not fit this run's (a missing key, another shape) is a one-line
        CheckpointError, and the run keeps its status."""
        try:
            self.trainer.load_state(TrainingState.from_dict(state))
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            raise checkpoint.CheckpointError(
                f"checkpoint of run {self.tracker.run_id} does not fit this run: "
                f"{' '.join(str(e).split())[:300] or type(e).__name__}"
            ) from None
        self.pending = [MetricRecord(*r) for r in state["pending"]]

    def _tag_compute(self) -> None:
        """Tag how this run computes: its torch thread count (``pongexp.torch_threads``),
        precision (``pongexp.precision``, ``auto`` resolved) and CPU (``pongexp.cpu``); a
        resume that differs appends its value (``2, then 1``). With the seed they decide the
        run bit for bit: kernels split their sums by thread, so another count rounds
        differently from the first update on and the run takes its own course."""
        now = {
            "pongexp.torch_threads": str(torch.get_num_threads()),
            "pongexp.precision": self.trainer.agent.learner.precision,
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

    # --- metrics and checkpoints ---------------------------------------------------------
    def flush_metrics(self) -> None:
        """Log the metric records held since the last checkpoint to the run."""
        self.pending += self.trainer.take_metrics()
        if self.tracker.run_id and self.pending:
            self.tracker.log_records([tuple(r) for r in self.pending])
        self.pending = []

    def between_episodes(self) -> None:
        """Checkpoint every ``checkpoint_every`` episodes, or ``checkpoint_minutes`` after the
        last one."""
        minutes = self.cfg.checkpoint_minutes
        late = minutes > 0 and time.monotonic() - self._checkpointed_at >= 60 * minutes
        if late or self.trainer.agent.episodes % self.cfg.checkpoint_every == 0:
            self._checkpoint()

    def _checkpoint(self) -> None:
        trainer, agent = self.trainer, self.trainer.agent
        self.pending += trainer.take_metrics()
        state = checkpoint.training_state(self.cfg.config_hash, trainer.state(), self.pending)
        with uninterrupted():  # the checkpoint and the metrics it covers go in whole
            checkpoint.save(self.tracker.client, self.tracker.run_id, state, agent.episodes)
            self._checkpointed_at = time.monotonic()
            self.flush_metrics()
            smooth = smoothed(agent.rewards)
            self.tracker.set_tags(
                {"pongexp.progress": f"episode {agent.episodes}, reward(ewma) {smooth:+.2f}"}
            )

    @uninterrupted()
    def _finish(self, result: RunResult) -> None:
        """The last checkpoint, the registered model and status FINISHED, done whole."""
        self._checkpoint()
        trainer, agent = self.trainer, self.trainer.agent
        totals = {
            "total_steps": agent.steps,
            "total_episodes": agent.episodes,
            "wall_seconds": trainer.wall(),
            "total_updates": agent.learner.updates,
        }
        if self.cfg.register_model:
            from pongexp.tracking.registry import log_policy, policy_meta

            net, snapshot = trainer.net_to_register()
            env = agent.env
            meta = {**policy_meta(self.cfg, env.frame_shape, env.n_actions), **snapshot}
            result.model_version = log_policy(self.tracker, net, meta)
        self.tracker.finish(totals)


def train(cfg: RunConfig, tracking_uri: str | None = None, progress: bool = True, **kw):
    """Train one cell with MLflow tracking; see ``Runner``."""
    return Runner(cfg, RunTracker(cfg, tracking_uri), progress=progress, **kw).run()
