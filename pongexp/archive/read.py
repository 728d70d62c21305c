"""Reading an archive of ``pongexp export`` (``archive``), which is untrusted input.

Every JSON file is read bounded and checked field by field, no path in it may leave the
archive or a run's folder (``..``, absolute paths), a symlink anywhere in it is refused, and
nothing is unpickled (the model's weights are checked by ``policy_load.load_policy``).
"""

from __future__ import annotations

import os
import posixpath
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from pongexp.config import ConfigError, check_study_name, is_count, is_int, is_real, seed_of_tag
from pongexp.tracking.store import TAG
from pongexp.tracking.untrusted import check_test_games, read_format_json, read_json, read_yaml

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


PARENT_RUN = "mlflow.parentRunId"
BEST_RUN = "best.run_id"  # a tuning parent's best trial (tune.parent.log_parent writes it)


def archive_kind(status: Any, tags: dict[str, str]) -> str | None:
    """What an archive holds: ``"cell"`` (a FINISHED training run or tuning trial),
    ``"pruned"`` (a tuning trial its pruner stopped: KILLED, tagged ``pongexp.pruned``) or
    ``"parent"`` (a tuning study's parent run, FINISHED or still RUNNING); None otherwise (a
    run that failed, was stopped or is still training, the report run)."""
    if f"{TAG}tune_study" in tags:
        return "parent" if status in ("FINISHED", "RUNNING") else None
    if f"{TAG}cell" not in tags:
        return None
    if status == "FINISHED":
        return "cell"
    pruned = status == "KILLED" and tags.get(f"{TAG}pruned") == "true"
    return "pruned" if pruned and f"{TAG}trial" in tags else None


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
    end_time: int | None  # None: a tuning parent still RUNNING
    params: dict[str, str]
    tags: dict[str, str]
    metrics: dict[str, list[list]]
    eval_files: list[str]
    model_name: str | None
    model_tags: dict[str, str]
    kind: str  # archive_kind: "cell", "pruned" or "parent"


# --- reading ------------------------------------------------------------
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


def no_symlinks(root: Path) -> None:
    """Raise ArchiveError naming the first symlink under ``root`` (export and import)."""
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            if (Path(folder) / name).is_symlink():
                rel = (Path(folder) / name).relative_to(root)
                raise ArchiveError(f"archive {str(root)!r}: {str(rel)!r} is a symlink (refused)")


def valid_key(key: str) -> bool:
    """Whether MLflow takes ``key`` as a param, tag or metric name: the characters it allows,
    and a relative path already in normal form (no ``a//b``, ``/abc``, ``./abc``, ``..``)."""
    return (
        bool(KEY.fullmatch(key))
        and ".." not in key
        and not key.startswith("/")
        and posixpath.normpath(key) == key
    )


def _str_map(value: Any, label: str, max_chars: int) -> dict[str, str]:
    if not isinstance(value, dict):
        raise ArchiveError(f"{label} is not a JSON object")
    for k, v in value.items():
        if not valid_key(k):
            raise ArchiveError(f"{label}: key {k[:60]!r} is not a valid name")
        if not isinstance(v, str) or len(v) > max_chars:
            raise ArchiveError(f"{label}: {k!r} is not a string of at most {max_chars} chars")
    return value


def _int(value: Any, label: str) -> int:
    if not is_count(value) or value >= 2**63:
        raise ArchiveError(f"{label} is not a non-negative integer")
    return value


def read_manifest(root: Path) -> dict[str, Any]:
    label = f"archive {str(root)!r}: manifest.json"
    kind = (FORMAT, FORMAT_VERSION, "a pongexp archive manifest")
    path = _file(root, "manifest.json", label)
    manifest = read_format_json(path, label, MAX_JSON_BYTES, ArchiveError, kind)
    try:
        check_study_name(manifest.get("study"))
    except ConfigError as e:
        raise ArchiveError(f"{label}: {e}") from None
    _str_map(manifest.get("experiment_tags", {}), f"{label} experiment_tags", MAX_TAG_CHARS)
    runs = manifest.get("runs")
    if not isinstance(runs, list) or len(runs) > MAX_RUNS:
        raise ArchiveError(f"{label}: runs is not a list of at most {MAX_RUNS} folders")
    for name in runs:
        check_run_folder(name, label)
    return manifest


RUN_FOLDER = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,200}")


def check_run_folder(name: object, label: str) -> str:
    """``name`` if it is a plain folder name under ``runs/`` (letters, digits, ``_ . -``; no
    ``..``), the one rule export writes by and import reads by; else ArchiveError."""
    if not isinstance(name, str) or not RUN_FOLDER.fullmatch(name):
        raise ArchiveError(f"{label}: run folder {str(name)[:60]!r} is not a plain name")
    if ".." in name:
        raise ArchiveError(f"{label}: run folder {name!r} leaves runs/")
    return name


def _read_run(root: Path, name: str, study: str) -> ArchivedRun:
    """The run in ``runs/NAME`` of the archive at ``root``, every file of it checked."""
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
    run_name = run.get("run_name")
    if not isinstance(run_name, str) or name != f"{run_name}-{source}":
        raise ArchiveError(f"{label}: run_name {str(run_name)[:60]!r} does not match its folder")
    params = _str_map(run.get("params"), f"{label}: params", MAX_PARAM_CHARS)
    tags, kind = _run_tags(run, run_name=run_name, study=study, label=label)
    metrics = _read_metrics(folder, label)
    evals = _eval_files(run, folder, params.get("game", "pong"), label)
    model_name, model_tags = _run_model(run, folder, kind=kind, tags=tags, study=study, label=label)
    return ArchivedRun(
        folder,
        source,
        run_name,
        run["status"],
        _int(run.get("start_time"), f"{label}: start_time"),
        None
        if run["status"] == "RUNNING" and run.get("end_time") is None
        else _int(run.get("end_time"), f"{label}: end_time"),
        params,
        tags,
        metrics,
        evals,
        model_name,
        model_tags,
        kind,
    )


def _run_tags(run: dict, *, run_name: str, study: str, label: str) -> tuple[dict[str, str], str]:
    """The run's tags, checked (its study, name, cell and parent), and its ``archive_kind``."""
    tags = _str_map(run.get("tags"), f"{label}: tags", MAX_TAG_CHARS)
    kind = archive_kind(run.get("status"), tags)
    if kind is None:
        raise ArchiveError(
            f"{label}: status {str(run.get('status'))[:20]!r} is not FINISHED (nor a pruned "
            "trial's KILLED, nor a tuning parent's RUNNING)"
        )
    if tags.get(f"{TAG}study") != study:
        raise ArchiveError(f"{label}: tags do not name a run of study {study!r}")
    if tags.get("mlflow.runName", run_name) != run_name:
        raise ArchiveError(f"{label}: tag mlflow.runName is not its run_name {run_name!r}")
    _cell_tags(tags, study, f"{label}: tags")
    parent = tags.get(PARENT_RUN)
    if parent is not None and (kind == "parent" or not RUN_ID.fullmatch(parent)):
        raise ArchiveError(f"{label}: {PARENT_RUN} {parent[:60]!r} is not a trial's parent")
    return tags, kind


def _read_metrics(folder: Path, label: str) -> dict[str, list[list]]:
    """The run's ``metrics.json``: per metric name, its [step, timestamp, value] records."""
    metrics = read_json(
        _file(folder, "metrics.json", label),
        f"{label}: metrics.json",
        MAX_METRICS_BYTES,
        ArchiveError,
    )
    if not isinstance(metrics, dict):
        raise ArchiveError(f"{label}: metrics.json is not a JSON object")
    for key, rows in metrics.items():
        if not isinstance(key, str) or not valid_key(key) or not isinstance(rows, list):
            raise ArchiveError(f"{label}: metric {str(key)[:60]!r} is not a name with a list")
        for row in rows:
            if not (
                isinstance(row, list)
                and len(row) == 3
                and all(is_int(x) for x in row[:2])
                and 0 <= row[0] < 2**63
                and 0 <= row[1] < 2**63
                and isinstance(row[2], (int, float))
                and not isinstance(row[2], bool)
            ):
                raise ArchiveError(
                    f"{label}: metric {key!r} has a record that is not [step, timestamp, value]"
                )
            if not is_real(row[2]):  # NaN, an infinity, an int no float holds
                raise ArchiveError(
                    f"{label}: metric {key!r} at step {row[0]} holds a value that is not a "
                    "finite number (NaN, an infinity, or beyond a float's range)"
                )
    return metrics


def _eval_files(run: dict, folder: Path, game: str, label: str) -> list[str]:
    """The run's ``artifacts``: its cached test games on ``game``, each file checked."""
    evals = run.get("artifacts", [])
    if (
        not isinstance(evals, list)
        or len(evals) > 1000
        or not all(isinstance(p, str) for p in evals)
    ):
        raise ArchiveError(f"{label}: artifacts is not a list of paths")
    for rel in evals:
        path = _file(folder, rel, label)
        if not EVAL_FILE.fullmatch(rel):
            raise ArchiveError(f"{label}: artifact {rel!r} is not eval/test_rewards-G*-S*.json")
        check_eval_file(path, rel, game, label)
    return evals


def _run_model(
    run: dict, folder: Path, *, kind: str, tags: dict[str, str], study: str, label: str
) -> tuple[str | None, dict[str, str]]:
    """The name and tags of the run's registered model (None and no tags: it has none), its
    folder checked; only a finished training run has one, the model of its method."""
    model = run.get("model")
    if model is None:
        return None, {}
    if kind != "cell":
        raise ArchiveError(f"{label}: only a finished training run has a model")
    if not isinstance(model, dict) or not re.fullmatch(
        r"pong-[a-z]{1,20}-[a-z]{1,20}", str(model.get("name"))
    ):
        raise ArchiveError(f"{label}: model is not {{name: pong-ALGORITHM-MEMORY, tags}}")
    model_name = model["name"]
    if model_name != f"pong-{tags.get(f'{TAG}algorithm')}-{tags.get(f'{TAG}memory')}":
        raise ArchiveError(f"{label}: model {model_name!r} is not the model of its method")
    model_tags = _str_map(model.get("tags", {}), f"{label}: model tags", MAX_TAG_CHARS)
    _cell_tags(model_tags, study, f"{label}: model tags")
    _check_model(folder, label)
    return model_name, model_tags


def check_eval_file(path: Path, rel: str, game: str, label: str) -> None:
    """Raise a one-line ArchiveError unless ``path`` holds sound cached test games for the
    name ``rel`` (``eval/test_rewards-G{games}-S{seed}.json``) of a run on ``game``."""
    cached = read_json(path, f"{label}: {rel}", MAX_JSON_BYTES, ArchiveError)
    games = int(re.search(r"-G([0-9]+)-", rel)[1])
    check_test_games(cached, games=games, game=game, label=f"{label}: {rel}", error=ArchiveError)


def _cell_tags(tags: dict[str, str], study: str, label: str) -> None:
    """The cell tags the report and grid read back: the study is the archive's, the seed a
    number (as ``tracking.cell_tags`` writes them)."""
    if tags.get(f"{TAG}study", study) != study:
        raise ArchiveError(f"{label}: {TAG}study {tags[f'{TAG}study'][:60]!r} is not {study!r}")
    seed = tags.get(f"{TAG}seed", "0")
    if seed_of_tag(seed) is None:
        raise ArchiveError(f"{label}: {TAG}seed {seed[:20]!r} is not a seed")


def _check_model(folder: Path, label: str) -> None:
    """The model folder holds a pongexp MLmodel (whose python_function flavor, if any, is
    pongexp's own) and a policy that loads without unpickling."""
    from pongexp.tracking.policy_files import FLAVOR_NAME, ModelLoadError
    from pongexp.tracking.policy_load import load_policy

    for name in MODEL_FILES:
        _file(folder, f"model/{name}", label)
    mlmodel = folder / "model" / "MLmodel"
    spec = read_yaml(mlmodel, f"{label}: model/MLmodel", MAX_JSON_BYTES, ArchiveError)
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
    no_symlinks(root)
    manifest = read_manifest(root)
    runs = [_read_run(root, name, manifest["study"]) for name in manifest["runs"]]
    parents = {r.source_run_id for r in runs if r.kind == "parent"}
    for r in runs:
        parent = r.tags.get(PARENT_RUN)
        if parent is not None and parent not in parents:
            raise ArchiveError(
                f"archive run {r.folder.name!r}: its parent run {parent} is not in the archive"
            )
    return manifest, runs
