"""The report: registered models -> test games -> statistics -> tables, figures (a ``Report``),
and the MLflow run that holds its files."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.report.figures import plot_actions, plot_histograms, plot_runs, plot_training
from pongexp.report.games import ShownGame
from pongexp.report.models import ModelEntry, ReportError, find_models, test_rewards
from pongexp.report.paper import PAPER_RUNS, beside_the_paper, claims_table, paper_tests
from pongexp.report.scores import write_scores
from pongexp.report.tables import (
    action_table,
    confidence_table,
    glance_table,
    improvement_matrix,
    method_samples,
    model_table,
    run_curves,
    training_table,
)
from pongexp.tracking.store import experiment_id, mlflow_client
from pongexp.tracking.store_setup import check_writable, init_store
from pongexp.tracking.ui_views import write_methods_view


@dataclass(kw_only=True)
class Report:
    """Everything a report holds, before it is written out."""

    study: str
    games: int
    models: list[ModelEntry]
    glance: pd.DataFrame
    claims: pd.DataFrame
    table1: pd.DataFrame
    table1_mean: pd.DataFrame
    table4: pd.DataFrame
    ci: pd.DataFrame
    per_model: pd.DataFrame
    poi: pd.DataFrame
    seed_poi: pd.DataFrame
    per_seed: pd.DataFrame
    paper: pd.DataFrame
    paper_tests: pd.DataFrame
    actions: pd.DataFrame
    notes: list[str]
    figures: dict[str, bytes]
    gifs: dict[str, ShownGame]


def build(
    study: str,
    *,
    games: int = 100,
    tracking_uri: str | None = None,
    seed: int = 0,
    ewma_alpha: float = 0.1,
    replay: bool = False,
    play: bool = True,
    gifs: bool = True,
    progress=print,
) -> Report:
    """Gather models, play (or reuse) test games, write each model's test score onto its run
    and model version (``scores``) and compute every table and figure. ``play=False`` plays no
    test game: a model whose games are not cached is a ReportError before anything is written."""
    if replay and not play:
        raise ReportError("--replay plays every model's test games again; --no-play plays none")
    uri = init_store(tracking_uri)
    check_writable(uri)  # the games' cache and the report's run go there: before any game
    client = mlflow_client(uri)
    models = find_models(client, study)
    if not models:
        raise ReportError(f"no registered models are tagged with study {study!r}")
    t1, t1m = training_table(client, models)  # the runs' metrics checked before any game
    curves = run_curves(client, models)
    _test_games(
        client, models, games=games, seed=seed, uri=uri, replay=replay, play=play, progress=progress
    )
    progress(write_scores(client, models, games=games, seed=seed))
    write_methods_view(client, experiment_id(client, study, uri))  # the UI's page sorts by them
    samples, seeds = method_samples(models)
    table4, per_seed, notes = _tests(samples, seeds)
    ci = confidence_table(models)
    per_model = model_table(models)
    paper, retests, paper_means = _the_paper(models, ci, t1m, samples, seeds, notes)
    actions = action_table(models)
    figures = {
        "fig_training.png": plot_training(curves, ewma_alpha),
        "fig_runs.png": plot_runs(curves, ewma_alpha),
        "fig_test_hist.png": plot_histograms(samples),
        "fig_actions.png": plot_actions(actions),
    }
    movies: dict[str, ShownGame] = {}
    if gifs:
        movies, film_notes = _filmed_games(
            client, models, games=games, seed=seed, uri=uri, progress=progress
        )
        notes += film_notes
    return Report(
        study=study,
        games=games,
        models=models,
        glance=glance_table(ci, per_model, paper_means),
        claims=claims_table(retests, seeds) if len(retests) else pd.DataFrame(),
        table1=t1,
        table1_mean=t1m,
        table4=table4,
        ci=ci,
        per_model=per_model,
        poi=improvement_matrix(samples),
        seed_poi=improvement_matrix(seeds),
        per_seed=per_seed,
        paper=paper,
        paper_tests=retests,
        actions=actions,
        notes=notes,
        figures=figures,
        gifs=movies,
    )


def _the_paper(
    models: list[ModelEntry],
    ci: pd.DataFrame,
    table1_mean: pd.DataFrame,
    samples: dict[str, np.ndarray],
    seeds: dict[str, np.ndarray],
    notes: list[str],
) -> tuple[pd.DataFrame, pd.DataFrame, dict[str, float]]:
    """For a study on Pong: the paper's figures beside the study's, its tests run again, and
    its test mean per method; empty (and a note) for a study on another game."""
    if not all(m.game == "pong" for m in models):
        notes.append("The study is not on Pong: the paper's figures are left out.")
        return pd.DataFrame(), pd.DataFrame(), {}
    paper_means = {m: run[2] for m, run in PAPER_RUNS.items() if m in samples}
    return beside_the_paper(ci, table1_mean), paper_tests(samples, seeds), paper_means


def _test_games(
    client,
    models: list[ModelEntry],
    *,
    games: int,
    seed: int,
    uri: str,
    replay: bool,
    play: bool,
    progress: Callable[[str], object],
) -> None:
    """Each model's ``games`` test games, played or read from its run's cache, one line each."""
    for i, m in enumerate(models, 1):
        test_rewards(client, m, games=games, seed=seed, uri=uri, replay=replay, play=play)
        how = "cached" if m.eval_seconds is None else f"played in {m.eval_seconds:.1f} s"
        progress(
            f"[{i}/{len(models)}] {m.method} seed {m.seed} (v{m.version}): "
            f"{len(m.rewards)} games {how}, mean {m.rewards.mean():+.2f}"
        )


def _tests(
    samples: dict[str, np.ndarray], seeds: dict[str, np.ndarray]
) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """Table 4 on the pooled test games, the tests on per-seed means (``stats.MIN_SEEDS``
    seeds per method or more), and a note for each that was skipped."""
    notes = []
    if len(samples) < 2:
        notes.append(f"Only {len(samples)} method has models: the pairwise tests are skipped.")
    table4 = stats.pairwise_tests(samples)
    fewest = min(len(v) for v in seeds.values())
    enough = fewest >= stats.MIN_SEEDS
    per_seed = stats.per_seed_tests(seeds) if enough else stats.pairwise_tests({})
    if not enough:
        notes.append(
            f"Tests on per-seed means need >= {stats.MIN_SEEDS} seeds per method "
            f"(fewest: {fewest}); skipped."
        )
    return table4, per_seed, notes


def _filmed_games(
    client,
    models: list[ModelEntry],
    *,
    games: int,
    seed: int,
    uri: str,
    progress: Callable[[str], object],
) -> tuple[dict[str, ShownGame], list[str]]:
    """Test game 0 of each method's lowest seed, filmed, by GIF name; a note for each that
    scored otherwise than in the test games (played on another machine)."""
    from pongexp.report.games import record_game

    movies, notes = {}, []
    for meth in dict.fromkeys(m.method for m in models):
        m = next(x for x in models if x.method == meth)  # its lowest seed's model
        shown = record_game(client, m, games=games, seed=seed, uri=uri)
        movies[f"game_{meth.replace('+', '_').lower()}.gif"] = shown
        if shown.reward != m.rewards[0]:
            notes.append(
                f"{shown.caption}; its test game 0 in the games above scored "
                f"{m.rewards[0]:+.0f}: they were played on another machine, whose float "
                "rounding can change a greedy action."
            )
        progress(f"{shown.caption}: GIF of {len(shown.gif) / 1e6:.2f} MB in {shown.artifact}")
    return movies, notes


def log_report_run(report: Report, out: Path, *, tracking_uri: str | None) -> str:
    """A run named ``report`` in the study's report experiment (``report_experiment``),
    holding every file as an artifact."""
    from pongexp.tracking.store import report_experiment

    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    run = client.create_run(
        experiment_id(client, report_experiment(report.study), uri),
        run_name="report",
        tags={"pongexp.study": report.study, "pongexp.report": "true"},
    )
    client.log_param(run.info.run_id, "games", report.games)
    client.log_artifacts(run.info.run_id, str(out))
    client.set_terminated(run.info.run_id)
    return run.info.run_id
