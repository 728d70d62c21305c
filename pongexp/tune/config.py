"""The ``[tune]`` table of a study file (see ``studies/tune.toml``), parsed and validated.

``parse_tune_table(study)`` turns it into a ``TuneSpec``: the methods to tune, the search space
(any int / float RunConfig field, or choices), the objective, the sampler and the pruner, the
per-trial budget and the points tried first. Every problem is one ConfigError naming the key,
before anything is run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from pongexp.config import FIELDS, ConfigError, RunConfig, StudyConfig, is_int, is_real

OBJECTIVES = ("train_reward", "eval", "eval_curve")
PRUNERS = ("median", "hyperband", "none")
NOT_TUNABLE = ("study", "algorithm", "memory", "register_model")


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

    def contains(self, value: Any) -> bool:
        """Whether ``value`` lies in this dimension (its range, or among its choices)."""
        if self.kind == "categorical":
            return value in self.choices
        return isinstance(value, int | float) and self.low <= value <= self.high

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


def _at_least(low: int) -> dict[str, int]:
    return {"min": low}


@dataclass(frozen=True)
class TuneSpec:
    """A validated ``[tune]`` table. ``budget`` holds the per-trial episodes / total_steps."""

    methods: tuple[tuple[str, str], ...]
    space: tuple[ParamSpace, ...]
    trials: int = field(default=8, metadata=_at_least(1))
    objective: str = "train_reward"
    last_k: int = field(default=10, metadata=_at_least(1))
    eval_games: int = field(default=10, metadata=_at_least(1))
    eval_seed: int = field(default=1000, metadata=_at_least(0))
    report_every: int = field(default=1, metadata=_at_least(1))
    sampler_seed: int = field(default=0, metadata=_at_least(0))
    sampler_startup_trials: int = field(default=5, metadata=_at_least(0))
    pruner: str = "median"
    pruner_startup_trials: int = field(default=5, metadata=_at_least(0))
    pruner_warmup_steps: int = field(default=0, metadata=_at_least(0))
    pruner_min_resource: int = field(default=1, metadata=_at_least(1))
    pruner_reduction_factor: int = field(default=3, metadata=_at_least(2))
    budget: tuple[tuple[str, int], ...] = ()
    max_failures: int = field(default=0, metadata=_at_least(0))  # 0: as many as `trials`
    enqueue: tuple[tuple[tuple[str, Any], ...], ...] = ()
    seeds_per_trial: int = field(default=1, metadata=_at_least(1))
    seeds: tuple[int, ...] = ()  # the trials' seeds; () : [run] seed, seed + 1, ...

    def trial_seeds(self, seed: int) -> list[int]:
        """The seeds every trial trains: ``seeds``, else ``seed`` ([run]) and the next ones."""
        return list(self.seeds) or list(range(seed, seed + self.seeds_per_trial))


# the integer keys of [tune] and their lowest value
_INT_KEYS = {f.name: f.metadata["min"] for f in fields(TuneSpec) if "min" in f.metadata}
_KEYS = {
    *_INT_KEYS,
    "methods",
    "objective",
    "pruner",
    "episodes",
    "total_steps",
    "space",
    "enqueue",
    "seeds",
}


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


def _parse_seeds(raw: Any) -> tuple[int, ...]:
    if not isinstance(raw, list) or not raw or not all(is_int(x) and x >= 0 for x in raw):
        raise ConfigError(
            f"tune.seeds: expected a list of seeds >= 0 such as [100, 101], got {raw!r}"
        )
    if len(set(raw)) != len(raw):
        raise ConfigError(f"tune.seeds: {raw!r} names a seed twice")
    return tuple(raw)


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
        for choice in choices:
            check("choices", choice)
        return ParamSpace(name, "categorical", choices=tuple(choices))
    if ftype not in (int, float):
        raise ConfigError(f"{key}: {name} is a {ftype.__name__} field: give choices = [...]")
    for sub in ("low", "high"):
        if sub not in raw:
            raise ConfigError(f"{key}.{sub}: missing")
        v = raw[sub]
        if not (is_int(v) if ftype is int else is_real(v)):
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
        if not (is_int(step) if ftype is int else is_real(step)) or step <= 0:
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
            if not is_int(v) or v < lo:
                raise ConfigError(f"tune.{key}: expected an integer >= {lo}, got {v!r}")
            kw[key] = v
    for key, choices in (("objective", OBJECTIVES), ("pruner", PRUNERS)):
        if key in raw:
            if raw[key] not in choices:
                raise ConfigError(f"tune.{key}: {raw[key]!r} is not one of {', '.join(choices)}")
            kw[key] = raw[key]
    if "seeds" in raw:
        kw["seeds"] = _parse_seeds(raw["seeds"])
        if "seeds_per_trial" in raw and raw["seeds_per_trial"] != len(kw["seeds"]):
            raise ConfigError(
                f"tune.seeds: {len(kw['seeds'])} seeds, but seeds_per_trial = "
                f"{raw['seeds_per_trial']}; give one of them"
            )
        kw["seeds_per_trial"] = len(kw["seeds"])
    methods = _parse_methods(study, raw.get("methods"))
    budget = []
    for key in ("episodes", "total_steps"):
        if key in raw:
            if not is_int(raw[key]) or raw[key] < 0:
                raise ConfigError(f"tune.{key}: expected an integer >= 0, got {raw[key]!r}")
            budget.append((key, raw[key]))
    for algo, mem in methods:  # the trial budget must give a valid run for every method
        try:
            cfg = study.run_config({"algorithm": algo, "memory": mem, **dict(budget)})
        except ConfigError as e:
            raise _prefixed("tune", e) from None
        if kw.get("objective") == "eval_curve" and not cfg.eval_every:
            raise ConfigError(
                "tune.objective: eval_curve needs evaluations during training "
                "([run] eval_every > 0 and eval_games)"
            )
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
            dim = next(p for p in space if p.name == name)
            if not dim.contains(value):
                raise ConfigError(f"tune.enqueue[{i}].{name}: {value!r} is outside tune.space")
            try:
                study.run_config({name: value})
            except ConfigError as e:
                raise _prefixed(f"tune.enqueue[{i}].{name}", e) from None
        enqueue.append(tuple(item.items()))
    return TuneSpec(methods, space, budget=tuple(budget), enqueue=tuple(enqueue), **kw)
