"""Checkpoints of a training run: schema and version, atomic save, pointer, pruning, verified load.

A run's checkpoints live in its artifacts as ``checkpoints/ckpt-NNNNNN.pt`` plus the pointer
``checkpoints/latest.json`` (``{"file": ..., "sha256": ..., "episodes": ...}``), written after
the file, so a kill during a save leaves the pointer on the previous complete checkpoint. Both
are untrusted input when read: the pointer may only name a ``ckpt-*.pt`` file the run holds,
and a checkpoint is loaded with ``torch.load(weights_only=True)`` and must hold every part of
the training state (``agent.state.TrainingState``), written by a version this code reads for
the same config.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
from dataclasses import is_dataclass
from pathlib import Path
from typing import Any, get_origin, get_type_hints

from pongexp.agent.state import Counters, RngStates, TrainingState, part_keys
from pongexp.config import is_count, is_real
from pongexp.tracking.store import TrackingError, first_line
from pongexp.tracking.untrusted import read_json

VERSION = 2  # 1: before the schema followed TrainingState (best, evals could be absent)
READABLE_VERSIONS = (1, VERSION)
FOLDER = "checkpoints"
POINTER = "latest.json"
CKPT_FILE = re.compile(r"ckpt-[0-9]{1,12}\.pt")
MAX_POINTER_BYTES = 64 * 1024
EPISODE_METRIC = "episode_reward"  # one record per episode, logged with its checkpoint


def _part_type(hint: Any) -> type:
    """The type a part of TrainingState has in the file (its dataclasses are dicts there)."""
    if isinstance(hint, type) and is_dataclass(hint):
        return dict
    return get_origin(hint) or hint


# the parts of a checkpoint and each part's type: TrainingState's fields between the version
# and config it was written for and the run's metrics not yet logged
TRAINING_STATE: dict[str, type] = {
    "version": int,
    "config_hash": str,
    **{name: _part_type(hint) for name, hint in get_type_hints(TrainingState).items()},
    "pending": list,
}
PARTS = {"counters": part_keys(Counters), "rng": part_keys(RngStates)}
# absent from version-1 checkpoints written before register = "best" / the evaluation curve
OPTIONAL_IN_V1 = ("best", "evals")

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupted or from another config; one line."""


def checkpoint_name(episodes: int) -> str:
    """The file name of the checkpoint taken after ``episodes`` episodes."""
    return f"ckpt-{episodes:06d}.pt"


def training_state(config_hash: str, state: TrainingState, pending: list) -> dict:
    """The checkpoint of a run with config ``config_hash``: the training state and the metric
    records not yet logged (as plain lists), checked against the schema."""
    records = [list(r) for r in pending]
    data = {"version": VERSION, "config_hash": config_hash, **state.to_dict(), "pending": records}
    return check_training_state(data)


def check_training_state(data: dict, name: str = "") -> dict:
    """``data`` if it holds every part of the training state a resume needs, else a one-line
    CheckpointError naming the first part missing (e.g. a checkpoint without ``replay``)."""
    for key, kind in TRAINING_STATE.items():
        if key not in data:
            if key in OPTIONAL_IN_V1 and data.get("version") == 1:
                continue
            raise CheckpointError(f"checkpoint {name!r} has no {key!r} (incomplete or foreign)")
        if not isinstance(data[key], kind) or isinstance(data[key], bool):
            raise CheckpointError(f"checkpoint {name!r}: {key!r} is not a {kind.__name__}")
    for key, subkeys in PARTS.items():
        for sub in subkeys:
            if sub not in data[key]:
                raise CheckpointError(f"checkpoint {name!r} has no {key}.{sub} (incomplete)")
    _check_values(data, name)
    return data


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


# what each value of the training state holds, beyond its part's type: a checkpoint with
# the right pointer and checksum is still untrusted (written by another tool, or crafted)
COUNTERS = {
    "steps": (is_count, "count"),
    "episodes": (is_count, "count"),
    "updates": (is_count, "count"),
    "next_sync": (is_count, "count"),
    "wall_seconds": (lambda x: is_real(x) and x >= 0, "number of seconds"),
    "update_credit": (is_real, "finite number"),
}


def _check_values(data: dict, name: str) -> None:
    """Raise a one-line CheckpointError unless the counters are numbers, the rewards finite
    numbers, the pending metrics ``[key, value, step, timestamp]`` records and the evaluations
    ``[step, reward]`` pairs (the nets, optimiser and replay are checked as they are loaded
    into the trainer, against its own shapes)."""
    bad = f"checkpoint {name!r}:"
    for key, (ok, what) in COUNTERS.items():
        value = data["counters"][key]
        if not ok(value):
            raise CheckpointError(f"{bad} counters.{key} {str(value)[:40]!r} is not a {what}")
    if not all(is_real(r) for r in data["rewards"]):
        raise CheckpointError(f"{bad} rewards holds a value that is not a finite number")
    for record in data["pending"]:
        if not (
            isinstance(record, list | tuple)
            and len(record) == 4
            and isinstance(record[0], str)
            and _is_number(record[1])
            and all(is_count(x) for x in record[2:])
        ):
            raise CheckpointError(f"{bad} pending holds a record that is not a metric record")
    for record in data.get("evals", []):
        if not (isinstance(record, list | tuple) and len(record) == 2) or not (
            is_count(record[0]) and _is_number(record[1])
        ):
            raise CheckpointError(f"{bad} evals holds a record that is not [step, reward]")
    best = data.get("best") or {}
    if best and not (
        isinstance(best.get("net"), dict)
        and is_count(best.get("steps"))
        and _is_number(best.get("reward"))
    ):
        raise CheckpointError(f"{bad} best is not a snapshot {{net, steps, reward}}")
    if not isinstance(data["rng"]["numpy"], str):
        raise CheckpointError(f"{bad} rng.numpy is not a generator state")


# --- save ------------------------------------------------------------------------------------
def save(client, run_id: str, state: dict, episodes: int) -> None:
    """Write ``state`` atomically as ``checkpoints/ckpt-EPISODES.pt`` of run ``run_id``, then
    point ``checkpoints/latest.json`` at it and delete the older ones. Raises TrackingError
    (one line) when the store cannot take it (a full disk): the old pointer holds."""
    import torch

    name = checkpoint_name(episodes)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            torch.save(state, path.with_suffix(".part"))
            os.replace(path.with_suffix(".part"), path)
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            client.log_artifact(run_id, str(path), FOLDER)
            pointer = Path(tmp) / POINTER
            pointer.write_text(json.dumps({"file": name, "sha256": digest, "episodes": episodes}))
            client.log_artifact(run_id, str(pointer), FOLDER)
    except (OSError, RuntimeError) as e:  # disk full, store gone: the old pointer holds
        why = getattr(e, "strerror", None) or first_line(e)
        raise TrackingError(
            f"cannot write checkpoint {name} of run {run_id}: {why[:200]}; the run keeps its "
            "previous checkpoint (free space, then run the command again)"
        ) from None
    _prune(client, run_id, keep=name)


def _prune(client, run_id: str, keep: str) -> None:
    """Delete older checkpoint files where the artifact store allows it (best effort)."""
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    try:
        repo = get_artifact_repository(client.get_run(run_id).info.artifact_uri)
        for f in repo.list_artifacts(FOLDER):
            base = f.path.rsplit("/", 1)[-1]
            if base.startswith("ckpt-") and base != keep:
                repo.delete_artifacts(f.path)
    except Exception as e:  # noqa: BLE001 - pruning is best effort
        log.debug("could not prune checkpoints: %s", e)


# --- load ------------------------------------------------------------------------------------
def parse_pointer(path: str | Path, where: str = "") -> dict:
    """The checked content of a ``latest.json``: ``file`` (a bare ``ckpt-N.pt`` name),
    ``sha256`` and ``episodes``. Raises CheckpointError (one line) for anything else."""
    label = f"checkpoint pointer {where + '/' if where else ''}{POINTER}"
    data = read_json(path, label, MAX_POINTER_BYTES, CheckpointError)
    if not isinstance(data, dict):
        raise CheckpointError(f"{label} is not a JSON object (damaged)")
    name = data.get("file")
    if not isinstance(name, str) or not CKPT_FILE.fullmatch(name):
        raise CheckpointError(f"{label}: file {name!r} is not a checkpoint name (ckpt-N.pt)")
    digest = data.get("sha256")
    if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise CheckpointError(f"{label}: sha256 {digest!r} is not a SHA-256 digest")
    episodes = data.get("episodes", 0)
    if not is_count(episodes):
        raise CheckpointError(f"{label}: episodes {episodes!r} is not a count")
    return {"file": name, "sha256": digest, "episodes": episodes}


def read_checkpoint(path: str | Path, sha256: str | None = None) -> dict:
    """Load a checkpoint file with ``weights_only=True``; CheckpointError if it is damaged."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint {str(p)!r} not found")
    if sha256 is not None and hashlib.sha256(p.read_bytes()).hexdigest() != sha256:
        raise CheckpointError(f"checkpoint {p.name!r} is corrupted (checksum mismatch)")
    try:
        data = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - any unpickling failure means corrupted
        raise CheckpointError(f"checkpoint {p.name!r} is corrupted: {type(e).__name__}") from None
    if not isinstance(data, dict) or "counters" not in data:
        raise CheckpointError(f"checkpoint {p.name!r} is not a pongexp checkpoint")
    return data


def _store_error(run_id: str, what: str, e: Exception) -> TrackingError:
    return TrackingError(
        f"cannot read {what} of run {run_id}: {first_line(e)}; the run and its checkpoints "
        "are left as they were (run the command again once the store answers)"
    )


def check_never_checkpointed(client, run_id: str) -> None:
    """Raise CheckpointError if run ``run_id``, which holds no checkpoint, logged episodes: a
    run logs its episodes with the checkpoint that covers them, so its checkpoints were
    deleted, and a restart from episode 0 inside it would mix two trainings in one run."""
    try:
        logged = client.get_metric_history(run_id, EPISODE_METRIC)
    except Exception as e:  # noqa: BLE001 - the store did not answer
        raise _store_error(run_id, f"metric {EPISODE_METRIC}", e) from None
    if logged:
        raise CheckpointError(
            f"run {run_id} logged {len(logged)} episode(s) but has no {FOLDER}/{POINTER} (its "
            "checkpoints were deleted), so it cannot resume; delete the run (MLflow UI, or "
            f"mlflow runs delete --run-id {run_id}) to train its cell again from episode 0"
        )


def load(client, run_id: str, config_hash: str | None = None) -> dict | None:
    """The latest checkpoint of run ``run_id``, verified; None if it has none (no pointer).

    Raises CheckpointError (one line) for a damaged or foreign pointer or checkpoint (or one
    of another config, when ``config_hash`` is given), TrackingError when the store cannot be
    read: a resume never silently starts over. Only the run's own ``checkpoints/ckpt-N.pt``
    files are read."""
    try:
        held = {f.path.rsplit("/", 1)[-1] for f in client.list_artifacts(run_id, FOLDER)}
    except Exception as e:  # noqa: BLE001 - the store did not answer
        raise _store_error(run_id, f"{FOLDER}/", e) from None
    if POINTER not in held:
        return None  # never checkpointed: the run starts from episode 0
    with tempfile.TemporaryDirectory() as tmp:
        try:
            pointer = client.download_artifacts(run_id, f"{FOLDER}/{POINTER}", tmp)
        except Exception as e:  # noqa: BLE001
            raise _store_error(run_id, f"{FOLDER}/{POINTER}", e) from None
        meta = parse_pointer(pointer, FOLDER)
        name = meta["file"]
        if name not in held:
            raise CheckpointError(
                f"{FOLDER}/{POINTER} names {name!r}, which run {run_id} does not hold"
            )
        try:
            path = client.download_artifacts(run_id, f"{FOLDER}/{name}", tmp)
        except Exception as e:  # noqa: BLE001
            raise _store_error(run_id, f"{FOLDER}/{name}", e) from None
        if not Path(path).resolve().is_relative_to(Path(tmp).resolve()):  # pragma: no cover
            raise CheckpointError(f"checkpoint {name!r} was not read from the run")
        state = check_training_state(read_checkpoint(path, meta["sha256"]), name)
    if state["version"] not in READABLE_VERSIONS or (
        config_hash and state["config_hash"] != config_hash
    ):
        raise CheckpointError("checkpoint was written by another config or version")
    return state
