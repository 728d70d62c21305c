"""A study's finished runs written out of an MLflow store as an archive: ``export``.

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

An archive is untrusted input: ``archive.read`` reads and checks it, and
``archive.import_runs`` opens the target store only once the whole archive is checked.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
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
    ArchiveError,
    archive_kind,
    check_eval_file,
    check_run_folder,
    no_symlinks,
    read_manifest,
)
from pongexp.tracking.cell_lock import process_start
from pongexp.tracking.run import IMPORTING
from pongexp.tracking.store import TAG, mlflow_client, quoted
from pongexp.tracking.store_setup import init_store

__all__ = ["export_study"]

# tags whose value is a run id of the same store: a trial's parent, a parent's best trial
RUN_ID_TAGS = (PARENT_RUN, BEST_RUN)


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
    kept = _kept_folders(root, study)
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
            _write_run_folder(client, uri, run, root / "runs" / folder, sources)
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


def _kept_folders(root: Path, study: str) -> list[str]:
    """The run folders of the archive at ``root`` that an export into it keeps (those its
    manifest lists; none for a new archive), once it is checked to be ``study``'s."""
    if root.exists() and not root.is_dir():
        raise ArchiveError(f"archive {str(root)!r} is not a folder")
    if not root.parent.is_dir():
        raise ArchiveError(f"archive {str(root)!r}: folder {str(root.parent)!r} does not exist")
    if root.is_dir():  # a symlink would be written through, and import refuses it
        no_symlinks(root)
    if not (root / "manifest.json").exists():
        return []
    manifest = read_manifest(root)
    if manifest["study"] != study:
        raise ArchiveError(
            f"archive {str(root)!r} holds study {manifest['study']!r}, not {study!r}"
        )
    return [name for name in manifest["runs"] if (root / "runs" / name).is_dir()]


def _write_run_folder(client, uri: str, run, folder: Path, sources: dict[str, str]) -> None:
    """Write ``run`` (``_export_run``) into a staging folder beside ``folder``, which then
    takes its place: a run folder is never half written (a killed export leaves the staging
    folder, which the next export removes)."""
    prefix = f".{folder.name}{STAGING}{os.getpid()}-"
    staging = Path(tempfile.mkdtemp(prefix=prefix, dir=folder.parent))
    try:
        _export_run(client, uri, run, staging, sources)
        shutil.rmtree(folder, ignore_errors=True)
        staging.rename(folder)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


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
