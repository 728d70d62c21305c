"""The ``pongexp`` commands that move a study between stores and view it: export, import,
reproduce, ui."""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from pongexp.cli.app import app
from pongexp.cli.errors import one_line_errors
from pongexp.cli.options import MAX_GAMES, StudyOpt, UriOpt, check_game_seed, study_name
from pongexp.cli.serve import serve_until_stopped
from pongexp.config import ConfigError


@app.command()
@one_line_errors(interrupted="run the command again to finish the archive")
def export(
    study: Annotated[str, typer.Argument(help="study TOML file (or a study name)")],
    archive: Annotated[str, typer.Argument(help="archive folder (created if missing)")],
    tracking_uri: UriOpt = None,
) -> None:
    """Write the study's finished runs and their registered models into an archive folder."""
    from pongexp.archive.export import export_study
    from pongexp.runtime import stop_signals

    name = study_name(study)
    with stop_signals():  # SIGTERM too is one line, and removes the run folder being written
        count = export_study(name, archive, tracking_uri, progress=typer.echo)
    typer.echo(f"exported {count} finished run(s) of study {name!r} to {archive}")


@app.command("import")
@one_line_errors(
    interrupted="the runs imported so far are kept (the one being written is discarded); run "
    "the same command again to import the rest"
)
def import_(
    archive: Annotated[str, typer.Argument(help="archive folder written by pongexp export")],
    tracking_uri: UriOpt = None,
) -> None:
    """Import an archive's runs and models into this store (runs already here are skipped)."""
    from pongexp.archive.import_runs import import_archive

    imported, skipped = import_archive(archive, tracking_uri, progress=typer.echo)
    typer.echo(f"imported {imported} run(s), skipped {skipped} already in this store")


@app.command()
@one_line_errors
def reproduce(
    study: Annotated[str, typer.Argument(help="study TOML file (or a study name)")],
    results: Annotated[
        str | None, typer.Option(help="the published report (default results/STUDY)")
    ] = None,
    archive: Annotated[str | None, typer.Option(help="its runs (default RESULTS/archive)")] = None,
    games: Annotated[int, typer.Option(min=1, max=MAX_GAMES, help="test games per model")] = 100,
    seed: Annotated[int, typer.Option(help="seed of the test games")] = 0,
) -> None:
    """Rebuild a published report from its archive in a scratch store, playing no test game,
    and compare it file by file: each file that differs on one line, and exit status 1."""
    from pathlib import Path

    from pongexp.report.reproduce import reproduce as rebuild

    check_game_seed(seed)
    name = study_name(study)
    folder = Path(results or f"results/{name}")
    source = Path(archive) if archive else folder / "archive"
    count, differences = rebuild(name, folder, source, games=games, seed=seed, progress=typer.echo)
    for line in differences:
        typer.echo(f"{folder}/{line}", err=True)
    if differences:
        typer.echo(f"{folder}: {len(differences)} file(s) not as rebuilt from {source}", err=True)
        raise typer.Exit(1)
    typer.echo(f"{folder}: {count} files rebuilt byte for byte from {source}")


@app.command()
@one_line_errors
def ui(
    study: StudyOpt = "studies/paper.toml",
    port: Annotated[int, typer.Option(help="port of the UI on 127.0.0.1")] = 5000,
    tracking_uri: UriOpt = None,
) -> None:
    """Serve the MLflow UI on the store (without MLflow's job runner), opening on the study's
    training runs; the URLs of them and of its methods compared are printed. With a tracking
    server, print that server's pages of them. It writes nothing to the store."""
    from pongexp.cli.serve import check_port_free
    from pongexp.tracking import store as st
    from pongexp.tracking import store_setup, ui_views

    if not 0 < port < 65536:
        raise ConfigError(f"--port {port}: not a TCP port (1-65535)")
    name = study_name(study)
    uri = st.resolve_uri(tracking_uri)
    server = uri.startswith(("http://", "https://"))
    if not server:
        check_port_free(port)  # before a page is printed that another server would answer
    path = st.sqlite_path(uri)
    if path is not None and not path.is_file():  # a viewer creates no store
        raise st.TrackingError(f"tracking store {uri!r} does not exist (nothing trained yet)")
    uri = store_setup.init_store(uri)
    client, ui = st.mlflow_client(uri), uri if server else f"http://127.0.0.1:{port}"
    exp = st.existing_experiment(client, name, uri)
    typer.echo(f"study {name!r} in the MLflow UI: {ui_views.runs_page(exp, ui)}")
    methods = ui_views.methods_page(client, exp, ui)
    typer.echo(f"its methods compared: {methods or 'after `pongexp report` (it writes the view)'}")
    if server:
        return
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri]
    # no job runner (huey_consumer processes, for GenAI jobs the study never runs)
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    serve_until_stopped([*cmd, "--host", "127.0.0.1", "--port", str(port)], env=env)
