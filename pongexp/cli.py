"""The ``pongexp`` command line. Thin: parse, load config, call one function.

Errors the user can fix (bad config, unreachable store, corrupted checkpoint, missing model)
print one line ``error: ...`` and exit with status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import Annotated, Any

import typer

from pongexp.checkpoint import CheckpointError
from pongexp.config import ConfigError, RunConfig, load_study, parse_override

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    help="DQN / Deep SARSA (± LSTM) on Atari Pong, tracked in MLflow, tuned with Optuna.",
)

USER_ERRORS: tuple[type[Exception], ...] = (ConfigError, CheckpointError)


def _user_errors() -> tuple[type[Exception], ...]:
    from pongexp.model_io import ModelLoadError
    from pongexp.tracking import TrackingError

    return (*USER_ERRORS, TrackingError, ModelLoadError)


def one_line_errors(fn: Callable) -> Callable:
    """Turn the user-fixable errors into one line on stderr and exit status 2."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any):
        try:
            return fn(*args, **kwargs)
        except _user_errors() as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            typer.echo("interrupted: progress up to the last checkpoint is kept", err=True)
            raise typer.Exit(130) from None

    return wrapper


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


def _overrides(sets: list[str] | None, **named: Any) -> dict[str, Any]:
    out = dict(parse_override(s) for s in sets or [])
    out.update({k: v for k, v in named.items() if v is not None})
    return out


def run_config(study: str, sets: list[str] | None, **named: Any) -> RunConfig:
    """The RunConfig of one cell: study base values, axis defaults, then command-line values."""
    return load_study(study).run_config(_overrides(sets, **named))


@app.command()
@one_line_errors
def train(
    study: StudyOpt = "studies/paper.toml",
    algorithm: Annotated[str | None, typer.Option(help="dqn | sarsa")] = None,
    memory: Annotated[str | None, typer.Option(help="none | lstm")] = None,
    seed: Annotated[int | None, typer.Option(help="random seed")] = None,
    set_: SetOpt = None,
    tracking_uri: UriOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress display")] = False,
) -> None:
    """Train one cell (algorithm × memory × seed) as an MLflow run; resumes if interrupted."""
    from pongexp.train import train as run_train

    cfg = run_config(study, set_, algorithm=algorithm, memory=memory, seed=seed)
    res = run_train(cfg, tracking_uri, progress=not quiet)
    if res.status == "skipped":
        typer.echo(f"{cfg.run_name}: already finished (run {res.run_id}); nothing to do")
        return
    tail = res.rewards[-20:]
    mean = sum(tail) / len(tail) if tail else float("nan")
    resumed = f", resumed from episode {res.resumed_from}" if res.resumed_from else ""
    typer.echo(
        f"{cfg.run_name}: {res.episodes} episodes, {res.steps:,} steps, "
        f"{res.wall_seconds:.0f} s, mean reward (last {len(tail)}) {mean:+.2f}{resumed}; "
        f"run {res.run_id}, model version {res.model_version}"
    )


@app.command()
@one_line_errors
def bench(
    study: StudyOpt = "studies/paper.toml",
    num_envs: Annotated[int, typer.Option(help="games stepped together")] = 8,
    seconds: Annotated[float, typer.Option(help="seconds per measurement")] = 5.0,
    set_: SetOpt = None,
) -> None:
    """Print steps/s of the env, the acting path, updates and end-to-end training."""
    from pongexp.bench import run_bench

    run_bench(load_study(study), _overrides(set_), num_envs, seconds)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
