"""A study's finished runs out of one MLflow store and into another: ``export`` / ``import``.

An archive is a folder, text first (only the model weights are binary), diff-friendly and
rewritten byte for byte the same when nothing changed::

    manifest.json                       format, format_version, study, experiment tags, runs
    runs/RUN_NAME-SOURCE_RUN_ID/        a finished run; a tuning study's trials (complete or
                                        pruned) and their parent run too
      run.json                          name, status, times, params, tags, model, artifacts
      metrics.json                      {key: [[step, timestamp_ms, value], ...]}, a record a line
      eval/test_rewards-G{games}-S{seed}.json   the report's cached test games
      model/MLmodel, policy.json, weights.pt    the registered model version's files

No checkpoints, no replay, no report run. SOURCE_RUN_ID is the run's id in the store it was
trained in; an imported run carries it as tag ``pongexp.imported_from`` (so importing twice adds
nothing, and exporting an imported run writes the same folder again). An imported trial is nested
under its parent's import (or under the parent run of the same Optuna study that the store
already has), so a tuning study that moves between stores keeps one parent.

An archive is untrusted input (``archive.read`` reads and checks it): the whole archive is
checked before the target store is opened.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pongexp.archive.read import (
    BEST_RUN,
    EVAL_FILE,
    FORMAT,
    FORMAT_VERSION,
    IMPORTED_FROM,
    MODEL_FILES,
    PARENT_RUN,
    ArchivedRun,
    ArchiveError,
    archive_kind,
    check_eval_file,
    check_run_folder,
    no_symlinks,
    read_archive,
    read_manifest,
)
from pongexp.runtime import stop_signals
from pongexp.tracking.cell_lock import process_start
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

__all__ = ["ArchiveError", "IMPORTED_FROM", "export_study", "import_archive", "read_archive"]

# tags whose value is a run id of the same store: a trial's parent, a parent's best trial
RUN_ID_TAGS = (PARENT_RUN, BEST_RUN)


# --- export ------------------------------------------------------------------------------------
def _dump(value: Any) -> str:
    return json.dumps(value, indent=1, sort_keys=True) + "\n"


def _dump_metrics(metrics: dict[str, list[list]]) -> str:
    """``{key: [[step, timestamp, value], ...]}`` with one record a line (diffs stay small)."""
    blocks = [
        f"{json.dumps(key)}: [\n" + ",\n".join(json.dumps(r) for r in rows) + "\n]"
        for key, rows in sorted(metrics.items())
    ]
    return "{\n" + ",\n".join(blocks) + "\n}\n"


def archived_runs(client, exp_id: str) -> list:
    """The experiment's runs an archive holds (``archive.read.archive_kind``): FINISHED
    training runs, pruned tuning trials and tuning parents (none half-imported)."""
    runs, token = [], None
    while True:
        page = client.search_runs([exp_id], "", max_results=1000, page_token=token)
        runs += [
            r
            for r in page
            if archive_kind(r.info.status, r.data.tags) and IMPORTING not in r.data.tags
        ]
        token = page.token
        if not token:
            return sorted(runs, key=lambda r: r.info.run_name)


def _model_version(client, run):
    """The registered version of ``run``'s model, or None."""
    tags = run.data.tags
    name = f"pong-{tags.get(f'{TAG}algorithm')}-{tags.get(f'{TAG}memory')}"
    for version in client.search_model_versions(f"name = '{quoted(name)}'"):
        if version.run_id == run.info.run_id:
            return version
    return None


def _export_run(client, uri: str, run, out: Path, sources: dict[str, str]) -> None:
    """Write ``run`` into the empty folder ``out``; ``sources`` maps this store's run ids to
    the archive's (an imported run keeps the id it came with), for the tags naming a run."""
    import mlflow.artifacts

    run_id = run.info.run_id
    metrics = {
        key: sorted([m.step, m.timestamp, m.value] for m in client.get_metric_history(run_id, key))
        for key in run.data.metrics
    }
    evals = sorted(
        a.path for a in client.list_artifacts(run_id, "eval") if EVAL_FILE.fullmatch(a.path)
    )
    with tempfile.TemporaryDirectory() as tmp:
        for path in evals:  # what import would refuse is refused here, before it is written
            (out / "eval").mkdir(exist_ok=True)
            shutil.copyfile(client.download_artifacts(run_id, path, tmp), out / path)
            label = f"run {run_id} ({run.info.run_name[:60]!r})"
            check_eval_file(out / path, path, run.data.params.get("game", "pong"), label)
    model = None
    version = _model_version(client, run)
    if version is not None:
        (out / "model").mkdir()
        root = client.get_model_version_download_uri(version.name, version.version)
        with tempfile.TemporaryDirectory() as tmp:
            for name in MODEL_FILES:
                got = mlflow.artifacts.download_artifacts(
                    artifact_uri=f"{root.rstrip('/')}/{name}",
                    dst_path=tmp,
                    tracking_uri=uri,
                )
                shutil.copyfile(got, out / "model" / name)
        skip = (f"{TAG}run_id", IMPORTED_FROM)  # set again to this store's ids on import
        model = {
            "name": version.name,
            "tags": {k: v for k, v in version.tags.items() if k not in skip},
        }
    record = {
        "source_run_id": run.data.tags.get(IMPORTED_FROM, run_id),
        "run_name": run.info.run_name,
        "status": run.info.status,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
        "params": run.data.params,
        "tags": {
            k: sources.get(v, v) if k in RUN_ID_TAGS else v
            for k, v in run.data.tags.items()
            if k != IMPORTED_FROM
        },
        "model": model,
        "artifacts": evals,
    }
    (out / "run.json").write_text(_dump(record))
    (out / "metrics.json").write_text(_dump_metrics(metrics))


def export_study(
    study: str, archive: str | Path, tracking_uri: str | None = None, progress=print
) -> int:
    """Write the study's finished runs (and its tuning trials and their parents) into
    ``archive`` (created if missing; runs already in it are rewritten, runs only in it are
    kept). Returns how many runs were written."""
    root = Path(archive)
    if root.exists() and not root.is_dir():
        raise ArchiveError(f"archive {str(root)!r} is not a folder")
    if not root.parent.is_dir():
        raise ArchiveError(f"archive {str(root)!r}: folder {str(root.parent)!r} does not exist")
    if root.is_dir():  # a symlink would be written through, and import refuses it
        no_symlinks(root)
    kept: list[str] = []
    if (root / "manifest.json").exists():
        manifest = read_manifest(root)
        if manifest["study"] != study:
            raise ArchiveError(
                f"archive {str(root)!r} holds study {manifest['study']!r}, not {study!r}"
            )
        kept = [name for name in manifest["runs"] if (root / "runs" / name).is_dir()]
    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    exp = client.get_experiment_by_name(study)
    if exp is None:
        raise ArchiveError(f"no experiment named {study!r} in tracking store {uri!r}")
    runs = archived_runs(client, exp.experiment_id)
    if not runs:
        raise ArchiveError(f"study {study!r} has no finished runs in tracking store {uri!r}")
    sources = {r.info.run_id: r.data.tags.get(IMPORTED_FROM, r.info.run_id) for r in runs}
    names = {}
    for run in runs:  # every folder name checked before anything is written
        label = f"run {run.info.run_id} (named {run.info.run_name[:60]!r} in MLflow)"
        folder = f"{run.info.run_name}-{sources[run.info.run_id]}"
        names[run.info.run_id] = check_run_folder(folder, label)
    made = [p for p in (root, root / "runs") if not p.exists()]  # removed again if left empty
    folders: list[str] = []
    try:
        (root / "runs").mkdir(parents=True, exist_ok=True)
        remove_stale_staging(root / "runs")
        for i, run in enumerate(runs, 1):
            folder = names[run.info.run_id]
            prefix = f".{folder}{STAGING}{os.getpid()}-"
            staging = Path(tempfile.mkdtemp(prefix=prefix, dir=root / "runs"))
            try:
                _export_run(client, uri, run, staging, sources)
                shutil.rmtree(root / "runs" / folder, ignore_errors=True)
                staging.rename(root / "runs" / folder)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
            folders.append(folder)
            progress(
                f"[{i}/{len(runs)}] {run.info.run_name}: run {run.info.run_id} -> runs/{folder}"
            )
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "study": study,
            "experiment_tags": {k: v for k, v in exp.tags.items() if not k.startswith("mlflow.")},
            "runs": sorted(set(kept) | set(folders)),
        }
        _write_whole(root / "manifest.json", _dump(manifest))
    except (OSError, ArchiveError) as e:  # a full disk, a read-only folder, a damaged file
        for path in reversed(made):
            with contextlib.suppress(OSError):
                path.rmdir()  # only if empty
        done = f"{len(folders)} of {len(runs)} run(s) were written, the manifest is as it was"
        if isinstance(e, ArchiveError):
            raise ArchiveError(f"{e}; {done}") from None
        why = e.strerror or type(e).__name__
        raise ArchiveError(f"archive {str(root)!r} cannot be written: {why}; {done}") from None
    return len(runs)


STAGING = ".staging-"  # runs/.FOLDER.staging-PID-XXXXXXXX: a run folder PID is writing
# a staging folder of a killed export: of this pid-less form (earlier exports), or its pid dead
STALE = re.compile(r"\..+\.(?:staging-(\d+)-)?[a-z0-9_]{8}")


def remove_stale_staging(runs: Path) -> None:
    """Remove the staging folders under ``runs`` that an export killed meanwhile (SIGKILL)
    left behind; those of a live export are kept."""
    for path in runs.iterdir():
        found = STALE.fullmatch(path.name)
        if not found or path.is_symlink() or not path.is_dir():
            continue
        pid = found[1]
        if pid is None or not process_start(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def _write_whole(path: Path, text: str) -> None:
    """Write ``path`` through a temporary file beside it: a full disk leaves the old one."""
    tmp = path.with_name(f".{path.name}.new")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# --- import ------------------------------------------------------------------------------------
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
