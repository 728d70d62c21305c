"""A study's finished runs out of one MLflow store and into another: ``export`` / ``import``.

An archive is a folder, text first (only the model weights are binary), diff-friendly and
rewritten byte for byte the same when nothing changed::

    manifest.json                       format, format_version, study, experiment tags, runs
    runs/RUN_NAME-SOURCE_RUN_ID/
      run.json                          name, status, times, params, tags, model, artifacts
      metrics.json                      {key: [[step, timestamp_ms, value], ...]}, a record a line
      eval/test_rewards-G{games}-S{seed}.json   the report's cached test games
      model/MLmodel, policy.json, weights.pt    the registered model version's files

No checkpoints, no replay, no report run. SOURCE_RUN_ID is the run's id in the store it was
trained in; an imported run carries it as tag ``pongexp.imported_from`` (so importing twice adds
nothing, and exporting an imported run writes the same folder again).

An archive is untrusted input: every JSON file is read bounded and checked, no path in it may
leave the archive or a run's folder, a symlink anywhere is refused, nothing is unpickled (the
weights are checked by ``model_io.load_policy``), and the whole archive is checked before the
target store is written.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from pongexp.config import ConfigError, check_study_name
from pongexp.tracking import (
    TAG,
    experiment_id,
    init_store,
    mlflow_client,
    quoted,
)
from pongexp.untrusted import read_json

FORMAT = "pongexp-archive"
FORMAT_VERSION = 1
IMPORTED_FROM = f"{TAG}imported_from"
MODEL_FILES = ("MLmodel", "policy.json", "weights.pt")
EVAL_FILE = re.compile(r"eval/test_rewards-G[0-9]{1,9}-S[0-9]{1,12}\.json")
RUN_ID = re.compile(r"[0-9a-f]{32}")
KEY = re.compile(r"[A-Za-z0-9_.\-/ :]{1,250}")
MAX_JSON_BYTES = 1 << 20  # manifest, run.json, an eval file, MLmodel
MAX_METRICS_BYTES = 64 << 20  # a 1M-step run's histories are a few MB
MAX_RUNS = 10_000
MAX_PARAM_CHARS, MAX_TAG_CHARS = 6000, 8000  # MLflow's own limits


class ArchiveError(RuntimeError):
    """An archive cannot be written or read; one line."""


@dataclass(frozen=True)
class ArchivedRun:
    """One run of an archive, checked."""

    folder: Path
    source_run_id: str
    run_name: str
    status: str
    start_time: int
    end_time: int
    params: dict[str, str]
    tags: dict[str, str]
    metrics: dict[str, list[list]]
    eval_files: list[str]
    model_name: str | None
    model_tags: dict[str, str]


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


def finished_runs(client, exp_id: str) -> list:
    """The experiment's FINISHED training runs (those with a ``pongexp.cell`` tag)."""
    runs, token = [], None
    while True:
        page = client.search_runs(
            [exp_id], "attributes.status = 'FINISHED'", max_results=1000, page_token=token
        )
        runs += [r for r in page if f"{TAG}cell" in r.data.tags]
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


def _export_run(client, uri: str, run, out: Path) -> None:
    """Write ``run`` into the empty folder ``out``."""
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
        for path in evals:
            (out / "eval").mkdir(exist_ok=True)
            shutil.copyfile(client.download_artifacts(run_id, path, tmp), out / path)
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
        "tags": {k: v for k, v in run.data.tags.items() if k != IMPORTED_FROM},
        "model": model,
        "artifacts": evals,
    }
    (out / "run.json").write_text(_dump(record))
    (out / "metrics.json").write_text(_dump_metrics(metrics))


def export_study(
    study: str, archive: str | Path, tracking_uri: str | None = None, progress=print
) -> int:
    """Write the study's finished runs into ``archive`` (created if missing; runs already in it
    are rewritten, runs only in it are kept). Returns how many runs were written."""
    root = Path(archive)
    if root.exists() and not root.is_dir():
        raise ArchiveError(f"archive {str(root)!r} is not a folder")
    if not root.parent.is_dir():
        raise ArchiveError(f"archive {str(root)!r}: folder {str(root.parent)!r} does not exist")
    kept: list[str] = []
    if (root / "manifest.json").exists():
        manifest = _read_manifest(root)
        if manifest["study"] != study:
            raise ArchiveError(
                f"archive {str(root)!r} holds study {manifest['study']!r}, not {study!r}"
            )
        kept = manifest["runs"]
    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    exp = client.get_experiment_by_name(study)
    if exp is None:
        raise ArchiveError(f"no experiment named {study!r} in tracking store {uri!r}")
    runs = finished_runs(client, exp.experiment_id)
    if not runs:
        raise ArchiveError(f"study {study!r} has no finished runs in tracking store {uri!r}")
    (root / "runs").mkdir(parents=True, exist_ok=True)
    folders = []
    for i, run in enumerate(runs, 1):
        source = run.data.tags.get(IMPORTED_FROM, run.info.run_id)
        folder = f"{run.info.run_name}-{source}"
        staging = Path(tempfile.mkdtemp(prefix=f".{folder}.", dir=root / "runs"))
        try:
            _export_run(client, uri, run, staging)
            shutil.rmtree(root / "runs" / folder, ignore_errors=True)
            staging.rename(root / "runs" / folder)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        folders.append(folder)
        progress(f"[{i}/{len(runs)}] {run.info.run_name}: run {run.info.run_id} -> runs/{folder}")
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "study": study,
        "experiment_tags": {k: v for k, v in exp.tags.items() if not k.startswith("mlflow.")},
        "runs": sorted(set(kept) | set(folders)),
    }
    (root / "manifest.json").write_text(_dump(manifest))
    return len(runs)


# --- reading and checking an archive ------------------------------------------------------------
def _file(root: Path, rel: str, label: str) -> Path:
    """``root/rel`` if it is a regular file inside ``root``; ``rel`` is relative, without ``..``."""
    path = PurePosixPath(rel)
    if path.is_absolute() or rel.startswith("\\") or re.match(r"^[A-Za-z]:", rel):
        raise ArchiveError(f"{label}: path {rel!r} is absolute")
    if ".." in path.parts or "\\" in rel:
        raise ArchiveError(f"{label}: path {rel!r} leaves its folder")
    full = root.joinpath(*path.parts)
    if full.is_symlink() or not full.is_file():
        raise ArchiveError(f"{label}: {rel!r} is not a file in the archive")
    if root.resolve() not in full.resolve().parents:
        raise ArchiveError(f"{label}: path {rel!r} leaves its folder")
    return full


def _no_symlinks(root: Path) -> None:
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            if (Path(folder) / name).is_symlink():
                rel = (Path(folder) / name).relative_to(root)
                raise ArchiveError(f"archive {str(root)!r}: {str(rel)!r} is a symlink (refused)")


def _str_map(value: Any, label: str, max_chars: int) -> dict[str, str]:
    if not isinstance(value, dict):
        raise ArchiveError(f"{label} is not a JSON object")
    for k, v in value.items():
        if not KEY.fullmatch(k) or ".." in k:
            raise ArchiveError(f"{label}: key {k[:60]!r} is not a valid name")
        if not isinstance(v, str) or len(v) > max_chars:
            raise ArchiveError(f"{label}: {k!r} is not a string of at most {max_chars} chars")
    return value


def _int(value: Any, label: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**63:
        raise ArchiveError(f"{label} is not a non-negative integer")
    return value


def _read_manifest(root: Path) -> dict[str, Any]:
    label = f"archive {str(root)!r}: manifest.json"
    manifest = read_json(_file(root, "manifest.json", label), label, MAX_JSON_BYTES, ArchiveError)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ArchiveError(f"{label} is not a pongexp archive manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ArchiveError(
            f"{label}: format version {manifest.get('format_version')!r} is not "
            f"{FORMAT_VERSION} (written by another pongexp version)"
        )
    try:
        check_study_name(manifest.get("study"))
    except ConfigError as e:
        raise ArchiveError(f"{label}: {e}") from None
    _str_map(manifest.get("experiment_tags", {}), f"{label} experiment_tags", MAX_TAG_CHARS)
    runs = manifest.get("runs")
    if not isinstance(runs, list) or len(runs) > MAX_RUNS:
        raise ArchiveError(f"{label}: runs is not a list of at most {MAX_RUNS} folders")
    for name in runs:
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,200}", name):
            raise ArchiveError(f"{label}: run folder {str(name)[:60]!r} is not a plain name")
        if ".." in name:
            raise ArchiveError(f"{label}: run folder {name!r} leaves runs/")
    return manifest


def _read_run(root: Path, name: str, study: str) -> ArchivedRun:
    folder = root / "runs" / name
    label = f"archive run {name!r}"
    if folder.is_symlink() or not folder.is_dir():
        raise ArchiveError(f"{label}: folder runs/{name} is missing")
    run = read_json(
        _file(folder, "run.json", label), f"{label}: run.json", MAX_JSON_BYTES, ArchiveError
    )
    if not isinstance(run, dict):
        raise ArchiveError(f"{label}: run.json is not a JSON object")
    source = run.get("source_run_id")
    if not isinstance(source, str) or not RUN_ID.fullmatch(source):
        raise ArchiveError(f"{label}: source_run_id {str(source)[:60]!r} is not a run id")
    if run.get("status") != "FINISHED":
        raise ArchiveError(f"{label}: status {run.get('status')!r} is not FINISHED")
    run_name = run.get("run_name")
    if not isinstance(run_name, str) or name != f"{run_name}-{source}":
        raise ArchiveError(f"{label}: run_name {str(run_name)[:60]!r} does not match its folder")
    params = _str_map(run.get("params"), f"{label}: params", MAX_PARAM_CHARS)
    tags = _str_map(run.get("tags"), f"{label}: tags", MAX_TAG_CHARS)
    if tags.get(f"{TAG}study") != study or f"{TAG}cell" not in tags:
        raise ArchiveError(f"{label}: tags do not name a cell of study {study!r}")
    metrics = read_json(
        _file(folder, "metrics.json", label),
        f"{label}: metrics.json",
        MAX_METRICS_BYTES,
        ArchiveError,
    )
    if not isinstance(metrics, dict):
        raise ArchiveError(f"{label}: metrics.json is not a JSON object")
    for key, rows in metrics.items():
        if not KEY.fullmatch(key) or ".." in key or not isinstance(rows, list):
            raise ArchiveError(f"{label}: metric {key[:60]!r} is not a name with a list")
        for row in rows:
            if not (
                isinstance(row, list)
                and len(row) == 3
                and all(isinstance(x, int) and not isinstance(x, bool) for x in row[:2])
                and isinstance(row[2], (int, float))
                and not isinstance(row[2], bool)
            ):
                raise ArchiveError(
                    f"{label}: metric {key!r} has a record that is not [step, timestamp, value]"
                )
    evals = run.get("artifacts", [])
    if not isinstance(evals, list) or not all(isinstance(p, str) for p in evals):
        raise ArchiveError(f"{label}: artifacts is not a list of paths")
    for rel in evals:
        path = _file(folder, rel, label)
        if not EVAL_FILE.fullmatch(rel):
            raise ArchiveError(f"{label}: artifact {rel!r} is not eval/test_rewards-G*-S*.json")
        cached = read_json(path, f"{label}: {rel}", MAX_JSON_BYTES, ArchiveError)
        rewards = cached.get("rewards") if isinstance(cached, dict) else None
        if not isinstance(rewards, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in rewards
        ):
            raise ArchiveError(f"{label}: {rel} has no list of rewards")
    model = run.get("model")
    model_name, model_tags = None, {}
    if model is not None:
        if not isinstance(model, dict) or not re.fullmatch(
            r"pong-[a-z]{1,20}-[a-z]{1,20}", str(model.get("name"))
        ):
            raise ArchiveError(f"{label}: model is not {{name: pong-ALGORITHM-MEMORY, tags}}")
        model_name = model["name"]
        model_tags = _str_map(model.get("tags", {}), f"{label}: model tags", MAX_TAG_CHARS)
        _check_model(folder, label)
    return ArchivedRun(
        folder,
        source,
        run_name,
        run["status"],
        _int(run.get("start_time"), f"{label}: start_time"),
        _int(run.get("end_time"), f"{label}: end_time"),
        params,
        tags,
        metrics,
        evals,
        model_name,
        model_tags,
    )


def _check_model(folder: Path, label: str) -> None:
    """The model folder holds a pongexp MLmodel and a policy that loads without unpickling."""
    import yaml

    from pongexp.model_io import FLAVOR_NAME, ModelLoadError, load_policy

    for name in MODEL_FILES:
        _file(folder, f"model/{name}", label)
    mlmodel = folder / "model" / "MLmodel"
    if mlmodel.stat().st_size > MAX_JSON_BYTES:
        raise ArchiveError(f"{label}: model/MLmodel is too large")
    try:
        spec = yaml.safe_load(mlmodel.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError):
        raise ArchiveError(f"{label}: model/MLmodel is not valid YAML") from None
    if not isinstance(spec, dict) or FLAVOR_NAME not in (spec.get("flavors") or {}):
        raise ArchiveError(f"{label}: model/MLmodel is not a model of the pongexp flavor")
    try:
        load_policy(str(folder / "model"))
    except ModelLoadError as e:
        raise ArchiveError(f"{label}: {e}") from None


def read_archive(archive: str | Path) -> tuple[dict[str, Any], list[ArchivedRun]]:
    """The manifest and every run of ``archive``, all checked (raises ArchiveError)."""
    root = Path(archive)
    if not root.is_dir():
        raise ArchiveError(f"archive {str(root)!r} is not a folder")
    _no_symlinks(root)
    manifest = _read_manifest(root)
    return manifest, [_read_run(root, name, manifest["study"]) for name in manifest["runs"]]


# --- import ------------------------------------------------------------------------------------
def _discard(client, run_id: str) -> None:
    """Remove a half-imported run and any model version made from it."""
    for version in client.search_model_versions(f"run_id = '{run_id}'"):
        client.delete_model_version(version.name, version.version)
    client.delete_run(run_id)


def _already_here(client, exp_id: str, run: ArchivedRun) -> str | None:
    """Why ``run`` need not be imported (its run, an import of it, its cell finished), or
    None; a half-done import of it is discarded."""
    from mlflow.exceptions import MlflowException

    try:
        if client.get_run(run.source_run_id).info.lifecycle_stage == "active":
            return f"its own run {run.source_run_id} is in this store"
    except MlflowException:
        pass
    flt = f"tags.`{IMPORTED_FROM}` = '{run.source_run_id}'"
    for found in client.search_runs([exp_id], flt):
        if found.info.status == "FINISHED":
            return f"already imported as run {found.info.run_id}"
        _discard(client, found.info.run_id)
    flt = (
        f"tags.`{TAG}cell` = '{quoted(run.tags[f'{TAG}cell'])}' and attributes.status = 'FINISHED'"
    )
    for found in client.search_runs([exp_id], flt, max_results=1):
        return f"its cell already finished here in run {found.info.run_id}"
    return None


def _register(client, exp_id: str, run_id: str, run: ArchivedRun) -> str:
    """Register the archived model files as a new version of ``run.model_name``; the same
    MLflow calls as ``model_io.log_policy``, with the files as they are."""
    from mlflow.entities import LoggedModelOutput
    from mlflow.exceptions import MlflowException

    from pongexp.model_io import FLAVOR_NAME

    logged = client.create_logged_model(
        exp_id, name="model", source_run_id=run_id, model_type=FLAVOR_NAME
    )
    client.log_outputs(run_id, [LoggedModelOutput(logged.model_id, step=0)])
    client.log_model_artifacts(logged.model_id, str(run.folder / "model"))
    try:
        client.create_registered_model(run.model_name)
    except MlflowException as e:
        if e.error_code not in ("RESOURCE_ALREADY_EXISTS", "ALREADY_EXISTS"):
            raise
    tags = {**run.model_tags, f"{TAG}run_id": run_id, IMPORTED_FROM: run.source_run_id}
    version = client.create_model_version(  # the artifact location, as log_policy does: a
        run.model_name,  # models:/m-ID source is looked up on MLflow's global tracking URI
        logged.artifact_location,
        run_id=run_id,
        tags=tags,
        await_creation_for=60,
        model_id=logged.model_id,
    )
    return str(version.version)


def _import_run(client, exp_id: str, run: ArchivedRun) -> tuple[str, str | None]:
    """Recreate ``run`` (FINISHED last, so a crash leaves it unfinished and discarded on the
    next import); returns (its new run id, its model version)."""
    from mlflow.entities import Metric, Param

    tags = {**run.tags, IMPORTED_FROM: run.source_run_id}
    new = client.create_run(exp_id, start_time=run.start_time, tags=tags, run_name=run.run_name)
    run_id = new.info.run_id
    try:
        params = [Param(k, v) for k, v in run.params.items()]
        for i in range(0, len(params), 100):
            client.log_batch(run_id, params=params[i : i + 100])
        metrics = [
            Metric(key, float(value), timestamp, step)
            for key, rows in run.metrics.items()
            for step, timestamp, value in rows
        ]
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i : i + 1000])
        for rel in run.eval_files:
            client.log_artifact(run_id, str(run.folder / rel), "eval")
        version = _register(client, exp_id, run_id, run) if run.model_name else None
        client.set_terminated(run_id, status=run.status, end_time=run.end_time)
    except BaseException:
        _discard(client, run_id)
        raise
    return run_id, version


def import_archive(
    archive: str | Path, tracking_uri: str | None = None, progress: Callable = print
) -> tuple[int, int]:
    """Import every run of ``archive`` not yet in the store; returns (imported, skipped).

    The whole archive is checked first: a bad one raises ArchiveError and writes nothing."""
    manifest, runs = read_archive(archive)
    study = manifest["study"]
    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    created = client.get_experiment_by_name(study) is None
    exp_id = experiment_id(client, study, uri)
    if created:
        for key, value in manifest.get("experiment_tags", {}).items():
            client.set_experiment_tag(exp_id, key, value)
    imported = 0
    for i, run in enumerate(runs, 1):
        head = f"[{i}/{len(runs)}] {run.run_name}"
        reason = _already_here(client, exp_id, run)
        if reason:
            progress(f"{head}: skipped, {reason}")
            continue
        run_id, version = _import_run(client, exp_id, run)
        model = f", model {run.model_name} v{version}" if version else ""
        progress(f"{head}: imported as run {run_id}{model}")
        imported += 1
    return imported, len(runs) - imported
