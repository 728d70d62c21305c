"""An archive's runs recreated in an MLflow store: ``import``.

Each run not yet in the store (its own run, an import of it, a finished run of its cell, its
tuning study's parent) is recreated with its params, metrics, test games and registered model,
tagged ``pongexp.imported_from`` with the id it was trained under; a trial is nested under its
parent's run here. The whole archive is checked (``archive.read``) before the store is opened.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from pongexp.archive.read import (
    BEST_RUN,
    IMPORTED_FROM,
    MODEL_FILES,
    PARENT_RUN,
    ArchivedRun,
    ArchiveError,
    read_archive,
)
from pongexp.runtime import stop_signals
from pongexp.tracking.run import BY_STEP, IMPORTING, by_agent_step, method_tag
from pongexp.tracking.store import (
    TAG,
    TrackingError,
    experiment_id,
    first_line,
    mlflow_client,
    quoted,
)
from pongexp.tracking.store_setup import check_writable, init_store
from pongexp.tracking.ui_views import write_methods_view

__all__ = ["import_archive"]


def _discard(client, run_id: str) -> None:
    """Remove a half-imported run: its files and its logged models' files first (on a full
    disk they free the room the rest needs), its model versions and logged models, the run."""
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    run = client.get_run(run_id)
    exp_id = run.info.experiment_id
    models = client.search_logged_models([exp_id], filter_string=f"source_run_id = '{run_id}'")
    for root in [run.info.artifact_uri, *(m.artifact_location for m in models)]:
        with contextlib.suppress(Exception):  # noqa: BLE001 - best effort, the run goes anyway
            get_artifact_repository(root).delete_artifacts()
    for version in client.search_model_versions(f"run_id = '{run_id}'"):
        client.delete_model_version(version.name, version.version)
    for model in models:
        client.delete_logged_model(model.model_id)
    client.delete_run(run_id)


def _already_here(client, exp_id: str, run: ArchivedRun) -> tuple[str, str] | None:
    """(why ``run`` need not be imported, the run here that stands for it) — its own run, an
    import of it, a finished run of its cell, the parent of its tuning study — or None; a
    half-done import of it is discarded."""
    from mlflow.exceptions import MlflowException

    try:
        if client.get_run(run.source_run_id).info.lifecycle_stage == "active":
            return f"its own run {run.source_run_id} is in this store", run.source_run_id
    except MlflowException:
        pass
    study = run.tags.get(f"{TAG}tune_study")
    flt = f"tags.`{IMPORTED_FROM}` = '{run.source_run_id}'"
    for found in client.search_runs([exp_id], flt):
        # an import ends by removing its IMPORTING tag; a parent's status moves on (tuning
        # continues in this store), so a complete import of it is never discarded
        complete = IMPORTING not in found.data.tags
        if complete and (study is not None or found.info.status == run.status):
            return f"already imported as run {found.info.run_id}", found.info.run_id
        _discard(client, found.info.run_id)
    if study is not None:
        flt = f"tags.`{TAG}tune_study` = '{quoted(study)}'"
        for found in client.search_runs([exp_id], flt, order_by=["attributes.start_time"]):
            if IMPORTING not in found.data.tags:
                return f"its tuning study's parent is run {found.info.run_id}", found.info.run_id
        return None
    if run.status != "FINISHED":
        return None  # a pruned trial: its cell may have finished in another trial
    flt = (
        f"tags.`{TAG}cell` = '{quoted(run.tags[f'{TAG}cell'])}' and attributes.status = 'FINISHED'"
    )
    for found in client.search_runs([exp_id], flt, max_results=1):
        return f"its cell already finished here in run {found.info.run_id}", found.info.run_id
    return None


def _register(client, exp_id: str, run_id: str, run: ArchivedRun) -> str:
    """Register the archived model files as a new version of ``run.model_name``; the same
    MLflow calls as ``registry.log_policy``, with the files as they are, completed by
    ``registry.complete_model`` (the python_function flavor of a model archived before it,
    the input example)."""
    from mlflow.entities import LoggedModelOutput

    from pongexp.tracking.policy_files import FLAVOR_NAME
    from pongexp.tracking.registry import complete_model, register_version

    logged = client.create_logged_model(
        exp_id, name="model", source_run_id=run_id, model_type=FLAVOR_NAME
    )
    client.log_outputs(run_id, [LoggedModelOutput(logged.model_id, step=0)])
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model"
        model.mkdir()
        for name in MODEL_FILES:
            shutil.copyfile(run.folder / "model" / name, model / name)
        complete_model(model, logged, run_id)
        client.log_model_artifacts(logged.model_id, str(model))
    tags = {**run.model_tags, **method_tag(run.model_tags)}
    tags |= {f"{TAG}run_id": run_id, IMPORTED_FROM: run.source_run_id}
    return register_version(client, run.model_name, logged, run_id, tags)


def _import_run(
    client, exp_id: str, run: ArchivedRun, parents: dict[str, str]
) -> tuple[str, str | None]:
    """Recreate ``run``, tagged ``IMPORTING`` until it is complete (a kill leaves a run that
    no ``train`` adopts and the next import discards), nested under ``parents[its parent's
    source id]``; returns (its new run id, its model version)."""
    from mlflow.entities import Metric, Param

    tags = {**run.tags, **method_tag(run.tags), IMPORTED_FROM: run.source_run_id}
    tags[IMPORTING] = "true"
    if PARENT_RUN in tags:
        tags[PARENT_RUN] = parents[tags[PARENT_RUN]]
    new = client.create_run(exp_id, start_time=run.start_time, tags=tags, run_name=run.run_name)
    run_id = new.info.run_id
    try:
        params = [Param(k, v) for k, v in run.params.items()]
        for i in range(0, len(params), 100):
            client.log_batch(run_id, params=params[i : i + 100])
        metrics = [
            Metric(key, float(value), timestamp, step)
            for key, value, step, timestamp in _with_agent_steps(run.metrics)
        ]
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i : i + 1000])
        for rel in run.eval_files:
            client.log_artifact(run_id, str(run.folder / rel), "eval")
        version = _register(client, exp_id, run_id, run) if run.model_name else None
        if run.status != "RUNNING":
            client.set_terminated(run_id, status=run.status, end_time=run.end_time)
        client.delete_tag(run_id, IMPORTING)
    except BaseException:
        with contextlib.suppress(Exception):  # else still IMPORTING: the next import discards it
            _discard(client, run_id)
        raise
    return run_id, version


def _with_agent_steps(metrics: dict[str, list[list]]) -> list[tuple[str, float, int, int]]:
    """An archived run's metrics as (key, value, step, timestamp) records, with the episode
    metrics by agent step (``run.by_agent_step``) added for a run written before they were
    logged."""
    records = [
        (key, value, step, timestamp)
        for key, rows in metrics.items()
        for step, timestamp, value in rows
    ]
    if any(f"{key}_by_step" in metrics for key in BY_STEP):
        return records
    return [r for group in by_agent_step(records) for r in group]


def import_archive(
    archive: str | Path, tracking_uri: str | None = None, progress: Callable = print
) -> tuple[int, int]:
    """Import every run of ``archive`` not yet in the store; returns (imported, skipped).

    The whole archive is checked first: a bad one raises ArchiveError and writes nothing."""
    manifest, runs = read_archive(archive)
    study = manifest["study"]
    uri = init_store(tracking_uri)
    check_writable(uri)  # a read-only or full store: one line before anything is written
    client = mlflow_client(uri)
    done: list[str] = []  # the runs imported so far
    try:
        created = client.get_experiment_by_name(study) is None
        exp_id = experiment_id(client, study, uri)
        if created:
            for key, value in manifest.get("experiment_tags", {}).items():
                client.set_experiment_tag(exp_id, key, value)
        write_methods_view(client, exp_id)
        here: dict[str, str] = {}  # source run id -> the run that stands for it in this store
        with stop_signals():  # SIGTERM as Ctrl-C: the run being imported is discarded
            _import_runs(client, exp_id, runs, here, progress, done)
    except (ArchiveError, TrackingError):
        raise
    except Exception as e:  # noqa: BLE001 - a write the store refused (a full disk)
        why = getattr(e, "strerror", None) or first_line(e)
        raise ArchiveError(
            f"tracking store {uri!r} cannot be written: {why}; {len(done)} of "
            f"{len(runs)} run(s) were imported, the run being written was discarded (else the "
            "next import discards it); run the same command again once the store can be written"
        ) from None
    return len(done), len(runs) - len(done)


def _import_runs(
    client,
    exp_id: str,
    runs: list[ArchivedRun],
    here: dict[str, str],
    progress: Callable,
    done: list[str],
) -> None:
    """Import each of ``runs`` not yet in the store (parents first), each added to ``done``
    once it is complete."""
    new_parents: list[ArchivedRun] = []
    parents_first = sorted(runs, key=lambda r: r.kind != "parent")
    for i, run in enumerate(parents_first, 1):
        head = f"[{i}/{len(runs)}] {run.run_name}"
        found = _already_here(client, exp_id, run)
        if found:
            reason, here[run.source_run_id] = found
            progress(f"{head}: skipped, {reason}")
            continue
        run_id, version = _import_run(client, exp_id, run, here)
        here[run.source_run_id] = run_id
        if run.kind == "parent":
            new_parents.append(run)
        model = f", model {run.model_name} v{version}" if version else ""
        progress(f"{head}: imported as run {run_id}{model}")
        done.append(run_id)
    for run in new_parents:  # an imported parent names its best trial by its id here
        best = run.tags.get(BEST_RUN)
        if best in here:
            client.set_tag(here[run.source_run_id], BEST_RUN, here[best])
