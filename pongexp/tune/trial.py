"""One tuning trial: sample, train, report, prune, record.

A trial is a short training run (the ``[tune]`` budget) with sampled values, tracked as an
MLflow run nested under its method's parent run (tags ``pongexp.trial``,
``pongexp.optuna_study``). The training loop reports the objective (``tune.objective``) every
``report_every`` episodes; a pruned trial is PRUNED in Optuna and KILLED in MLflow
(``pongexp.pruned``); a diverged one (NaN loss) or one without a value is FAIL, the reason in
its ``error``. A trial of ``seeds_per_trial`` > 1 trains its seeds at once, one child process
each, and is pruned on the mean of their curves (``tune.seeds``). An interrupted trial is
re-queued with the same params and resumes the same MLflow run (same cell key) from its
checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pongexp.campaign import workqueue
from pongexp.campaign.liveness import claim
from pongexp.campaign.workers import ProgressAttr, Stores, failure_reason, run_cell
from pongexp.config import ConfigError, RunConfig, StudyConfig
from pongexp.runtime import StopTraining
from pongexp.tracking.run import RunTracker
from pongexp.tracking.store import TAG
from pongexp.tune.config import TuneSpec
from pongexp.tune.objective import (
    NoResult,
    Reporter,
    curve_value,
    evaluate_net,
    training_value,
)
from pongexp.tune.study import optuna_study_name

PROGRESS_EVERY_S = 60.0  # a trial's progress attribute: a trial is long, the journal kept


@dataclass(frozen=True)
class TrialConfig(RunConfig):
    """A RunConfig whose MLflow cell key is kept apart from the grid's: a trial that happens to
    have a grid cell's exact values must never be taken for that cell's (registered) run."""

    @property
    def cell_key(self) -> str:
        return f"tune-{super().cell_key}"


def trial_config(
    study: StudyConfig, spec: TuneSpec, method: tuple[str, str], params: dict[str, Any]
) -> TrialConfig:
    """The config of one trial: the study's values, the trial budget, the sampled params."""
    algorithm, memory = method
    values = {"algorithm": algorithm, "memory": memory, **dict(spec.budget), **params}
    cfg = study.run_config({**values, "register_model": False})
    return TrialConfig(**dataclasses.asdict(cfg))


class TrialTracker(RunTracker):
    """The run of one seed of a trial, nested under the method's parent run; a resumed run is
    re-pointed at the trial that resumes it (its tags, its name ``trial-NNN``, or
    ``trial-NNN-sSEED`` when a trial has several seeds). ``on_run(run_id)`` is told the run's
    id once it is known (the trial's ``run_id``)."""

    def __init__(
        self,
        cfg: RunConfig,
        uri: str,
        tags: dict[str, Any],
        name: str,
        on_run: Callable[[str], None] | None = None,
    ):
        super().__init__(cfg, uri, extra_tags=tags)
        self.name, self.on_run = name, on_run

    def find(self) -> str:
        status = super().find()
        if status == "finished":  # its worker died after training: this trial takes it over
            self._point_at_trial()
        return status

    def start(self) -> None:
        super().start()
        self._point_at_trial()

    def _point_at_trial(self) -> None:
        if self.status != "new":  # a re-queued trial continues the run of an earlier one
            self.set_tags(self.extra_tags)
        self.client.update_run(self.run_id, name=self.name)
        if self.on_run is not None:
            self.on_run(self.run_id)


class Surplus(RuntimeError):
    """Another worker took the last trial wanted; this one ends FAIL without running."""


def _is_surplus(trial, target: int) -> bool:
    """Whether ``target`` trials numbered before ``trial`` are finished or running."""
    ahead = [
        t
        for t in trial.study.get_trials(deepcopy=False)
        if t.number < trial.number and t.state.name in ("COMPLETE", "PRUNED", "RUNNING")
    ]
    return len(ahead) >= target


def _value_of_finished_run(trainer, tracker: RunTracker, spec: TuneSpec) -> float:
    """The objective of a run that had finished before this trial (its worker died after
    training): the logged value, else recomputed from its metrics or its final checkpoint."""
    from pongexp.tracking import checkpoint

    history = tracker.client.get_metric_history(tracker.run_id, "tune_objective")
    if history:
        return float(max(history, key=lambda m: m.timestamp).value)
    if spec.objective == "train_reward":
        episodes = tracker.client.get_metric_history(tracker.run_id, "episode_reward")
        rewards = [m.value for m in sorted(episodes, key=lambda m: m.step)]
        return training_value(rewards, spec.last_k)
    if spec.objective == "eval_curve":
        evals = tracker.client.get_metric_history(tracker.run_id, "eval_reward_mean")
        return curve_value([(m.step, m.value) for m in sorted(evals, key=lambda m: m.step)])
    state = checkpoint.load(tracker.client, tracker.run_id, tracker.cfg.config_hash)
    if state is None:
        raise NoResult("the finished run has no checkpoint to evaluate")
    trainer.agent.net.load_state_dict(state["net"])
    return evaluate_net(trainer.agent.net, trainer.cfg, spec.eval_games, spec.eval_seed)


def _train_seed(trial, spec: TuneSpec, cfg: RunConfig, tracker: TrialTracker, reporter):
    """Train one seed of ``trial`` (resumed, or taken as it is if it had finished) and return
    (its objective value, its TrainResult). ``trial`` is what progress and the failure reason
    are written on (the Optuna trial, or a child's link to its worker); ``reporter`` has the
    pruning hooks (``Reporter``, or a child's ``tune.seeds`` reporter) and ``pruned_at``."""
    import optuna

    from pongexp.runner import Runner

    progress = ProgressAttr(trial, PROGRESS_EVERY_S)
    runner = Runner(cfg, tracker, progress=False, callbacks=[progress, reporter])
    trainer = runner.trainer
    progress.watch(trainer)
    trained = False
    try:
        result = run_cell(trial, runner)
        trained = True
        if result.status == "skipped":
            value = _value_of_finished_run(trainer, tracker, spec)
        elif spec.objective == "eval":
            value = evaluate_net(trainer.agent.net, cfg, spec.eval_games, spec.eval_seed)
        elif spec.objective == "eval_curve":
            value = curve_value(result.evals)
        else:
            value = training_value(result.rewards, spec.last_k)
    except StopTraining as e:  # pruned: the runner logged its curve and ended it KILLED
        tag, at = reporter.pruned_at
        tracker.set_tags({f"{TAG}pruned": "true", tag: at})
        raise optuna.TrialPruned(str(e)) from None
    except Exception as e:
        trial.set_user_attr("error", failure_reason(e))
        runner.flush_metrics()
        if trained:  # the runner ended the run FINISHED, but the trial has no value
            tracker.fail(failure_reason(e))
        raise
    tracker.log_records([("tune_objective", value, 0, int(time.time() * 1000))])
    return value, result


def _objective(
    study: StudyConfig,
    spec: TuneSpec,
    method: tuple[str, str],
    stores: Stores,
    parent_id: str,
    threads: int,
    target: int,
) -> Callable:
    """The Optuna objective of one method: one trial (``seeds_per_trial`` runs, its value
    their mean), trained, reported, recorded."""
    import optuna

    name = optuna_study_name(study.name, *method)

    def objective(trial: optuna.Trial) -> float:
        if _is_surplus(trial, target):  # two workers asked for the last trial at once
            fixed = trial.user_attrs.get(workqueue.QUEUED_PARAMS)
            if fixed is not None:  # it was a queued trial: queue it again
                trial.study.enqueue_trial(fixed, user_attrs=dict(trial.user_attrs))
            trial.set_user_attr("surplus", True)
            raise Surplus("the trial count was reached by other workers")
        claim(trial)
        params = {dim.name: dim.suggest(trial) for dim in spec.space}
        try:
            cfg = trial_config(study, spec, method, params)
        except ConfigError as e:  # e.g. a sampled eps_end above a sampled eps_start
            trial.set_user_attr("error", failure_reason(e))
            raise NoResult(f"invalid parameter combination: {e}") from None
        if threads:
            cfg = cfg.replace(torch_threads=threads)
        tags = {
            "mlflow.parentRunId": parent_id,
            f"{TAG}trial": trial.number,
            f"{TAG}optuna_study": name,
        }
        try:
            return _run_seeds(trial, spec, cfg, stores.tracking_uri, tags)
        except KeyboardInterrupt:  # anywhere after sampling: the next call runs these values
            trial.study.enqueue_trial(  # again (and resumes the run if it had started)
                trial.params,
                user_attrs={"requeued_from": trial.number, workqueue.QUEUED_PARAMS: trial.params},
            )
            raise

    return objective


def _run_seeds(trial, spec: TuneSpec, cfg: RunConfig, tracking_uri: str, tags: dict) -> float:
    """Train the runs of ``trial``: one in this process, or its seeds (``spec.trial_seeds``)
    at once, one child process each (``tune.seeds``), on this worker's threads shared out;
    returns the mean of their values."""
    seeds = spec.trial_seeds(cfg.seed)
    if len(seeds) == 1:
        cfg = cfg.replace(seed=seeds[0])
        name = f"trial-{trial.number:03d}"
        on_run = lambda run_id: trial.set_user_attr("run_id", run_id)  # noqa: E731
        tracker = TrialTracker(cfg, tracking_uri, tags, name, on_run)
        reporter = Reporter(trial, spec, cfg.eval_every)
        value, result = _train_seed(trial, spec, cfg, tracker, reporter)
        trial.set_user_attr("episodes", result.episodes)
        trial.set_user_attr("steps", result.steps)
        return value
    from pongexp.tune.seeds import train_seeds_at_once

    threads = max(1, (cfg.torch_threads or os.cpu_count() or 1) // spec.seeds_per_trial)
    cfgs = [cfg.replace(seed=seed, torch_threads=threads) for seed in seeds]
    names = [f"trial-{trial.number:03d}-s{c.seed}" for c in cfgs]
    seed_tags = [{**tags, f"{TAG}trial_seed_index": index} for index in range(len(cfgs))]
    results = train_seeds_at_once(trial, spec, cfgs, tracking_uri, seed_tags, names)
    values = [r.value for r in results]
    trial.set_user_attr("seeds", seeds)
    trial.set_user_attr("run_ids", [r.run_id for r in results])
    trial.set_user_attr("seed_values", values)
    trial.set_user_attr("episodes", sum(r.episodes for r in results))
    trial.set_user_attr("steps", sum(r.steps for r in results))
    return sum(values) / len(values)
