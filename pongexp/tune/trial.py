"""One tuning trial and the worker that runs them: sample, train, report, prune, record.

A trial is a short training run (the ``[tune]`` budget) with sampled values, tracked as an
MLflow run nested under its method's parent run (tags ``pongexp.trial``,
``pongexp.optuna_study``). The training loop reports the objective every ``report_every``
episodes; a pruned trial is PRUNED in Optuna and KILLED in MLflow (``pongexp.pruned``); a
diverged one (NaN loss) or one without a value is FAIL, the reason in its ``error``. A trial
of ``seeds_per_trial`` > 1 trains its seeds at once, one child process each, and is pruned on
the mean of their curves (``tune.seeds``).

Crash safety: ``trials`` counts finished (COMPLETE + PRUNED) trials, so a worker runs only what
is missing; a trial whose worker died on this host, or that was interrupted, is re-queued with
the same params and resumes the same MLflow run (same cell key) from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pongexp.campaign import workqueue
from pongexp.campaign.workers import ProgressAttr, Stores, claim, failure_reason, run_cell, serve
from pongexp.config import ConfigError, RunConfig, StudyConfig
from pongexp.runtime import StopTraining, TrainingDiverged
from pongexp.stats import recent_mean
from pongexp.tracking.run import RunTracker
from pongexp.tracking.store import TAG
from pongexp.tune.config import TuneSpec, parse_tune_table
from pongexp.tune.parent import log_parent, parent_run
from pongexp.tune.study import (
    count_trials,
    open_method_study,
    optuna_study_name,
    sampler,
    trial_line,
)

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


class Reporter:
    """The trial's pruning hooks (``Trainer(on_episode=..., on_eval=...)``): report the
    objective's intermediate value and prune. ``train_reward`` and ``eval`` report the
    training curve every ``report_every`` episodes (step = episode index), ``eval_curve`` its
    value so far at each evaluation (step = agent step, as ``eval_step`` aligns it)."""

    def __init__(self, trial, spec: TuneSpec, eval_every: int = 0):
        self.trial, self.spec, self.eval_every = trial, spec, eval_every
        self.pruned_at: tuple[str, int] | None = None  # (tag, episode or agent step)

    def on_episode(self, index: int, rewards: list[float]) -> None:
        if self.spec.objective == "eval_curve" or (index + 1) % self.spec.report_every:
            return
        self._report(training_value(rewards, self.spec.last_k), index, "episode")

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        if self.spec.objective == "eval_curve":
            self._report(curve_value(evals), eval_step(evals, self.eval_every), "step")

    def _report(self, value: float, step: int, unit: str) -> None:
        self.trial.report(value, step=step)
        if self.trial.should_prune():
            self.pruned_at = (f"{TAG}pruned_at_{unit}", step)
            self.trial.set_user_attr("pruned_at", f"{unit} {step:,}")
            raise StopTraining(f"pruned at {unit} {step} (value {value:+.2f})")


def eval_step(evals: list[tuple[int, float]], every: int) -> int:
    """The step the last of ``evals`` is reported at: the multiple of ``every`` it was scheduled
    for (it runs at the first vector step past it, a few agent steps later); the evaluation of
    the final net after the last scheduled one at its own step. Optuna's pruners compare trials
    at equal steps only, so unaligned steps would leave a trial judged against none or one."""
    step = evals[-1][0]
    if not every:
        return step
    scheduled = step - step % every
    return scheduled if len(evals) < 2 or scheduled > evals[-2][0] else step


class NoResult(RuntimeError):
    """A trial that cannot give a value (e.g. no episode finished); it ends FAIL."""


class Surplus(RuntimeError):
    """Another worker took the last trial wanted; this one ends FAIL without running."""


def training_value(rewards: list[float], last_k: int) -> float:
    """The ``train_reward`` objective: the mean of the last ``last_k`` training episodes."""
    if not rewards:
        raise NoResult("no training episode finished within the trial budget")
    return recent_mean(rewards, last_k)


def curve_value(evals: list[tuple[int, float]]) -> float:
    """The ``eval_curve`` objective: the mean of the evaluations during training (the area
    under the evaluation curve per evaluation), which rewards learning early and well."""
    if not evals:
        raise NoResult("no evaluation during training within the trial budget")
    return sum(v for _, v in evals) / len(evals)


def _is_surplus(trial, target: int) -> bool:
    """Whether ``target`` trials numbered before ``trial`` are finished or running."""
    ahead = [
        t
        for t in trial.study.get_trials(deepcopy=False)
        if t.number < trial.number and t.state.name in ("COMPLETE", "PRUNED", "RUNNING")
    ]
    return len(ahead) >= target


def evaluate_net(net, cfg: RunConfig, games: int, seed: int) -> float:
    """Mean reward of ``games`` greedy Pong games played by ``net`` (a copy, on the CPU)."""
    from pongexp.agent.env import PongVecEnv
    from pongexp.agent.play import play_net

    env = PongVecEnv(cfg, min(games, max(cfg.num_envs, 1)))
    try:
        return float(play_net(net, env, games, seed).mean())
    finally:
        env.close()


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
    trainer.net.load_state_dict(state["net"])
    return evaluate_net(trainer.net, trainer.cfg, spec.eval_games, spec.eval_seed)


def _train_seed(trial, spec: TuneSpec, cfg: RunConfig, tracker: TrialTracker, reporter):
    """Train one seed of ``trial`` (resumed, or taken as it is if it had finished) and return
    (its objective value, its TrainResult). ``trial`` is what progress and the failure reason
    are written on (the Optuna trial, or a child's link to its worker); ``reporter`` has the
    pruning hooks (``Reporter``, or a child's ``tune.seeds`` reporter) and ``pruned_at``."""
    import optuna

    from pongexp.runner import Runner

    progress = ProgressAttr(trial, PROGRESS_EVERY_S)

    def on_episode(index: int, rewards: list[float]) -> None:
        progress(index, rewards)
        reporter.on_episode(index, rewards)

    runner = Runner(
        cfg,
        tracker,
        on_resume=progress.write,
        progress=False,
        on_episode=on_episode,
        on_eval=reporter.on_eval,
    )
    trainer = runner.trainer
    progress.watch(trainer)
    trained = False
    try:
        result = run_cell(trial, runner)
        trained = True
        if result.status == "skipped":
            value = _value_of_finished_run(trainer, tracker, spec)
        elif spec.objective == "eval":
            value = evaluate_net(trainer.net, cfg, spec.eval_games, spec.eval_seed)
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


def prepare_method(
    stores: Stores, study: StudyConfig, spec: TuneSpec, method: tuple[str, str], target: int
):
    """The method's Optuna study (enqueued points added once) and its MLflow parent run."""
    name = optuna_study_name(study.name, *method)
    method_study = open_method_study(stores.storage, name, spec)
    for point in spec.enqueue:
        method_study.enqueue_trial(
            dict(point), user_attrs={workqueue.QUEUED_PARAMS: dict(point)}, skip_if_exists=True
        )
    parent_id = parent_run(stores.client, stores.experiment_id, name, method, spec)
    log_parent(stores.client, parent_id, method_study, target)
    return method_study, parent_id


def run_tune_worker(
    study: StudyConfig,
    stores: Stores,
    target: int,
    threads: int = 0,
    worker_index: int = 0,
    deadline: float | None = None,
    archive: str | None = None,
) -> int:
    """Run trials of each method of ``study`` in turn until it has ``target`` finished ones;
    none starts after ``deadline`` (``campaign.serve``). ``archive``: after each trial that
    ends, the study's runs and Optuna trials are exported there (``tune.keep``).

    Any number of these may run at once, on this machine (journal storage) or on many
    (PostgreSQL). Returns the number of trials this worker ran."""
    import optuna

    spec = parse_tune_table(study)
    max_failures = spec.max_failures or target
    prepared = {m: prepare_method(stores, study, spec, m, target) for m in spec.methods}
    ran = 0
    for method in spec.methods:
        method_study, parent_id = prepared[method]
        objective = _objective(study, spec, method, stores, parent_id, threads, target)
        label = "-".join(method)

        def after_trial(s, trial, parent_id=parent_id, label=label):
            log_parent(stores.client, parent_id, s, target)
            if not trial.user_attrs.get("surplus"):
                print(f"{label}: {trial_line(trial)}", flush=True)
                if archive:
                    keep_archive(study, stores, prepared, archive)

        def more(method_study=method_study, label=label) -> bool:
            optuna.storages.fail_stale_trials(method_study)  # RDB: dead workers' trials re-queued
            workqueue.recover_dead_local(method_study)
            counts = count_trials(method_study)
            if counts.finished + counts.running >= target:
                return False
            if counts.failed >= max_failures:
                print(f"{label}: {counts.failed} failed trials (max_failures); giving up")
                return False
            # seeded by history, so a resumed or repeated study samples reproducibly
            history = len(method_study.get_trials(deepcopy=False))
            method_study.sampler = sampler(spec, history + 7919 * worker_index)
            return True

        catch = (TrainingDiverged, NoResult, Surplus)
        ran += serve(
            method_study,
            objective,
            more=more,
            catch=catch,
            callbacks=[after_trial],
            deadline=deadline,
        ).taken
        log_parent(stores.client, parent_id, method_study, target)
    return ran


def keep_archive(study: StudyConfig, stores: Stores, prepared: dict, archive: str) -> None:
    """Export the study's runs and Optuna trials into ``archive`` (``tune.keep``); a failure
    is one line and tuning goes on (the stores still hold everything)."""
    from pongexp.archive.read import ArchiveError
    from pongexp.tune.keep import keep

    studies = {optuna_study_name(study.name, *m): s for m, (s, _) in prepared.items()}
    try:
        count = keep(study.name, studies, archive, stores.tracking_uri)
    except (ArchiveError, OSError) as e:
        print(f"archive {archive}: not written ({e})", flush=True)
        return
    print(f"archive {archive}: {count} run(s) and the trials kept", flush=True)
