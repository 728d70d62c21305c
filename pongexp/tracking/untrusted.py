"""Reading small untrusted files (checkpoint pointers, ``policy.json``): bounded and checked."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(path: str | Path, label: str, max_bytes: int, error: type[Exception]) -> Any:
    """The JSON value in ``path``, read only if it is a file of at most ``max_bytes``; anything
    else raises ``error`` with one line that starts with ``label``."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{label} is missing")
    if p.stat().st_size > max_bytes:
        raise error(f"{label} is too large")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise error(f"{label} is not valid JSON") from None


def read_format_json(
    path: str | Path,
    label: str,
    max_bytes: int,
    error: type[Exception],
    kind: tuple[str, int, str],
) -> dict[str, Any]:
    """The JSON object in ``path`` (as ``read_json``) whose ``format`` and ``format_version``
    are ``kind = (format, version, what it is called)``; anything else raises ``error``."""
    fmt, version, what = kind
    data = read_json(path, label, max_bytes, error)
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise error(f"{label} is not {what}")
    if data.get("format_version") != version:
        raise error(
            f"{label}: format version {data.get('format_version')!r} is not {version} "
            "(written by another pongexp version)"
        )
    return data
