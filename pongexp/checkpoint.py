"""Reading checkpoints safely: ``torch.load(weights_only=True)`` and a clear error."""

from __future__ import annotations

import hashlib
from pathlib import Path


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupted or from another config; one line."""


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
