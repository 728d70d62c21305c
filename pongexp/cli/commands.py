"""The ``pongexp`` commands that train, tune and test: train, grid, worker, tune, tune-report,
tune-check, evaluate, report. Thin: parse, load config, call one function.

Errors the user can fix (bad config, unreachable store, corrupted checkpoint, missing model)
print one line ``error: ...`` and exit with status 2.
"""

from __future__ import annotations

import os
import time
from typing import Annotated

import typer

from pongexp.cli.app import app
from pongexp.cli.errors import one_line_errors
from pongexp.cli.options import (
    MAX_GAMES,
    SetOpt,
    StopAfterOpt,
    StorageOpt,
    StudyOpt,
    UriOpt,
    WorkersOpt,
    check_game_seed,
    run_config,
    study_name,
)
from pongexp.config import ConfigError, load_study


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
    from pongexp.preflight import check_cell

    cfg = run_config(study, set_, algorithm=algorithm, memory=memory, seed=seed)
    check_cell(cfg)  # before any store is touched, and before torch and MLflow load (seconds)
    from pongexp.runner import train as run_train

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
def grid(
    study: Annotated[str, typer.Argument(help="study TOML file")],
    workers: WorkersOpt = 1,
    storage: StorageOpt = None,
    tracking_uri: UriOpt = None,
    status: Annotated[bool, typer.Option("--status", help="print where the grid stands")] = False,
    stop_after: StopAfterOpt = None,
) -> None:
    """Run every cell of a study (crash-safe: run it again to finish what is left)."""
    spec = load_study(study)  # a bad study file is an error before the imports' seconds
    from pongexp.campaign import grid as g

    if status:  # reads the storage, never writes it
        text, _ = g.status_table(g.load_queue(storage, spec.name))
        typer.echo(text)
        return
    raise typer.Exit(g.launch(spec, workers, storage, tracking_uri, stop_after))


@app.command()
@one_line_errors
def worker(
    study: Annotated[
        str, typer.Option("--study", help="study name (its queue is NAME:grid, or NAME:tune:*)")
    ],
    tune: Annotated[
        bool,
        typer.Option(
            "--tune",
            help="serve the study's tuning queues (queued by pongexp tune) instead of its grid",
        ),
    ] = False,
    storage: StorageOpt = None,
    tracking_uri: UriOpt = None,
    threads: Annotated[int, typer.Option(help="torch threads (0 = all cores)")] = 0,
    worker_index: Annotated[
        int, typer.Option(help="--tune: seeds this worker's sampler apart from the others'")
    ] = 0,
    stop_after: StopAfterOpt = None,
    archive: Annotated[
        str | None, typer.Option(help="--tune: export the runs and trials here as trials end")
    ] = None,
) -> None:
    """Join a grid or a tuning study from any machine: take queued cells or trials until none
    is left."""
    if threads < 0:
        raise ConfigError(f"--threads: {threads} is out of range (must be >= 0)")
    from pongexp.campaign.workers import deadline_after
    from pongexp.tracking.store_setup import init_store

    deadline = deadline_after(stop_after)
    if tune:
        from pongexp.tune.run import serve_tuning

        ran = serve_tuning(study, storage, tracking_uri, threads, worker_index, deadline, archive)
        typer.echo(f"tune worker {os.getpid()}: ran {ran} trial(s)")
        return
    from pongexp.campaign.grid import load_queue, run_worker

    load_queue(storage, study)  # the grid must have been queued: a typo is an error
    init_store(tracking_uri)
    served, failed = run_worker(storage, study, tracking_uri, threads, deadline)
    ran, ended = served.taken, "--stop-after reached" if served.out_of_time else "queue empty"
    if failed:
        first = failed[0].splitlines()[0][:200]
        typer.echo(
            f"error: worker {os.getpid()}: {len(failed)} of {ran} cell(s) failed, first "
            f"{first} (every reason: pongexp grid STUDY_FILE --status); {ended}",
            err=True,
        )
        raise typer.Exit(1)
    typer.echo(f"worker {os.getpid()}: ran {ran} cell(s); {ended}")


@app.command()
@one_line_errors
def tune(
    study: Annotated[str, typer.Argument(help="study TOML file with a [tune] table")],
    trials: Annotated[
        int | None, typer.Option(help="finished trials wanted per method (default: [tune])")
    ] = None,
    workers: WorkersOpt = 1,
    storage: StorageOpt = None,
    tracking_uri: UriOpt = None,
    export: Annotated[
        str | None, typer.Option(help="write the best parameters to this study file")
    ] = None,
    stop_after: StopAfterOpt = None,
    archive: Annotated[
        str | None,
        typer.Option(help="import this archive's runs and trials first; export them as trials end"),
    ] = None,
) -> None:
    """Tune lr and the ε schedule with Optuna (crash-safe: run it again to continue)."""
    from pongexp.preflight import check_cell

    spec = load_study(study)
    check_cell(spec.run_config())  # the trials run on this machine
    from pongexp.tune.run import tune as run_tune

    raise typer.Exit(
        run_tune(spec, trials, workers, storage, tracking_uri, export, stop_after, archive)
    )


@app.command("tune-report")
@one_line_errors(interrupted="run the command again to write the report")
def tune_report(
    study: Annotated[str, typer.Argument(help="study TOML file with a [tune] table")],
    out: Annotated[str | None, typer.Option(help="output folder (default results/STUDY)")] = None,
    storage: StorageOpt = None,
) -> None:
    """A tuning study's history, intermediate curves, slices and parameter importances."""
    from pathlib import Path

    from pongexp.report.files import check_out
    from pongexp.tune.report import write_tune_report

    spec = load_study(study)
    folder = Path(out or f"results/{spec.name}")
    check_out(folder)
    files = write_tune_report(spec, folder, storage)
    typer.echo(f"tuning report written to {files[0]} ({len(files) - 1} CSV and PNG files beside)")


@app.command("tune-check")
@one_line_errors
def tune_check(
    study: Annotated[str, typer.Argument(help="study TOML file with a [tune] table")],
    seeds: Annotated[str, typer.Option(help="fresh seeds, comma-separated")] = "100,101",
    method: Annotated[
        str | None, typer.Option(help="the tuned method, e.g. dqn-none (if [tune] has several)")
    ] = None,
    steps: Annotated[
        int | None, typer.Option(min=1, help="agent steps per run (default: the [tune] budget)")
    ] = None,
    games: Annotated[int, typer.Option(min=1, max=MAX_GAMES, help="test games per model")] = 100,
    against: Annotated[
        str | None,
        typer.Option(help="study file whose runs are the default arm (not trained again)"),
    ] = None,
    beside: Annotated[
        str | None,
        typer.Option(help="methods of the --against study as arms beside, e.g. dqn-lstm"),
    ] = None,
    workers: WorkersOpt = 1,
    out: Annotated[str | None, typer.Option(help="output folder (default results/STUDY)")] = None,
    storage: StorageOpt = None,
    tracking_uri: UriOpt = None,
) -> None:
    """Train the best trial's values and the defaults on fresh seeds (or take the defaults'
    runs from --against) and compare their tests."""
    from pathlib import Path

    from pongexp.campaign import grid as g
    from pongexp.report.files import check_out
    from pongexp.tune.check import (
        check_against_models,
        gather,
        parse_methods,
        parse_seeds,
        plan_check,
        write_check,
    )
    from pongexp.tune.study import format_params

    spec = load_study(study)
    folder = Path(out or f"results/{spec.name}")
    check_out(folder)
    plan = plan_check(
        spec,
        parse_seeds(seeds),
        storage,
        method,
        steps,
        against=load_study(against) if against else None,
        beside=parse_methods(beside) if beside else None,
    )
    check_against_models(plan, tracking_uri)  # before hours of training, not after
    for arm in plan.arms:
        if not arm.trained:
            typer.echo(f"{arm.name}: the runs of study {arm.study}")
    for arm, grid_study in plan.studies.items():
        typer.echo(f"{arm}: {format_params(getattr(plan, arm))}")
        status = g.launch(grid_study, workers, storage, tracking_uri)
        if status:
            raise typer.Exit(status)
    tests = gather(plan, games=games, seed=0, tracking_uri=tracking_uri, progress=typer.echo)
    files = write_check(plan, tests, folder)
    typer.echo(f"check written to {files[0]}")


@app.command()
@one_line_errors(interrupted="no games were recorded")
def evaluate(
    model_uri: Annotated[
        str,
        typer.Argument(
            help="e.g. models:/pong-sarsa-lstm/3; runs:/RUN_ID plays that run's latest checkpoint"
        ),
    ],
    games: Annotated[int, typer.Option(min=1, max=MAX_GAMES, help="test games")] = 100,
    seed: Annotated[int, typer.Option(help="seed of the test games")] = 0,
    gif: Annotated[
        str | None,
        typer.Option(help="write game 0 as an animated GIF of the screen and the agent's view"),
    ] = None,
    tracking_uri: UriOpt = None,
) -> None:
    """Play greedy test games with one model and print the reward statistics."""
    check_game_seed(seed)
    from pongexp.report.games import check_writable, describe_movie, evaluate_model, save_gif
    from pongexp.stats import iqm

    if gif:
        check_writable(gif)  # before the games, not after them
    t0 = time.perf_counter()
    rewards, movie, meta = evaluate_model(
        model_uri, games=games, seed=seed, tracking_uri=tracking_uri, record=bool(gif)
    )
    dt = time.perf_counter() - t0
    where = ""
    if "checkpoint_steps" in meta:
        where = (
            f" (checkpoint at {meta['checkpoint_steps']:,} agent steps, "
            f"{meta['checkpoint_episodes']} episodes)"
        )
    typer.echo(
        f"{model_uri}{where}: {games} games in {dt:.1f} s; mean {rewards.mean():+.2f}, "
        f"IQM {iqm(rewards):+.2f}, min {rewards.min():+.0f}, max {rewards.max():+.0f}"
    )
    if gif:  # after the figures: a disk that fills up loses the movie, not the games
        save_gif(movie, gif)
        typer.echo(f"{gif}: game 0, {describe_movie(movie)}")


@app.command()
@one_line_errors(interrupted="run the command again to write the report")
def report(
    study: Annotated[str, typer.Argument(help="study TOML file (or a study name)")],
    games: Annotated[int, typer.Option(min=1, max=MAX_GAMES, help="test games per model")] = 100,
    out: Annotated[str | None, typer.Option(help="output folder (default reports/STUDY)")] = None,
    seed: Annotated[int, typer.Option(help="seed of the test games")] = 0,
    ewma: Annotated[float, typer.Option(min=0.001, max=1.0, help="EWMA factor")] = 0.1,
    replay: Annotated[bool, typer.Option(help="replay test games even if cached")] = False,
    play: Annotated[
        bool,
        typer.Option(help="play the test games a model's run has not cached (--no-play: refuse)"),
    ] = True,
    gif: Annotated[bool, typer.Option(help="one animated GIF per method")] = True,
    tracking_uri: UriOpt = None,
) -> None:
    """Registered models -> test games -> the paper's tables, figures and better statistics."""
    from pathlib import Path

    from pongexp.report.files import check_out, print_tables, write

    check_game_seed(seed)
    name = study_name(study)
    folder = Path(out or f"reports/{name}")
    check_out(folder)  # before the games, not after them
    from pongexp.report.build import build, log_report_run

    built = build(
        name,
        games=games,
        tracking_uri=tracking_uri,
        seed=seed,
        ewma_alpha=ewma,
        replay=replay,
        play=play,
        gifs=gif,
    )
    write(built, folder)
    print_tables(built)
    run_id = log_report_run(built, folder, tracking_uri=tracking_uri)
    typer.echo(f"report written to {folder}/report.html (and .md, CSVs, PNGs); run {run_id}")
