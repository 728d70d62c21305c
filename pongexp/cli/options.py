"""The options several commands share, and the checks of their values."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pongexp.config import ConfigError, RunConfig, check_study_name, load_study, parse_override

MAX_GAME_SEED = 2**31 - 2**20  # ALE seeds are int32; game i of a batch gets seed + i
MAX_GAMES = 100_000  # test games per model: about a week of play on one core
MAX_WORKERS = 64  # local worker processes: each loads torch and plays its own games

WorkersOpt = Annotated[int, typer.Option(min=1, max=MAX_WORKERS, help="local worker processes")]
StudyOpt = Annotated[str, typer.Option("--study", "-s", help="study TOML file")]
SetOpt = Annotated[
    list[str] | None, typer.Option("--set", help="override a config field: key=value (repeat)")
]
UriOpt = Annotated[
    str | None,
    typer.Option(
        "--tracking-uri",
        help="MLflow tracking URI (default $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)",
    ),
]


def check_game_seed(seed: int) -> None:
    if not 0 <= seed <= MAX_GAME_SEED:
        raise ConfigError(f"--seed: {seed} is out of range (0 to {MAX_GAME_SEED})")


def overrides(sets: list[str] | None, **named: Any) -> dict[str, Any]:
    """The fields ``--set key=value`` and the named options (``--memory``, ...) fix; a field
    given twice is refused (one of the two would be dropped without a word)."""
    out: dict[str, Any] = {}
    for text in sets or []:
        key, value = parse_override(text)
        if key in out:
            raise ConfigError(f"--set {key}: given twice; give it once")
        out[key] = value
    for key, value in named.items():
        if value is None:
            continue
        if key in out:
            raise ConfigError(f"--set {key}: also given as --{key}; give it once")
        out[key] = value
    return out


def run_config(study: str, sets: list[str] | None, **named: Any) -> RunConfig:
    """The RunConfig of one cell: study base values, axis defaults, then command-line values."""
    return load_study(study).run_config(overrides(sets, **named))


StorageOpt = Annotated[
    str | None,
    typer.Option(
        "--storage",
        help="Optuna storage: journal:PATH (default journal:optuna.journal) or postgresql://...",
    ),
]


StopAfterOpt = Annotated[
    float | None,
    typer.Option(
        "--stop-after",
        help="minutes after which no new cell or trial starts (running ones finish); "
        "run the command again to go on",
    ),
]


def study_name(study: str) -> str:
    """The study name of a study file (``*.toml``) or of a plain name."""
    return load_study(study).name if study.endswith(".toml") else check_study_name(study)
