"""Every ``RunConfig`` field with its default, range, unit and meaning, read from the fields'
metadata in ``pongexp.config``: ``pongexp config`` prints it, ``pongexp config --markdown``
writes docs/configuration.md (a test keeps that page equal to this output)."""

from __future__ import annotations

import math
from dataclasses import MISSING, Field, dataclass, fields

from pongexp.config import RunConfig


@dataclass(frozen=True)
class FieldDoc:
    """One field as the docs show it."""

    name: str
    type: str
    default: str
    values: str
    unit: str
    doc: str


def toml_value(value: object) -> str:
    """A default as a study file writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)


def _number(x: float) -> str:
    return f"{x:,}" if isinstance(x, int) else repr(x)


def values_text(f: Field) -> str:
    """The values a field takes: its choices, its checked range, or what its doc says."""
    meta = f.metadata
    if "choices" in meta:
        return " | ".join(meta["choices"])
    if isinstance(f.default, bool):
        return "true | false"
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None and not meta.get("lo_open"):
        return f"{_number(lo)} to {_number(hi)}"
    if lo is not None and hi is not None:
        return f"> {_number(lo)}, ≤ {_number(hi)}"
    if lo is not None:
        return f"{'>' if meta.get('lo_open') else '≥'} {_number(lo)}"
    return meta.get("values", "")


def field_docs() -> list[FieldDoc]:
    """Every field of ``RunConfig`` in definition order."""
    out = []
    for f in fields(RunConfig):
        assert f.default is not MISSING, f.name
        out.append(
            FieldDoc(
                f.name,
                type(f.default).__name__,
                toml_value(f.default),
                values_text(f),
                f.metadata.get("unit", ""),
                f.metadata.get("doc", ""),
            )
        )
    return out


def render_text() -> str:
    """One block per field: name, default, (type; values; unit), then its meaning."""
    lines = []
    for d in field_docs():
        about = "; ".join(x for x in (d.type, d.values, d.unit) if x)
        lines.append(f"{d.name} = {d.default}  ({about})")
        lines.append(f"    {d.doc}")
    return "\n".join(lines) + "\n"


HEADER = """\
# Configuration

Every field of a run (`RunConfig`, its fields in `pongexp/config/run.py`), with its default
(the paper's setting), the values it accepts and its unit. A study file's `[run]` table sets
any of them, `[grid]` makes any of them an axis (a list of values), and `--set key=value`
overrides one on the command line; a value outside its range is a one-line error naming the
key. `pongexp config` prints the same list.

This page is generated: `pongexp config --markdown > docs/configuration.md`.

| field | type | default | values | unit | meaning |
| --- | --- | --- | --- | --- | --- |
"""


def render_markdown() -> str:
    """docs/configuration.md: a header and one table row per field."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    rows = [
        f"| `{d.name}` | {d.type} | `{d.default}` | {cell(d.values)} | {d.unit} | {cell(d.doc)} |"
        for d in field_docs()
    ]
    return HEADER + "\n".join(rows) + "\n"
