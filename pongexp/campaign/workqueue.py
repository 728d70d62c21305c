"""A crash-safe work queue of cells on Optuna storage (used by the grid and the tuner).

Each cell is an enqueued Optuna trial whose user attributes hold the cell key and its full
RunConfig as JSON, so a worker needs only the storage URL and the study name (the storage:
``storage``). Workers take trials with ``Study.optimize(n_trials=1)``, which pops a waiting
trial atomically. This module holds the cells' states and progress, enqueueing, and the
recovery of cells whose worker died (told from a live one by ``liveness``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from pongexp.campaign.liveness import is_alive_here
from pongexp.config import is_count, is_real

# user attribute of an enqueued trial holding the params it was enqueued with (Optuna keeps
# them only in a private system attribute)
QUEUED_PARAMS = "queued_params"


@dataclass
class CellState:
    """Where one cell stands in the queue."""

    key: str
    name: str
    state: str  # done | running | waiting | failed
    trial: int
    progress: dict = field(default_factory=dict)
    error: str = ""


def cell_states(study) -> list[CellState]:
    """One entry per cell, from its most telling trial (complete > running > waiting > failed)."""
    from optuna.trial import TrialState

    rank = {TrialState.COMPLETE: 3, TrialState.RUNNING: 2, TrialState.WAITING: 1}
    best: dict[str, object] = {}
    for t in study.get_trials(deepcopy=False):
        key = t.user_attrs.get("cell")
        if not isinstance(key, str):  # not a cell (a tuning trial), or not one of ours
            continue
        old = best.get(key)
        if old is None or (rank.get(t.state, 0), t.number) > (rank.get(old.state, 0), old.number):
            best[key] = t
    names = {
        TrialState.COMPLETE: "done",
        TrialState.RUNNING: "running",
        TrialState.WAITING: "waiting",
    }
    out = []
    for key, t in best.items():
        name = t.user_attrs.get("name", key)
        error = t.user_attrs.get("error", "")
        out.append(
            CellState(
                key=str(key),
                name=name if isinstance(name, str) else str(key),
                state=names.get(t.state, "failed"),
                trial=t.number,
                progress=read_progress(t.user_attrs.get("progress")),
                error=error if isinstance(error, str) else repr(error)[:200],
            )
        )
    return sorted(out, key=lambda c: c.name)


def read_progress(raw) -> dict:
    """A trial's ``progress`` attribute as a status view reads it: ``episode``, ``steps`` and
    ``total_steps`` non-negative ints, ``ewma`` and ``steps_per_s`` finite numbers, ``eval`` an
    (agent step, mean reward) pair; each left out when the storage holds something else (any
    writer of the storage can put any JSON there)."""
    if not isinstance(raw, dict):
        return {}
    out: dict = {}
    for key in ("episode", "steps", "total_steps"):
        if is_count(raw.get(key)):
            out[key] = raw[key]
    for key in ("ewma", "steps_per_s"):
        if is_real(raw.get(key)):
            out[key] = float(raw[key])
    pair = raw.get("eval")
    if isinstance(pair, list) and len(pair) == 2 and is_count(pair[0]) and is_real(pair[1]):
        out["eval"] = (pair[0], float(pair[1]))
    return out


def progress_parts(progress: dict) -> list[str]:
    """What a progress attribute (as ``read_progress`` checked it) says beyond its
    episodes and reward: agent steps of the budget, recent steps/s, the last evaluation."""
    parts = []
    if "steps" in progress:
        total = progress.get("total_steps", 0)
        parts.append(f"steps {progress['steps']:,}" + (f" of {total:,}" if total else ""))
    if "steps_per_s" in progress:
        parts.append(f"{progress['steps_per_s']:,.0f} steps/s")
    if "eval" in progress:
        step, mean = progress["eval"]
        parts.append(f"eval {mean:+.2f} at {step:,}")
    return parts


def recover_dead_local(study) -> list[str]:
    """Re-queue the trials whose RUNNING worker died on this host (found by host and pid).

    Each is marked FAIL and a copy is enqueued with the same params (a tuning trial's sampled
    values; ``{}`` for a grid cell) and queue attributes, so no work is lost. Returns the
    recovered cells' keys, or ``trial N`` for trials without a cell (tuning)."""
    from optuna.trial import TrialState

    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    queued = {t.user_attrs.get("requeued_from") for t in waiting}
    recovered = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if is_alive_here(t.user_attrs) is not False:
            continue
        study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
        if t.number not in queued:  # an interrupted worker may have re-queued it already
            params = t.params or t.user_attrs.get(QUEUED_PARAMS, {})
            attrs = {**_queue_attrs(t.user_attrs), "requeued_from": t.number}
            if params:
                attrs[QUEUED_PARAMS] = params
            study.enqueue_trial(params, user_attrs=attrs)
        recovered.append(t.user_attrs.get("cell", f"trial {t.number}"))
    return recovered


def requeued_first(study) -> int:
    """Put a grid's started cells (a worker took them before: dead, interrupted or failed,
    so they resume from their checkpoints) ahead of the cells that never ran, so that
    started runs finish first.

    Optuna hands out waiting trials in number order. When a never-run cell waits ahead of a
    started one, every waiting trial is taken as a worker takes one (``ask``: atomic, so a
    worker elsewhere never gets the same one), ended FAIL and enqueued again: the started
    cells first, then the others, each group in its old order. A worker elsewhere that takes
    cells meanwhile only shortens the list. Grids only: with no trial waiting, ``ask``
    samples a new one. Returns how many cells were queued again (0: the order was right)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    started = {t.user_attrs.get("cell") for t in trials if "pid" in t.user_attrs}  # claimed
    waiting = [t for t in trials if t.state == TrialState.WAITING]
    is_started = [t.user_attrs.get("cell") in started for t in waiting]  # in number order
    if is_started == sorted(is_started, reverse=True):  # no never-run cell before a started one
        return 0
    taken = []
    for _ in waiting:
        trial = study.ask()
        attrs = dict(trial.user_attrs)
        study.tell(trial, state=TrialState.FAIL)
        if "cell" not in attrs:  # nothing was waiting any more (workers elsewhere took them)
            break
        taken.append((trial.number, attrs))
    taken.sort(key=lambda item: item[1]["cell"] not in started)  # stable: started first
    for number, attrs in taken:
        kept = {k: attrs[k] for k in ("requeued_from",) if k in attrs}
        study.enqueue_trial({}, user_attrs={**_queue_attrs(attrs), **kept, "moved_from": number})
    return len(taken)


def _queue_attrs(attrs: dict) -> dict:
    keep = ("cell", "name", "config")
    return {k: attrs[k] for k in keep if k in attrs}


def enqueue_missing(study, cells: list[tuple[str, str, dict]]) -> int:
    """Enqueue each (key, name, config) cell that is neither done, running nor waiting."""
    states = {c.key: c.state for c in cell_states(study)}
    n = 0
    for key, name, config in cells:
        if states.get(key) in ("done", "running", "waiting"):
            continue
        study.enqueue_trial(
            {}, user_attrs={"cell": key, "name": name, "config": json.dumps(config)}
        )
        n += 1
    return n


def record_done(study, cells: list[tuple[str, str, dict, float, str]]) -> int:
    """Record each (key, name, config, value, run_id) cell that finished outside the queue as a
    COMPLETE trial, unless the queue holds it already; returns how many were recorded."""
    import optuna

    states = {c.key: c.state for c in cell_states(study)}
    n = 0
    for key, name, config, value, run_id in cells:
        if states.get(key) in ("done", "running", "waiting"):
            continue
        attrs = {"cell": key, "name": name, "config": json.dumps(config), "run_id": run_id}
        study.add_trial(
            optuna.trial.create_trial(
                state=optuna.trial.TrialState.COMPLETE, value=value, user_attrs=attrs
            )
        )
        n += 1
    return n


def has_waiting(study) -> bool:
    """Whether a trial of ``study`` waits to be taken."""
    from optuna.trial import TrialState

    return bool(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
