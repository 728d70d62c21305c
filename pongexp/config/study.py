"""Study files (TOML): ``StudyConfig`` (a name, the base run values, the grid axes, the
``[tune]`` table), ``MAX_CELLS`` and ``load_study``, which checks every cell."""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pongexp.config.run import FIELDS, ConfigError
from pongexp.config.values import RunConfig, check_study_name, make_config


@dataclass(frozen=True, kw_only=True)
class StudyConfig:
    """A study: a name, the base run values and the grid axes (each given by name)."""

    name: str
    base: dict[str, Any]
    axes: dict[str, list[Any]]
    tune: dict[str, Any] = field(default_factory=dict)
    path: str = ""

    def cells(self, overrides: dict[str, Any] | None = None) -> list[RunConfig]:
        """Every cell of the grid (the cartesian product of the axes), validated.

        ``overrides`` fix a field for every cell; a fixed axis collapses to that value.
        """
        overrides = overrides or {}
        axes = {k: v for k, v in self.axes.items() if k not in overrides}
        keys = list(axes)
        out = []
        for combo in itertools.product(*(axes[k] for k in keys)):
            values = {**self.base, **dict(zip(keys, combo, strict=True)), **overrides}
            out.append(make_config({**values, "study": self.name}))
        return out

    def run_config(self, overrides: dict[str, Any] | None = None) -> RunConfig:
        """One run: the base values, the first value of each axis, then ``overrides``."""
        first = {k: v[0] for k, v in self.axes.items()}
        return make_config({**self.base, **first, **(overrides or {}), "study": self.name})


MAX_CELLS = 10_000  # a grid larger than this is a typo, not a study


def _read_tables(p: Path) -> dict[str, Any]:
    """The tables of the study file ``p``: [study], [run], [grid] and [tune] at most."""
    if p.is_dir():
        raise ConfigError(f"study file {str(p)!r} is a folder, not a TOML file")
    if not p.is_file():
        raise ConfigError(f"study file {str(p)!r} not found")
    try:  # "utf-8-sig": a byte-order mark (some Windows editors write one) is not TOML
        data = tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except UnicodeDecodeError:
        raise ConfigError(f"study file {str(p)!r} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"study file {str(p)!r} is not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"study file {str(p)!r} cannot be read: {e.strerror}") from None
    if not data:
        raise ConfigError(f"study file {str(p)!r} is empty (see studies/demo.toml)")
    unknown = set(data) - {"study", "run", "grid", "tune"}
    if unknown:
        raise ConfigError(f"study file {str(p)!r}: unknown table {sorted(unknown)[0]!r}")
    for table in ("study", "run", "grid", "tune"):
        if not isinstance(data.get(table, {}), dict):
            raise ConfigError(f"{table}: expected a table [{table}], got {data[table]!r}")
    return data


def _study_name(table: dict[str, Any], p: Path) -> str:
    """The ``[study]`` table's name, else the file's stem; checked as a study name."""
    unknown = set(table) - {"name"}
    if unknown:
        raise ConfigError(f"study: unknown key {sorted(unknown)[0]!r} (a [study] table has name)")
    name = table.get("name", p.stem)
    if not isinstance(name, str) or not name:
        raise ConfigError("study.name: expected a non-empty string")
    check_study_name(name)
    return name


def _grid_axes(grid: dict[str, Any], base: dict[str, Any]) -> dict[str, list[Any]]:
    """The ``[grid]`` table's axes (a single value is an axis of one), each a RunConfig field
    not set in ``base`` with distinct values; at most ``MAX_CELLS`` cells."""
    axes: dict[str, list[Any]] = {}
    for key, values in grid.items():
        if key not in FIELDS:
            raise ConfigError(f"grid: unknown config key {key!r}")
        if key == "study":  # make_config would set every cell's study to the file's name
            raise ConfigError("grid.study: a run's study is the file's [study] name")
        if key in base:
            raise ConfigError(f"grid.{key}: also set in [run]; give it in one of them")
        if not isinstance(values, list):
            values = [values]
        if not values:
            raise ConfigError(f"grid.{key}: empty axis")
        for i, value in enumerate(values):
            if any(value == v and type(value) is type(v) for v in values[:i]):
                raise ConfigError(f"grid.{key}: {value!r} is repeated (a cell is run once)")
        axes[key] = values
    cells = math.prod(len(v) for v in axes.values())
    if cells > MAX_CELLS:
        raise ConfigError(f"grid: {cells:,} cells; a study has at most {MAX_CELLS:,}")
    return axes


def _check_cells(study: StudyConfig) -> None:
    """Every cell of ``study`` is a valid run, and comes once."""
    seen: set[str] = set()
    for cell in study.cells():
        if cell.cell_key in seen:
            raise ConfigError(f"grid: cell {cell.run_name} comes twice; a cell is run once")
        seen.add(cell.cell_key)


def load_study(path: str | Path) -> StudyConfig:
    """Load and validate a study TOML file."""
    p = Path(path)
    data = _read_tables(p)
    name = _study_name(data.get("study", {}), p)
    base = dict(data.get("run", {}))
    if "study" in base:
        raise ConfigError("run.study: a run's study is the file's [study] name")
    axes = _grid_axes(data.get("grid", {}), base)
    study = StudyConfig(
        name=name, base=base, axes=axes, tune=dict(data.get("tune", {})), path=str(p)
    )
    make_config({**base, "study": name})  # base values alone must be valid
    _check_cells(study)
    return study
