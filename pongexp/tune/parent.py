"""The MLflow parent run of a method's tuning study: its trials are nested under it.

The parent ``tune-{algorithm}-{memory}`` is tagged ``pongexp.tune_study`` with the Optuna study
name and holds the search space, the trial counts and the best value and parameters
(``best_value``, ``best.lr``, ``best_lr`` ...). It ends FINISHED once the study has its
trials, and is RUNNING again when more are asked for.
"""

from __future__ import annotations

import dataclasses
import json
import time

from pongexp.archive.read import BEST_RUN
from pongexp.config import LABELS, is_real
from pongexp.tracking.run import IMPORTING
from pongexp.tracking.store import METHOD_TAG, TAG, log_tags, quoted
from pongexp.tune.config import TuneSpec
from pongexp.tune.study import TrialCounts, best_trial, count_trials


def parent_run(client, exp_id: str, name: str, method: tuple[str, str], spec: TuneSpec) -> str:
    """Find or create the MLflow parent run of Optuna study ``name``; returns its run id.

    Safe under races: when two workers both create one, the oldest is kept, the other deleted."""

    def find():
        runs = client.search_runs(
            [exp_id], filter_string=f"tags.`{TAG}tune_study` = '{quoted(name)}'", max_results=50
        )
        runs = [r for r in runs if IMPORTING not in r.data.tags]  # a half-import is none
        return sorted(runs, key=lambda r: (r.info.start_time, r.info.run_id))

    runs = find()
    if not runs:
        algorithm, memory = method
        run_name = f"tune-{algorithm}-{memory}"
        tags = {
            f"{TAG}tune_study": name,
            f"{TAG}study": name.split(":tune:")[0],
            METHOD_TAG: LABELS[method],
            f"{TAG}algorithm": algorithm,
            f"{TAG}memory": memory,
            "mlflow.runName": run_name,
        }
        mine = client.create_run(exp_id, tags=tags, run_name=run_name).info.run_id
        runs = find()
        if runs and runs[0].info.run_id != mine:
            client.delete_run(mine)
    run_id = runs[0].info.run_id
    space = {p.name: dataclasses.asdict(p) for p in spec.space}
    for dim in space.values():
        dim.pop("name")
    tags = {
        f"{TAG}tune.objective": spec.objective,
        f"{TAG}tune.pruner": spec.pruner,
        f"{TAG}tune.space": json.dumps(space, default=str),
        f"{TAG}tune.budget": json.dumps(dict(spec.budget)),
    }
    log_tags(client, run_id, tags)
    return run_id


def log_parent(client, parent_id: str, method_study, target: int) -> TrialCounts:
    """Log counts and the best trial on the parent run; end it FINISHED once ``target`` trials
    are finished, else keep it RUNNING."""
    from mlflow.entities import Metric

    counts = count_trials(method_study)
    now = int(time.time() * 1000)
    step = counts.finished
    metrics = [
        Metric("trials_complete", counts.complete, now, step),
        Metric("trials_pruned", counts.pruned, now, step),
        Metric("trials_failed", counts.failed, now, step),
    ]
    tags = {f"{TAG}tune.target_trials": str(target)}
    best = best_trial(method_study)
    if best is not None:
        metrics.append(Metric("best_value", float(best.value), now, step))
        tags["best.trial"] = str(best.number)
        tags[BEST_RUN] = str(best.user_attrs.get("run_id", ""))
        for key, value in best.params.items():
            tags[f"best.{key}"] = repr(value) if isinstance(value, float) else str(value)
            if is_real(value):
                metrics.append(Metric(f"best_{key}", float(value), now, step))
    client.log_batch(parent_id, metrics=metrics)
    log_tags(client, parent_id, tags)
    status = client.get_run(parent_id).info.status
    if counts.finished >= target and status != "FINISHED":
        client.set_terminated(parent_id, status="FINISHED")
    elif counts.finished < target and status != "RUNNING":
        client.update_run(parent_id, status="RUNNING")
    return counts
