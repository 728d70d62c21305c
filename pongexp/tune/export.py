"""The export of a tuning study: the best parameters as a study file ``pongexp grid`` runs."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from pongexp.config import ConfigError, StudyConfig, load_study


def _toml_value(v: Any) -> str:
    """``v`` as a TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"export: cannot write {v!r} as TOML")


def export_study(study: StudyConfig, best: dict[str, Any], path: str, comments: list[str]) -> str:
    """Write a study file ``{study}-tuned`` that ``pongexp grid`` runs as is: the source
    study's [run] values with ``best`` applied and its [grid] axes (minus tuned fields)."""
    run = {**study.base, **best}
    axes = {k: v for k, v in study.axes.items() if k not in best}
    lines = [f"# {line}" for line in comments]
    lines += ["", "[study]", f"name = {_toml_value(study.name + '-tuned')}", "", "[run]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in run.items()]
    if axes:
        lines += ["", "[grid]"] + [f"{k} = {_toml_value(list(v))}" for k, v in axes.items()]
    p = Path(path)
    tmp = p.with_name(p.name + ".part")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, p)
    load_study(p)  # what we wrote must load
    return str(p)


def export_best(study: StudyConfig, objective: str, bests: list[tuple], path: str) -> str:
    """Export the overall best of ``bests`` — (value, method, best trial) per tuned method —
    with a comment naming where each came from; returns the path written."""
    from pongexp.tune.study import format_params, optuna_study_name

    value, method, best = max(bests, key=lambda b: b[0])
    comments = [
        f"Written by `pongexp tune` from {study.path or study.name}.",
        f"Best params of {optuna_study_name(study.name, *method)} "
        f"(trial {best.number}, {objective} {value:+.3f}).",
    ]
    if len(bests) > 1:
        comments.append("Several methods were tuned; [run] holds the overall best. Each:")
        comments += [
            f"  {'-'.join(m)}: {v:+.3f} with {format_params(b.params)}" for v, m, b in bests
        ]
    return export_study(study, best.params, path, comments)
