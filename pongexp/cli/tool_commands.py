"""The ``pongexp`` commands about the code and its settings: bench, config."""

from __future__ import annotations

from typing import Annotated

import typer

from pongexp.cli.app import app
from pongexp.cli.errors import one_line_errors
from pongexp.cli.options import SetOpt, StudyOpt, overrides
from pongexp.config import load_study


@app.command()
@one_line_errors(interrupted="nothing was recorded")
def bench(
    study: StudyOpt = "studies/paper.toml",
    num_envs: Annotated[int, typer.Option(min=1, max=256, help="games stepped together")] = 8,
    seconds: Annotated[
        float, typer.Option(min=0.1, max=3600.0, help="seconds per measurement")
    ] = 5.0,
    set_: SetOpt = None,
    baseline: Annotated[
        str | None,
        typer.Option(
            help="another study file whose end-to-end figures are measured beside, as its "
            "file has them (--set changes the study only)"
        ),
    ] = None,
) -> None:
    """Print steps/s of the env, the acting path, updates and end-to-end training."""
    from pongexp.bench import run_bench

    base = load_study(baseline) if baseline else None
    run_bench(load_study(study), overrides(set_), num_envs, seconds, base)


@app.command("config")
def config_fields(
    markdown: Annotated[
        bool, typer.Option("--markdown", help="as docs/configuration.md (a Markdown table)")
    ] = False,
) -> None:
    """Every run config field with its default, values, unit and meaning."""
    from pongexp.config_docs import render_markdown, render_text

    typer.echo(render_markdown() if markdown else render_text(), nl=False)
