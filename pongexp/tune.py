"""Tuning: Optuna studies over a study's run values (lr, ε schedule, ...) with pruning.

A study file's ``[tune]`` table (see ``studies/tune.toml``) holds the search space, the
objective, the sampler and the pruner. Each method (algorithm × memory) gets its own Optuna
study ``{study}:tune:{algorithm}-{memory}`` on the same storages as the grid (``journal:PATH``
or PostgreSQL), and its own MLflow parent run ``tune-{algorithm}-{memory}`` whose nested runs
are the trials. The training loop reports the objective every ``report_every`` episodes
(``Trainer(on_episode=...)``); a pruned trial is PRUNED in Optuna and KILLED in MLflow with the
tag ``pongexp.pruned = "true"``; a diverged one (NaN loss) is FAIL with the reason in the
trial's ``error`` attribute.

Crash safety: ``trials`` counts finished (COMPLETE + PRUNED) trials, so a second call runs only
what is missing; a trial whose worker died on this host, or that was interrupted, is re-queued
with the same params and resumes the same MLflow run (same cell key) from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pongexp import workqueue as queue
from pongexp.config import FIELDS, ConfigError, RunConfig, StudyConfig, load_study
from pongexp.tracking import TAG, RunTracker, TrackingError, client, experiment_id, init_store

OBJECTIVES = ("train_reward", "eval")
PRUNERS = ("median", "hyperband", "none")
NOT_TUNABLE = ("study", "algorithm", "memory", "register_model")
FINISHED_STATES = ("COMPLETE", "PRUNED")


# --- the [tune] table ------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamSpace:
    """One dimension of the search space: a RunConfig field and its range or choices."""

    name: str
    kind: str  # "float" | "int" | "categorical"
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self):
        """The Optuna distribution of this dimension."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "categorical":
            return CategoricalDistribution(list(self.choices))
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log, step=self.step or 1)
        return FloatDistribution(float(self.low), float(self.high), log=self.log, step=self.step)

    def suggest(self, trial) -> Any:
        """Sample (or take the enqueued value of) this dimension in ``trial``."""
        if self.kind == "categorical":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(
                self.name, int(self.low), int(self.high), step=self.step or 1, log=self.log
            )
        return trial.suggest_float(
            self.name, float(self.low), float(self.high), step=self.step, log=self.log
        )


@dataclass(frozen=True)
class TuneSpec:
    """A validated ``[tune]`` table. ``budget`` holds the per-trial episodes / total_steps."""

    methods: tuple[tuple[str, str], ...]
    space: tuple[ParamSpace, ...]
    trials: int = 8
    objective: str = "train_reward"
    last_k: int = 10
    eval_games: int = 10
    eval_seed: int = 1000
    report_every: int = 1
    sampler_seed: int = 0
    sampler_startup_trials: int = 5
    pruner: str = "median"
    pruner_startup_trials: int = 5
    pruner_warmup_steps: int = 0
    pruner_min_resource: int = 1
    pruner_reduction_factor: int = 3
    budget: tuple[tuple[str, int], ...] = ()
    max_failures: int = 0  # 0: as many as `trials`
    enqueue: tuple[tuple[tuple[str, Any], ...], ...] = ()

    @property
    def param_names(self) -> list[str]:
        return [p.name for p in self.space]


_INT_KEYS = {
    "trials": 1,
    "last_k": 1,
    "eval_games": 1,
    "eval_seed": 0,
    "report_every": 1,
    "sampler_seed": 0,
    "sampler_startup_trials": 0,
    "pruner_startup_trials": 0,
    "pruner_warmup_steps": 0,
    "pruner_min_resource": 1,
    "pruner_reduction_factor": 2,
    "max_failures": 0,
}
_KEYS = {
    *_INT_KEYS,
    "methods",
    "objective",
    "pruner",
    "episodes",
    "total_steps",
    "space",
    "enqueue",
}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _prefixed(prefix: str, e: ConfigError) -> ConfigError:
    return ConfigError(f"{prefix}: {e}")


def _parse_methods(study: StudyConfig, raw: Any) -> tuple[tuple[str, str], ...]:
    if raw is None:  # default: the study's own methods (its grid axes, else its base values)
        d = RunConfig()
        algos = study.axes.get("algorithm", [study.base.get("algorithm", d.algorithm)])
        mems = study.axes.get("memory", [study.base.get("memory", d.memory)])
        raw = [[a, m] for a in algos for m in mems]
    if not isinstance(raw, list) or not raw:
        raise ConfigError('tune.methods: expected a list such as [["dqn", "none"]]')
    out: list[tuple[str, str]] = []
    for item in raw:
        if isinstance(item, str) and item.count("-") == 1:
            item = item.split("-")
        if not (
            isinstance(item, list) and len(item) == 2 and all(isinstance(x, str) for x in item)
        ):
            raise ConfigError(f'tune.methods: {item!r} is not ["algorithm", "memory"]')
        algo, mem = item
        for key, value in (("algorithm", algo), ("memory", mem)):
            choices = FIELDS[key].metadata["choices"]
            if value not in choices:
                raise ConfigError(
                    f"tune.methods: {key} {value!r} is not one of {', '.join(choices)}"
                )
        if (algo, mem) in out:
            raise ConfigError(f"tune.methods: {algo}-{mem} is listed twice")
        out.append((algo, mem))
    return tuple(out)


def _parse_dim(study: StudyConfig, name: str, raw: Any) -> ParamSpace:
    key = f"tune.space.{name}"
    if name not in FIELDS:
        raise ConfigError(f"{key}: {name!r} is not a RunConfig field")
    if name in NOT_TUNABLE:
        raise ConfigError(f"{key}: {name!r} cannot be tuned (use tune.methods for methods)")
    if not isinstance(raw, dict):
        raise ConfigError(f"{key}: expected a table such as {{ low = 1e-5, high = 1e-3 }}")
    extra = set(raw) - {"low", "high", "log", "step", "choices"}
    if extra:
        raise ConfigError(f"{key}.{sorted(extra)[0]}: unknown key (use low, high, log, step)")
    ftype = type(FIELDS[name].default)

    def check(sub: str, value: Any) -> None:  # the value alone must be a valid run value
        try:
            study.run_config({name: value})
        except ConfigError as e:
            raise _prefixed(f"{key}.{sub}", e) from None

    if "choices" in raw:
        if set(raw) != {"choices"}:
            raise ConfigError(f"{key}: give either choices or low/high, not both")
        choices = raw["choices"]
        if not isinstance(choices, list) or not choices:
            raise ConfigError(f"{key}.choices: expected a non-empty list")
        for c in choices:
            check("choices", c)
        return ParamSpace(name, "categorical", choices=tuple(choices))
    if ftype not in (int, float):
        raise ConfigError(f"{key}: {name} is a {ftype.__name__} field: give choices = [...]")
    for sub in ("low", "high"):
        if sub not in raw:
            raise ConfigError(f"{key}.{sub}: missing")
        v = raw[sub]
        if not (_is_int(v) if ftype is int else _is_number(v)):
            raise ConfigError(f"{key}.{sub}: expected {ftype.__name__}, got {v!r}")
    low, high = raw["low"], raw["high"]
    log, step = raw.get("log", False), raw.get("step")
    if not isinstance(log, bool):
        raise ConfigError(f"{key}.log: expected true or false, got {log!r}")
    if low > high:
        raise ConfigError(f"{key}: low {low!r} is above high {high!r}")
    if log and low <= 0:
        raise ConfigError(f"{key}.low: must be > 0 with log = true, got {low!r}")
    if step is not None:
        if not (_is_int(step) if ftype is int else _is_number(step)) or step <= 0:
            raise ConfigError(f"{key}.step: expected a positive {ftype.__name__}, got {step!r}")
        if log:
            raise ConfigError(f"{key}.step: cannot be combined with log = true")
    check("low", low)
    check("high", high)
    if ftype is float:
        low, high = float(low), float(high)
        step = float(step) if step is not None else None
    return ParamSpace(name, ftype.__name__, low, high, log, step)


def parse_tune_table(study: StudyConfig) -> TuneSpec:
    """Validate ``study.tune`` (the study file's ``[tune]`` table) into a TuneSpec.

    Every problem raises ConfigError with one line naming the key, before anything is run."""
    raw = dict(study.tune)
    if not raw:
        raise ConfigError(f"tune: study {study.name!r} has no [tune] table (see studies/tune.toml)")
    unknown = sorted(set(raw) - _KEYS)
    if unknown:
        raise ConfigError(f"tune.{unknown[0]}: unknown key")
    kw: dict[str, Any] = {}
    for key, lo in _INT_KEYS.items():
        if key in raw:
            v = raw[key]
            if not _is_int(v) or v < lo:
                raise ConfigError(f"tune.{key}: expected an integer >= {lo}, got {v!r}")
            kw[key] = v
    for key, choices in (("objective", OBJECTIVES), ("pruner", PRUNERS)):
        if key in raw:
            if raw[key] not in choices:
                raise ConfigError(f"tune.{key}: {raw[key]!r} is not one of {', '.join(choices)}")
            kw[key] = raw[key]
    methods = _parse_methods(study, raw.get("methods"))
    budget = []
    for key in ("episodes", "total_steps"):
        if key in raw:
            if not _is_int(raw[key]) or raw[key] < 0:
                raise ConfigError(f"tune.{key}: expected an integer >= 0, got {raw[key]!r}")
            budget.append((key, raw[key]))
    for algo, mem in methods:  # the trial budget must give a valid run for every method
        try:
            study.run_config({"algorithm": algo, "memory": mem, **dict(budget)})
        except ConfigError as e:
            raise _prefixed("tune", e) from None
    space_raw = raw.get("space")
    if not isinstance(space_raw, dict) or not space_raw:
        raise ConfigError("tune.space: missing or empty (e.g. lr = { low = 1e-5, high = 1e-3 })")
    space = tuple(_parse_dim(study, name, v) for name, v in space_raw.items())
    names = {p.name for p in space}
    enqueue = []
    if not isinstance(raw.get("enqueue", []), list):
        raise ConfigError(f"tune.enqueue: expected a list of tables, got {raw['enqueue']!r}")
    for i, item in enumerate(raw.get("enqueue", [])):
        if not isinstance(item, dict) or not item:
            raise ConfigError(f"tune.enqueue[{i}]: expected a table of parameter values")
        for name, value in item.items():
            if name not in names:
                raise ConfigError(f"tune.enqueue[{i}].{name}: not in tune.space")
            try:
                study.run_config({name: value})
            except ConfigError as e:
                raise _prefixed(f"tune.enqueue[{i}].{name}", e) from None
        enqueue.append(tuple(item.items()))
    return TuneSpec(methods, space, budget=tuple(budget), enqueue=tuple(enqueue), **kw)


# --- names, configs, Optuna objects ----------------------------------------------------------
def optuna_study_name(study: str, algorithm: str, memory: str) -> str:
    """The Optuna study that tunes one method: ``{study}:tune:{algorithm}-{memory}``."""
    return f"{study}:tune:{algorithm}-{memory}"


@dataclass(frozen=True)
class _TrialConfig(RunConfig):
    """A RunConfig whose MLflow cell key is kept apart from the grid's: a trial that happens to
    have a grid cell's exact values must never be taken for that cell's (registered) run."""

    @property
    def cell_key(self) -> str:
        return f"tune-{super().cell_key}"


def trial_config(
    study: StudyConfig, spec: TuneSpec, method: tuple[str, str], params: dict[str, Any]
) -> RunConfig:
    """The RunConfig of one trial: the study's values, the trial budget, the sampled params."""
    algo, mem = method
    cfg = study.run_config(
        {"algorithm": algo, "memory": mem, **dict(spec.budget), **params, "register_model": False}
    )
    return _TrialConfig(**dataclasses.asdict(cfg))


def _sampler(spec: TuneSpec, offset: int):
    import optuna

    return optuna.samplers.TPESampler(
        seed=spec.sampler_seed + offset, n_startup_trials=spec.sampler_startup_trials
    )


def _pruner(spec: TuneSpec):
    import optuna

    if spec.pruner == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=spec.pruner_startup_trials, n_warmup_steps=spec.pruner_warmup_steps
        )
    if spec.pruner == "hyperband":
        episodes = dict(spec.budget).get("episodes", 0)
        return optuna.pruners.HyperbandPruner(
            min_resource=spec.pruner_min_resource,
            max_resource=episodes if episodes else "auto",
            reduction_factor=spec.pruner_reduction_factor,
        )
    return optuna.pruners.NopPruner()


def open_method_study(storage, name: str, spec: TuneSpec):
    """Create or load one method's Optuna study (maximize) with the spec's sampler and pruner."""
    import optuna

    return optuna.create_study(
        study_name=name,
        storage=storage,
        load_if_exists=True,
        direction="maximize",
        sampler=_sampler(spec, 0),
        pruner=_pruner(spec),
    )


@dataclass
class Counts:
    """Trials of one Optuna study by state."""

    complete: int = 0
    pruned: int = 0
    failed: int = 0
    running: int = 0
    waiting: int = 0

    @property
    def finished(self) -> int:
        return self.complete + self.pruned


def counts(ostudy) -> Counts:
    """How many trials of ``ostudy`` are in each state (failed = FAIL with an ``error``)."""
    c = Counts()
    for t in ostudy.get_trials(deepcopy=False):
        s = t.state.name
        if s == "COMPLETE":
            c.complete += 1
        elif s == "PRUNED":
            c.pruned += 1
        elif s == "RUNNING":
            c.running += 1
        elif s == "WAITING":
            c.waiting += 1
        elif s == "FAIL" and "error" in t.user_attrs:
            c.failed += 1
    return c


def _best(ostudy):
    done = [t for t in ostudy.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    return max(done, key=lambda t: (t.value, -t.number)) if done else None


# --- MLflow: the parent run of a tuning study ------------------------------------------------
def _quoted(value: str) -> str:
    """``value`` inside a single-quoted MLflow filter string."""
    return value.replace("\\", "\\\\").replace("'", "\\'")


def parent_run(c, exp_id: str, name: str, method: tuple[str, str], spec: TuneSpec) -> str:
    """Find or create the MLflow parent run of Optuna study ``name`` (tag ``pongexp.tune_study``).

    Safe under races: when two workers both create one, the oldest is kept, the other deleted."""

    def find():
        runs = c.search_runs(
            [exp_id], filter_string=f"tags.`{TAG}tune_study` = '{_quoted(name)}'", max_results=50
        )
        return sorted(runs, key=lambda r: (r.info.start_time, r.info.run_id))

    runs = find()
    if not runs:
        algo, mem = method
        run_name = f"tune-{algo}-{mem}"
        tags = {
            f"{TAG}tune_study": name,
            f"{TAG}study": name.split(":tune:")[0],
            f"{TAG}algorithm": algo,
            f"{TAG}memory": mem,
            "mlflow.runName": run_name,
        }
        mine = c.create_run(exp_id, tags=tags, run_name=run_name).info.run_id
        runs = find()
        if runs and runs[0].info.run_id != mine:
            c.delete_run(mine)
    run = runs[0]
    from mlflow.entities import RunTag

    space = {p.name: dataclasses.asdict(p) for p in spec.space}
    for d in space.values():
        d.pop("name")
    tags = {
        f"{TAG}tune.objective": spec.objective,
        f"{TAG}tune.pruner": spec.pruner,
        f"{TAG}tune.space": json.dumps(space, default=str),
        f"{TAG}tune.budget": json.dumps(dict(spec.budget)),
    }
    c.log_batch(run.info.run_id, tags=[RunTag(k, v) for k, v in tags.items()])
    return run.info.run_id


def log_parent(c, parent_id: str, ostudy, target: int) -> Counts:
    """Log counts and the best trial on the parent run; end it FINISHED once ``target`` trials
    are finished, else keep it RUNNING."""
    from mlflow.entities import Metric, RunTag

    n = counts(ostudy)
    now = int(time.time() * 1000)
    step = n.finished
    metrics = [
        Metric("trials_complete", n.complete, now, step),
        Metric("trials_pruned", n.pruned, now, step),
        Metric("trials_failed", n.failed, now, step),
    ]
    tags = [RunTag(f"{TAG}tune.target_trials", str(target))]
    best = _best(ostudy)
    if best is not None:
        metrics.append(Metric("best_value", float(best.value), now, step))
        tags += [
            RunTag("best.trial", str(best.number)),
            RunTag("best.run_id", str(best.user_attrs.get("run_id", ""))),
        ]
        for k, v in best.params.items():
            tags.append(RunTag(f"best.{k}", repr(v) if isinstance(v, float) else str(v)))
            if _is_number(v):
                metrics.append(Metric(f"best_{k}", float(v), now, step))
    c.log_batch(parent_id, metrics=metrics, tags=tags)
    status = c.get_run(parent_id).info.status
    if n.finished >= target and status != "FINISHED":
        c.set_terminated(parent_id, status="FINISHED")
    elif n.finished < target and status != "RUNNING":
        c.update_run(parent_id, status="RUNNING")
    return n


class _TrialTracker(RunTracker):
    """The trial's nested run; a resumed run is re-pointed at the trial that resumes it."""

    def __init__(self, cfg: RunConfig, uri: str, trial, tags: dict[str, Any]):
        super().__init__(cfg, uri, extra_tags=tags)
        self.trial = trial

    def open(self) -> str:
        status = super().open()
        if status != "new":  # a re-queued trial continues the run of an interrupted one
            self.set_tags(self.extra_tags)
        self.c.update_run(self.run_id, name=f"trial-{self.trial.number:03d}")
        self.trial.set_user_attr("run_id", self.run_id)
        return status


class _Reporter:
    """``Trainer(on_episode=...)``: report the training reward to the trial and prune."""

    def __init__(self, trial, spec: TuneSpec):
        self.trial, self.spec = trial, spec
        self.pruned_at: int | None = None

    def __call__(self, index: int, rewards: list[float]) -> None:
        from pongexp.train import StopTraining

        if (index + 1) % self.spec.report_every:
            return
        value = _tail_mean(rewards, self.spec.last_k)
        self.trial.report(value, step=index)
        if self.trial.should_prune():
            self.pruned_at = index
            raise StopTraining(f"pruned at episode {index} (value {value:+.2f})")


def _tail_mean(rewards: list[float], k: int) -> float:
    tail = rewards[-k:]
    if not tail:
        raise _NoResult("no training episode finished within the trial budget")
    return float(sum(tail) / len(tail))


class _NoResult(RuntimeError):
    """A trial that cannot give a value (e.g. no episode finished); it ends FAIL."""


class _Surplus(RuntimeError):
    """Another worker took the last trial wanted; this one ends FAIL without running."""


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
    from pongexp.env import PongVecEnv
    from pongexp.evaluate import play_net

    env = PongVecEnv(cfg, min(games, max(cfg.num_envs, 1)))
    try:
        return float(play_net(net, env, games, seed).mean())
    finally:
        env.close()


def _value_of_finished_run(trainer, tracker: RunTracker, spec: TuneSpec) -> float:
    """The objective of a run that had finished before this trial (its worker died after
    training): the logged value, else recomputed from its metrics or its final checkpoint."""
    hist = tracker.c.get_metric_history(tracker.run_id, "tune_objective")
    if hist:
        return float(max(hist, key=lambda m: m.timestamp).value)
    if spec.objective == "train_reward":
        eps = tracker.c.get_metric_history(tracker.run_id, "episode_reward")
        return _tail_mean([m.value for m in sorted(eps, key=lambda m: m.step)], spec.last_k)
    ck = tracker.load_checkpoint()
    if ck is None:
        raise _NoResult("the finished run has no checkpoint to evaluate")
    trainer.net.load_state_dict(ck["net"])
    return evaluate_net(trainer.net, trainer.cfg, spec.eval_games, spec.eval_seed)


# --- the worker ------------------------------------------------------------------------------
def _objective(
    study: StudyConfig,
    spec: TuneSpec,
    method: tuple[str, str],
    uri: str,
    parent_id: str,
    threads: int,
    target: int,
):
    import optuna
    from mlflow.entities import Metric

    from pongexp.train import StopTraining, Trainer

    name = optuna_study_name(study.name, *method)

    def objective(trial: optuna.Trial) -> float:
        if _is_surplus(trial, target):  # two workers asked for the last trial at once
            fixed = trial.user_attrs.get(queue.QUEUED_PARAMS)
            if fixed is not None:  # it was a queued trial: queue it again
                trial.study.enqueue_trial(fixed, user_attrs=dict(trial.user_attrs))
            trial.set_user_attr("surplus", True)
            raise _Surplus("the trial count was reached by other workers")
        for k, v in queue.worker_identity().items():
            trial.set_user_attr(k, v)
        params = {p.name: p.suggest(trial) for p in spec.space}
        try:
            cfg = trial_config(study, spec, method, params)
        except ConfigError as e:  # e.g. a sampled eps_end above a sampled eps_start
            trial.set_user_attr("error", f"ConfigError: {e}")
            raise _NoResult(f"invalid parameter combination: {e}") from None
        if threads:
            cfg = _TrialConfig(**{**dataclasses.asdict(cfg), "torch_threads": threads})
        tags = {
            "mlflow.parentRunId": parent_id,
            f"{TAG}trial": trial.number,
            f"{TAG}optuna_study": name,
        }
        tracker = _TrialTracker(cfg, uri, trial, tags)
        reporter = _Reporter(trial, spec)
        trainer = Trainer(cfg, tracker=tracker, progress=False, on_episode=reporter)
        trained = False
        try:
            res = trainer.run()
            trained = True
            if res.status == "skipped":
                value = _value_of_finished_run(trainer, tracker, spec)
            elif spec.objective == "eval":
                value = evaluate_net(trainer.net, cfg, spec.eval_games, spec.eval_seed)
            else:
                value = _tail_mean(res.rewards, spec.last_k)
        except StopTraining as e:  # pruned: the trainer logged its curve and ended it KILLED
            tags = {f"{TAG}pruned": "true", f"{TAG}pruned_at_episode": reporter.pruned_at}
            tracker.set_tags(tags)
            raise optuna.TrialPruned(str(e)) from None
        except KeyboardInterrupt:  # keep the params: the next call resumes this run
            trial.study.enqueue_trial(
                trial.params,
                user_attrs={"requeued_from": trial.number, queue.QUEUED_PARAMS: trial.params},
            )
            raise
        except Exception as e:
            reason = f"{type(e).__name__}: {e}"[:500]
            trial.set_user_attr("error", reason)
            trainer.flush_metrics()
            if trained:  # the trainer ended the run FINISHED, but the trial has no value
                tracker.fail(reason)
            raise
        now = int(time.time() * 1000)
        tracker.c.log_batch(tracker.run_id, metrics=[Metric("tune_objective", value, now, 0)])
        trial.set_user_attr("episodes", res.episodes)
        trial.set_user_attr("steps", res.steps)
        return value

    return objective


def _prepare_method(storage, c, exp_id: str, study: StudyConfig, spec: TuneSpec, method, target):
    """The method's Optuna study (enqueued points added once) and its MLflow parent run."""
    name = optuna_study_name(study.name, *method)
    ostudy = open_method_study(storage, name, spec)
    for point in spec.enqueue:
        ostudy.enqueue_trial(
            dict(point), user_attrs={queue.QUEUED_PARAMS: dict(point)}, skip_if_exists=True
        )
    parent_id = parent_run(c, exp_id, name, method, spec)
    log_parent(c, parent_id, ostudy, target)
    return ostudy, parent_id


def run_tune_worker(
    study: StudyConfig,
    storage: str | None,
    tracking_uri: str | None,
    trials: int | None = None,
    threads: int = 0,
    worker_index: int = 0,
) -> int:
    """Run trials of each method of ``study`` in turn until it has ``trials`` finished ones.

    Any number of these may run at once, on this machine (journal storage) or on many
    (PostgreSQL). Returns the number of trials this worker ran."""
    import optuna

    from pongexp.train import TrainingDiverged

    spec = parse_tune_table(study)
    target = trials or spec.trials
    storage_obj = queue.open_storage(storage)
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # one line per trial is ours
    uri = init_store(tracking_uri)
    c = client(uri)
    exp_id = experiment_id(c, study.name, uri)
    max_failures = spec.max_failures or target
    ran = 0
    for method in spec.methods:
        ostudy, parent_id = _prepare_method(storage_obj, c, exp_id, study, spec, method, target)
        objective = _objective(study, spec, method, uri, parent_id, threads, target)
        label = "-".join(method)

        def after_trial(s, t, parent_id=parent_id, label=label):
            log_parent(c, parent_id, s, target)
            if not t.user_attrs.get("surplus"):
                print(f"{label}: {_trial_line(t)}", flush=True)

        while True:
            optuna.storages.fail_stale_trials(ostudy)  # RDB: dead workers' trials re-queued
            queue.recover_dead_local(ostudy)
            n = counts(ostudy)
            if n.finished + n.running >= target:
                break
            if n.failed >= max_failures:
                print(f"{label}: {n.failed} failed trials (max_failures); giving up", flush=True)
                break
            # seeded by history, so a resumed or repeated study samples reproducibly
            ostudy.sampler = _sampler(
                spec, len(ostudy.get_trials(deepcopy=False)) + 7919 * worker_index
            )
            ostudy.optimize(
                objective,
                n_trials=1,
                catch=(TrainingDiverged, _NoResult, _Surplus),
                callbacks=[after_trial],
            )
            ran += 1
        log_parent(c, parent_id, ostudy, target)
    return ran


# --- export ----------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"export: cannot write {v!r} as TOML")


def export_study(study: StudyConfig, best: dict[str, Any], path: str, comments: list[str]) -> str:
    """Write a study file ``{study}-tuned`` that ``pongexp grid`` runs as is: the source
    study's [run] values with ``best`` applied and its [grid] axes (minus tuned fields)."""
    run = {**study.base, **best}
    axes = {k: v for k, v in study.axes.items() if k not in best}
    lines = [f"# {c}" for c in comments]
    lines += ["", "[study]", f"name = {_toml_value(study.name + '-tuned')}", "", "[run]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in run.items()]
    if axes:
        lines += ["", "[grid]"] + [f"{k} = {_toml_value(list(v))}" for k, v in axes.items()]
    p = Path(path)
    tmp = p.with_name(p.name + ".part")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, p)
    load_study(p)  # what we wrote must load
    return str(p)


# --- the command -----------------------------------------------------------------------------
def _trial_line(t) -> str:
    """One line about a finished trial."""
    params = _fmt_params(t.params)
    if t.state.name == "COMPLETE":
        return f"trial {t.number} complete, value {t.value:+.2f} ({params})"
    if t.state.name == "PRUNED":
        last = max(t.intermediate_values, default=None)
        at = f" after {last + 1} episode(s)" if last is not None else ""
        return f"trial {t.number} pruned{at} ({params})"
    return f"trial {t.number} failed: {t.user_attrs.get('error', 'interrupted')} ({params})"


def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(
        f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()
    )


def _spawn(study: StudyConfig, workers: int, storage, uri: str, target: int):
    threads, env = queue.worker_threads(workers)
    base = [sys.executable, "-m", "pongexp.tune", "worker", study.path]
    base += ["--storage", queue.resolve_storage(storage), "--tracking-uri", uri]
    base += ["--trials", str(target), "--threads", str(threads)]
    return [subprocess.Popen([*base, "--worker-index", str(i)], env=env) for i in range(workers)]


def _watch(procs: list[subprocess.Popen], ostudies: dict, target: int) -> None:
    last = time.monotonic()
    while any(p.poll() is None for p in procs):
        if time.monotonic() - last > 30:
            last = time.monotonic()
            for method, o in ostudies.items():
                n = counts(o)
                print(
                    f"{'-'.join(method)}: {n.finished}/{target} finished ({n.pruned} pruned), "
                    f"{n.running} running, {n.failed} failed",
                    flush=True,
                )
        time.sleep(1)


def tune(
    study: StudyConfig,
    trials: int | None = None,
    workers: int = 1,
    storage: str | None = None,
    tracking_uri: str | None = None,
    export: str | None = None,
) -> int:
    """Tune every method of ``study`` until each has ``trials`` finished trials (default: the
    [tune] table's ``trials``), print a summary, and write the best parameters to ``export``.

    Crash-safe: run it again to finish what is left. Returns the exit status: 0 when every
    method reached its trial count (and the export, if asked, was written)."""
    spec = parse_tune_table(study)
    if trials is not None and trials < 1:
        raise ConfigError(f"--trials: must be >= 1, got {trials}")
    if workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    if export:
        out = Path(export).expanduser().resolve()
        if not out.parent.is_dir():
            raise ConfigError(f"--export: folder {str(Path(export).parent)!r} does not exist")
        if study.path and out == Path(study.path).resolve():
            raise ConfigError(f"--export: {export!r} is the study file itself")
    if workers > 1 and not study.path:
        raise ConfigError("--workers: needs a study loaded from a file")
    target = trials or spec.trials
    storage_obj = queue.open_storage(storage)  # fails first if unreachable: nothing written
    uri = init_store(tracking_uri)
    c = client(uri)
    exp_id = experiment_id(c, study.name, uri)
    ostudies: dict[tuple[str, str], Any] = {}
    for method in spec.methods:
        ostudy, _ = _prepare_method(storage_obj, c, exp_id, study, spec, method, target)
        label = "-".join(method)
        ostudies[method] = ostudy
        recovered = queue.recover_dead_local(ostudy)
        if recovered:
            print(
                f"{label}: re-queued {len(recovered)} trial(s) of dead workers: "
                f"{', '.join(recovered)}"
            )
        n = counts(ostudy)
        todo = max(0, target - n.finished)
        print(f"{label}: {n.finished} of {target} trials finished; {todo} to run", flush=True)
    status = 0
    try:
        if workers == 1:
            run_tune_worker(study, storage, uri, target)
        else:
            procs = _spawn(study, workers, storage, uri, target)
            try:
                _watch(procs, ostudies, target)
            except KeyboardInterrupt:
                for p in procs:  # they got the SIGINT too: let them re-queue their trials
                    try:
                        p.wait(timeout=15)
                    except subprocess.TimeoutExpired:
                        p.terminate()
                raise
            status = int(any(p.returncode != 0 for p in procs))
    except KeyboardInterrupt:
        print("tuning interrupted: run the same command again to continue", flush=True)
        return 130
    return max(status, _finish(study, spec, ostudies, target, export))


def _finish(study: StudyConfig, spec: TuneSpec, ostudies: dict, target: int, export) -> int:
    """Print the summary and write the export; returns 0 when every method is done."""
    status = 0
    bests = []
    for method, ostudy in ostudies.items():
        label = "-".join(method)
        n = counts(ostudy)
        best = _best(ostudy)
        line = (
            f"{label}: {n.complete} complete, {n.pruned} pruned, {n.failed} failed "
            f"(target {target})"
        )
        if best is not None:
            line += f"; best {spec.objective} {best.value:+.2f} (trial {best.number}): "
            line += _fmt_params(best.params)
            bests.append((best.value, method, best))
        print(line)
        if n.finished < target:
            status = 1
    if export:
        if not bests:
            print("export: no complete trial yet; nothing written")
            return 1
        value, method, best = max(bests, key=lambda b: b[0])
        comments = [
            f"Written by `pongexp tune` from {study.path or study.name}.",
            f"Best params of {optuna_study_name(study.name, *method)} "
            f"(trial {best.number}, {spec.objective} {value:+.3f}).",
        ]
        if len(bests) > 1:
            comments.append("Several methods were tuned; [run] holds the overall best. Each:")
            comments += [
                f"  {'-'.join(m)}: {v:+.3f} with {_fmt_params(b.params)}" for v, m, b in bests
            ]
        print(
            f"exported the best parameters to {export_study(study, best.params, export, comments)}"
        )
    return status


def _main(argv: list[str] | None = None) -> int:
    """``python -m pongexp.tune worker STUDY ...``: the local worker processes of ``tune``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m pongexp.tune")
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("worker", help="run tuning trials until each method has enough")
    w.add_argument("study")
    w.add_argument("--storage")
    w.add_argument("--tracking-uri")
    w.add_argument("--trials", type=int)
    w.add_argument("--threads", type=int, default=0)
    w.add_argument("--worker-index", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        n = run_tune_worker(
            load_study(a.study), a.storage, a.tracking_uri, a.trials, a.threads, a.worker_index
        )
    except (ConfigError, queue.StorageError, TrackingError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(f"tune worker {os.getpid()}: ran {n} trial(s)", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
