"""The ``pongexp`` Typer app the command modules register on (``cli/__init__`` imports them
in the order ``pongexp --help`` lists them)."""

from __future__ import annotations

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    rich_markup_mode=None,  # help texts name TOML tables, e.g. [tune], which markup would eat
    help="DQN / Deep SARSA (± LSTM) on Atari Pong, tracked in MLflow, tuned with Optuna.",
)
