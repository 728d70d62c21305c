"""The Optuna side of tuning: one study per method, its sampler and pruner, its trial counts.

Each method (algorithm × memory) is tuned in the Optuna study ``{study}:tune:{algorithm}-
{memory}`` (maximize). ``pongexp tune`` stores the study file's content and the trial count
wanted as user attributes of each, so a worker on any machine needs only the storage URL and
the study name (``pongexp worker --study NAME --tune``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from typing import Any

from pongexp.campaign.storage import StorageError, open_storage, resolve_storage
from pongexp.campaign.workqueue import progress_parts, read_progress
from pongexp.config import StudyConfig
from pongexp.tune.config import TuneSpec

STUDY_ATTR = "study_config"  # the study file's tables, as JSON
TARGET_ATTR = "target_trials"  # finished trials wanted per method
PUBLISHED_ATTR = "published_at"  # when: a worker follows the latest `pongexp tune`


def optuna_study_name(study: str, algorithm: str, memory: str) -> str:
    """The Optuna study that tunes one method: ``{study}:tune:{algorithm}-{memory}``."""
    return f"{study}:tune:{algorithm}-{memory}"


def sampler(spec: TuneSpec, offset: int):
    """The spec's TPE sampler, seeded with ``sampler_seed + offset``."""
    import optuna

    return optuna.samplers.TPESampler(
        seed=spec.sampler_seed + offset, n_startup_trials=spec.sampler_startup_trials
    )


def pruner(spec: TuneSpec):
    """The spec's pruner: median, hyperband (over the trial budget, in episodes or, for
    ``eval_curve``, agent steps) or none. The median pruner judges a trial at a step only
    against the median of at least ``pruner_startup_trials`` complete trials that reported
    that same step."""
    import optuna

    if spec.pruner == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=spec.pruner_startup_trials,
            n_warmup_steps=spec.pruner_warmup_steps,
            n_min_trials=max(1, spec.pruner_startup_trials),
        )
    if spec.pruner == "hyperband":  # resources in the unit the objective reports by
        unit = "total_steps" if spec.objective == "eval_curve" else "episodes"
        budget = dict(spec.budget).get(unit, 0)
        return optuna.pruners.HyperbandPruner(
            min_resource=spec.pruner_min_resource,
            max_resource=budget or "auto",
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
        sampler=sampler(spec, 0),
        pruner=pruner(spec),
    )


def load_method_study(storage: str | None, name: str):
    """The Optuna study ``name``, read only; a StorageError (one line) if it does not exist."""
    import optuna

    try:
        return optuna.load_study(study_name=name, storage=open_storage(storage, read_only=True))
    except KeyError:
        raise StorageError(
            f"no Optuna study {name!r} in storage {resolve_storage(storage)!r} "
            "(run `pongexp tune` on it first)"
        ) from None


def publish(method_study, study: StudyConfig, target: int) -> None:
    """Store what a worker elsewhere needs on ``method_study``: the study's tables, the target."""
    tables = dataclasses.asdict(study)
    method_study.set_user_attr(STUDY_ATTR, json.dumps(tables, default=str))
    method_study.set_user_attr(TARGET_ATTR, target)
    method_study.set_user_attr(PUBLISHED_ATTR, time.time())


def published_study(storage: str | None, study: str) -> tuple[StudyConfig, int]:
    """The study and target that ``pongexp tune`` stored for ``study``; a StorageError (one
    line) if it never tuned a study of that name in ``storage``."""
    import optuna

    prefix = f"{study}:tune:"
    summaries = optuna.get_all_study_summaries(
        open_storage(storage, read_only=True), include_best_trial=False
    )
    published = [
        s.user_attrs
        for s in summaries
        if s.study_name.startswith(prefix) and PUBLISHED_ATTR in s.user_attrs
    ]
    if not published:
        raise StorageError(
            f"no tuning study named {study!r} in storage {resolve_storage(storage)!r} "
            "(queue it first with `pongexp tune STUDY_FILE`)"
        )
    latest = max(published, key=lambda attrs: attrs[PUBLISHED_ATTR])
    return StudyConfig(**json.loads(latest[STUDY_ATTR])), int(latest[TARGET_ATTR])


@dataclass
class TrialCounts:
    """Trials of one Optuna study by state."""

    complete: int = 0
    pruned: int = 0
    failed: int = 0
    running: int = 0
    waiting: int = 0

    @property
    def finished(self) -> int:
        return self.complete + self.pruned


def count_trials(method_study) -> TrialCounts:
    """How many trials of ``method_study`` are in each state (failed: FAIL with an ``error``;
    a surplus or interrupted trial is not counted)."""
    counts = TrialCounts()
    for trial in method_study.get_trials(deepcopy=False):
        state = trial.state.name
        if state == "COMPLETE":
            counts.complete += 1
        elif state == "PRUNED":
            counts.pruned += 1
        elif state == "RUNNING":
            counts.running += 1
        elif state == "WAITING":
            counts.waiting += 1
        elif state == "FAIL" and "error" in trial.user_attrs:
            counts.failed += 1
    return counts


def best_trial(method_study):
    """The complete trial of highest value (the earlier one on ties), or None."""
    done = [t for t in method_study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    return max(done, key=lambda t: (t.value, -t.number)) if done else None


def format_params(params: dict[str, Any]) -> str:
    """``lr=0.0001, eps_end=0.02``: parameters in one line, floats to 3 digits."""
    return ", ".join(
        f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()
    )


def running_line(trial) -> str:
    """One line about a running trial: its episodes so far, smoothed training reward, agent
    steps, steps/s, last evaluation and last intermediate value (what pruning judges)."""
    line = f"trial {trial.number} ({format_params(trial.params)})"
    progress = read_progress(trial.user_attrs.get("progress"))
    if "episode" in progress and "ewma" in progress:
        line += f": episode {progress['episode']}, reward(ewma) {progress['ewma']:+.2f}"
        line += "".join(f", {part}" for part in progress_parts(progress))
    if trial.intermediate_values:
        step = max(trial.intermediate_values)
        line += f", reported {trial.intermediate_values[step]:+.2f} at {step:,}"
    return line


def trial_line(trial) -> str:
    """One line about a finished trial."""
    params = format_params(trial.params)
    if trial.state.name == "COMPLETE":
        return f"trial {trial.number} complete, value {trial.value:+.2f} ({params})"
    if trial.state.name == "PRUNED":
        at = trial.user_attrs.get("pruned_at")  # "episode 12" or "step 150,004"
        return f"trial {trial.number} pruned{f' at {at}' if at else ''} ({params})"
    reason = trial.user_attrs.get("error", "interrupted")
    return f"trial {trial.number} failed: {reason} ({params})"
