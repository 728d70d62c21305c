"""Reading small untrusted files (checkpoint pointers, ``policy.json``, ``MLmodel``, cached
test games): bounded and checked."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pongexp.config import is_count, is_real

# no file pongexp writes nests deeper than a few levels; a deeper value (``[[[[...``) is refused
# before Python's recursion limit is met in the parser or in the code that walks the value
MAX_JSON_DEPTH = 32


def read_json(path: str | Path, label: str, max_bytes: int, error: type[Exception]) -> Any:
    """The JSON value in ``path``, read only if it is a file of at most ``max_bytes``; anything
    else raises ``error`` with one line that starts with ``label``."""
    return parse_json(_read_text(path, label, max_bytes, error, "JSON"), label, error)


def _read_text(path: str | Path, label: str, max_bytes: int, error: type[Exception], kind: str):
    """The UTF-8 text of ``path`` if it is a file of at most ``max_bytes``; else ``error``
    (``label is missing`` / ``is too large`` / ``is not valid KIND``)."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{label} is missing")
    if p.stat().st_size > max_bytes:
        raise error(f"{label} is too large")
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise error(f"{label} is not valid {kind}") from None


def parse_json(text: str, label: str, error: type[Exception]) -> Any:
    """The JSON value of untrusted ``text``: not valid JSON, or nested deeper than
    ``MAX_JSON_DEPTH``, raises ``error`` with one line that starts with ``label``."""
    deep = f"{label} is nested too deeply (more than {MAX_JSON_DEPTH} levels)"
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise error(f"{label} is not valid JSON") from None
    except RecursionError:
        raise error(deep) from None
    if _depth(value) > MAX_JSON_DEPTH:
        raise error(deep)
    return value


def _depth(value: Any) -> int:
    """How deeply lists and objects nest in ``value``, counted without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            inner = item.values() if isinstance(item, dict) else item
            stack.extend((v, depth + 1) for v in inner if isinstance(v, dict | list))
    return deepest


def read_yaml(path: str | Path, label: str, max_bytes: int, error: type[Exception]) -> Any:
    """The YAML value in ``path`` (plain data: ``yaml.safe_load`` builds no objects), read only
    if it is a file of at most ``max_bytes``; anything else raises ``error`` with one line that
    starts with ``label``."""
    import yaml

    text = _read_text(path, label, max_bytes, error, "YAML")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        raise error(f"{label} is not valid YAML") from None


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


def check_test_games(
    data: Any, *, games: int, game: str, label: str, error: type[Exception]
) -> bool:
    """Whether ``data``, the content of a cached test-games file
    (``eval/test_rewards-G{games}-S{seed}.json``), holds action statistics. Raise ``error``
    (one line starting with ``label``) unless it holds ``rewards``, ``games`` finite numbers
    (within -21..21 on Pong), and the games' action statistics where it has them:
    ``action_steps`` and ``action_changes``, ``games`` counts each (changes fewer than steps),
    and ``action_counts``, one row per game of 1 to 18 counts that sum to its steps. ``data``
    without any ``action_*`` key predates them and passes on its rewards (False)."""
    rewards = data.get("rewards") if isinstance(data, dict) else None
    if not isinstance(rewards, list) or len(rewards) != games:
        raise error(f"{label} does not hold a list of {games} rewards")
    if not all(is_real(x) and (game != "pong" or -21 <= x <= 21) for x in rewards):
        raise error(f"{label} holds a reward that no game can give")
    keys = ("action_steps", "action_changes", "action_counts")
    if not any(k in data for k in keys):
        return False
    steps, changes, counts = (data.get(k) for k in keys)
    if not all(isinstance(v, list) and len(v) == games for v in (steps, changes, counts)):
        raise error(f"{label}: action statistics are not {games} games each")
    width = len(counts[0]) if counts and isinstance(counts[0], list) else 0
    for s, c, row in zip(steps, changes, counts, strict=True):
        if not (
            is_count(s)
            and is_count(c)
            and c < max(s, 1)
            and isinstance(row, list)
            and 1 <= len(row) == width <= 18
            and all(is_count(x) for x in row)
            and sum(row) == s
        ):
            raise error(f"{label}: a game's action statistics do not add up")
    return True
