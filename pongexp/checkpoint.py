"""Reading checkpoints safely: ``torch.load(weights_only=True)`` and a clear error.

A run's checkpoints live in its artifacts as ``checkpoints/ckpt-NNNNNN.pt`` plus the pointer
``checkpoints/latest.json`` (``{"file": ..., "sha256": ..., "episodes": ...}``). Both are
untrusted input when read: the pointer may only name a ``ckpt-*.pt`` file of the same folder,
and a checkpoint is loaded with ``weights_only=True`` and must hold every part of the
training state.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

POINTER = "latest.json"
CKPT_FILE = re.compile(r"ckpt-[0-9]{1,12}\.pt")
MAX_POINTER_BYTES = 64 * 1024
# what Trainer._restore reads; each value's type
TRAINING_STATE = {
    "version": int,
    "config_hash": str,
    "net": dict,
    "target": dict,
    "opt": dict,
    "counters": dict,
    "rng": dict,
    "replay": dict,
    "rewards": list,
    "pending": list,
}


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupted or from another config; one line."""


def checkpoint_name(episodes: int) -> str:
    """The file name of the checkpoint taken after ``episodes`` episodes."""
    return f"ckpt-{episodes:06d}.pt"


def parse_pointer(path: str | Path, where: str = "") -> dict:
    """The checked content of a ``latest.json``: ``file`` (a bare ``ckpt-N.pt`` name),
    ``sha256`` and ``episodes``. Raises CheckpointError (one line) for anything else."""
    p = Path(path)
    label = f"checkpoint pointer {where + '/' if where else ''}{POINTER}"
    if not p.is_file():
        raise CheckpointError(f"{label} is missing")
    if p.stat().st_size > MAX_POINTER_BYTES:
        raise CheckpointError(f"{label} is too large to be a pointer")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"{label} is not valid JSON (damaged)") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{label} is not a JSON object (damaged)")
    name = data.get("file")
    if not isinstance(name, str) or not CKPT_FILE.fullmatch(name):
        raise CheckpointError(f"{label}: file {name!r} is not a checkpoint name (ckpt-N.pt)")
    digest = data.get("sha256")
    if not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise CheckpointError(f"{label}: sha256 {digest!r} is not a SHA-256 digest")
    episodes = data.get("episodes", 0)
    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 0:
        raise CheckpointError(f"{label}: episodes {episodes!r} is not a count")
    return {"file": name, "sha256": digest, "episodes": episodes}


def read_checkpoint(path: str | Path, sha256: str | None = None) -> dict:
    """Load a checkpoint written by the trainer; raise CheckpointError if it is damaged."""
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


def check_training_state(data: dict, name: str) -> dict:
    """``data`` if it holds every part of the training state a resume needs, else a one-line
    CheckpointError naming the first part missing (e.g. a checkpoint without ``replay``)."""
    for key, kind in TRAINING_STATE.items():
        if key not in data:
            raise CheckpointError(f"checkpoint {name!r} has no {key!r} (incomplete or foreign)")
        if not isinstance(data[key], kind) or isinstance(data[key], bool):
            raise CheckpointError(f"checkpoint {name!r}: {key!r} is not a {kind.__name__}")
    parts = {
        "counters": ("steps", "episodes", "updates", "wall_seconds", "update_credit", "next_sync"),
        "rng": ("numpy", "torch", "learner"),
    }
    for key, subkeys in parts.items():
        for sub in subkeys:
            if sub not in data[key]:
                raise CheckpointError(f"checkpoint {name!r} has no {key}.{sub} (incomplete)")
    return data
