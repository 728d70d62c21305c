"""The report end to end on tiny registered models; evaluation reproducibility; bad input."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from conftest import REPO, headless_chromium, pongexp_cmd
from test_movie import check_game_gif

from pongexp.config import load_study
from pongexp.report import build as rep
from pongexp.report.figures import plot_actions
from pongexp.report.files import markdown_table, write
from pongexp.report.games import evaluate_model
from pongexp.report.models import LABELS, ReportError
from pongexp.report.tables import PONG_ACTIONS, run_curves
from pongexp.runner import train
from pongexp.runtime import cpu_name
from pongexp.tracking.store import mlflow_client

# one worker builds the module fixture once (make test: --dist loadgroup)
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("report")]

TINY = {
    "num_envs": 1,
    "episodes": 2,
    "total_steps": 0,
    "max_episode_frames": 1000,
    "learning_starts": 300,
    "train_every": 16,
    "batch_size": 16,
    "seq_len": 4,
    "burn_in": 2,
    "checkpoint_every": 2,
    "eval_every": 200,
    "eval_games": 1,
    "precision": "fp32",
    "study": "rep",
}


@pytest.fixture(scope="module")
def models(tmp_path_factory, empty_store):
    """One tiny trained and registered model per method, in a store of the module's own."""
    root = tmp_path_factory.mktemp("report")
    uri = empty_store(root)
    study = load_study(REPO / "studies" / "demo.toml")
    for cfg in study.cells(TINY | {"seed": 0}):
        assert train(cfg.replace(study="rep"), uri, progress=False).status == "finished"
    return root, uri


def test_report_files_tables_and_html(models, tmp_path):
    root, uri = models
    r = rep.build("rep", games=4, tracking_uri=uri, progress=lambda s: None)
    assert len(r.table4) == 6 and set(r.table4["better"]) <= set(LABELS.values())
    assert list(r.table1_mean["method"]) == ["DQN", "DQN+LSTM", "SARSA", "SARSA+LSTM"]
    assert len(r.table1) == 4 and (r.table1["steps"] > 0).all()
    assert set(r.table1["cpu"]) == {cpu_name()} and set(r.table1["precision"]) == {"fp32"}
    client = mlflow_client(uri)
    for row, m in zip(r.table1.itertuples(), r.models, strict=True):
        rates = [h.value for h in client.get_metric_history(m.run_id, "steps_per_second")]
        assert rates and row.steps_per_s == pytest.approx(np.median(rates)) and row.steps_per_s > 0
        assert row.hours_at_median_rate == pytest.approx(row.steps / row.steps_per_s / 3600)
    assert all(len(m.rewards) == 4 for m in r.models)
    for m in r.models:  # each model's test score on its run and model version
        run = client.get_run(m.run_id).data
        assert run.metrics["test_reward_mean"] == pytest.approx(m.rewards.mean())
        assert (run.tags["pongexp.method"], run.tags["pongexp.test_games"]) == (m.method, "4")
        version = client.get_model_version(m.name, m.version)
        assert float(version.tags["pongexp.test_reward_iqm"]) == pytest.approx(
            scipy.stats.trim_mean(m.rewards, 0.25)
        )
    assert len(r.ci) == 4 and (r.ci["mean_ci_low"] <= r.ci["mean"]).all()
    assert r.ci[["mean_seed_ci_low", "iqm_seed_ci_high"]].isna().all(axis=None)  # one seed each
    assert any("per-seed" in n for n in r.notes)  # one seed: said, not silently skipped
    # each model's own games: one row per model, its figures those of its rewards
    assert len(r.per_model) == 4
    for row, m in zip(r.per_model.itertuples(), r.models, strict=True):
        assert (row.method, row.seed, row.games) == (m.method, m.seed, 4)
        assert row.mean == pytest.approx(m.rewards.mean())
        assert row.iqm == pytest.approx(scipy.stats.trim_mean(m.rewards, 0.25))
        assert (row.min, row.max) == (m.rewards.min(), m.rewards.max())
        assert row.min <= row.mean_ci_low <= row.mean <= row.mean_ci_high <= row.max
    # at a glance: the paper's mean, the pooled mean (no CI over one seed), the model's mean
    assert list(r.glance["method"]) == list(r.ci["method"])
    for row, c in zip(r.glance.to_dict("records"), r.ci.itertuples(), strict=True):
        assert row["mean [95% CI over seeds]"] == f"{c.mean:+.2f}"
        assert row["each seed's model"] == f"{c.mean:+.2f}"  # one seed: its model's mean
    assert r.glance["paper: mean (1 seed)"].iloc[0] == "-18.18"
    assert r.paper_tests["seed_p"].isna().all()  # one seed each: no test on seeds
    assert list(r.claims["the paper's claim"]) == [
        f"{a} < {b}"
        for a, b in zip(r.paper_tests["method_1"], r.paper_tests["method_2"], strict=True)
    ]
    assert (r.claims["seeds' means: p"] == "").all()
    assert (r.claims["seed pairs for the claim"].isin(["0 of 1", "0.5 of 1", "1 of 1"])).all()
    # between seeds (one each here): 1 where the row's seed mean is higher, 0.5 on a tie
    means = dict(zip(r.per_model["method"], r.per_model["mean"], strict=True))
    for a in means:
        for b in means:
            expect = np.nan if a == b else (means[a] > means[b]) + 0.5 * (means[a] == means[b])
            np.testing.assert_equal(r.seed_poi.loc[a, b], expect)
    # beside the paper: each method's figures and the paper's six tests again on these games
    assert list(r.paper["method"]) == list(r.ci["method"])
    assert list(r.paper["mean"]) == list(r.ci["mean"]) and r.paper["paper_mean"].iloc[0] == -18.18
    assert list(r.paper["steps"]) == list(r.table1_mean["steps"])
    assert len(r.paper_tests) == 6
    for row in r.paper_tests.itertuples():
        x = next(m.rewards for m in r.models if m.method == row.method_1)
        y = next(m.rewards for m in r.models if m.method == row.method_2)
        assert row.p == pytest.approx(scipy.stats.mannwhitneyu(x, y, alternative="less").pvalue)
    out = tmp_path / "out"
    write(r, out)
    for name in (
        "report.md",
        "report.html",
        "glance.csv",
        "claims.csv",
        "table1.csv",
        "table4.csv",
        "ci.csv",
        "per_model.csv",
        "seed_prob_improvement.csv",
        "fig_training.png",
        "fig_runs.png",
        "fig_test_hist.png",
        "fig_actions.png",
        "actions.csv",
        "paper.csv",
        "paper_tests.csv",
        "test_rewards.csv",
    ):
        assert (out / name).stat().st_size > 0, name
    assert len(list(out.glob("game_*.gif"))) == 4
    # the GIFs: test game 0 of each method's model on the real screen, the game its rewards hold
    assert list(r.gifs) == [
        "game_dqn.gif",
        "game_dqn_lstm.gif",
        "game_sarsa.gif",
        "game_sarsa_lstm.gif",
    ]
    for name, shown in r.gifs.items():
        m = next(x for x in r.models if x.method == shown.method)
        assert shown.reward == m.rewards[0] and (out / name).read_bytes() == shown.gif
        check_game_gif(shown.gif)
        assert shown.artifact == f"runs:/{m.run_id}/eval/test_game-G4-S0.gif"
    html = (out / "report.html").read_text()
    assert html.count("data:image/gif;base64,") == 4 and r.gifs["game_dqn.gif"].caption in html
    md = (out / "report.md").read_text()
    assert md.index("## At a glance") < md.index("## Table 1") and "Table 4" in md
    assert "Every run, by agent step" in md
    assert "Each model's test games" in md and "between seeds" in md
    assert "Beside the paper: its Table 1 and test means" in md and "Table 4 again" in md
    # the per-run figure's curves: each episode at the agent steps it ended at, and the
    # evaluations during training at theirs, the last one at the run's end
    curves = run_curves(mlflow_client(uri), r.models)
    steps = {(row.method, row.seed): row.steps for row in r.table1.itertuples()}
    for method, runs in curves.items():
        for c in runs:
            assert len(c.rewards) == len(c.steps) == 2
            assert 0 < c.steps[0] < c.steps[1] == steps[(method, c.seed)]
            assert len(c.eval_steps) >= 2 and c.eval_steps[0] == 200
            assert c.eval_steps[-1] == steps[(method, c.seed)]
            assert ((c.eval_means >= -21) & (c.eval_means <= 21)).all()
    # the report run keeps out of the training runs' table and charts: its own experiment
    run_id = rep.log_report_run(r, out, tracking_uri=uri)
    study_exp = client.get_experiment_by_name("rep").experiment_id
    assert client.get_run(run_id).info.experiment_id != study_exp
    assert "report" not in {x.info.run_name for x in client.search_runs([study_exp])}
    assert {"report.md", "table4.csv"} <= {a.path for a in client.list_artifacts(run_id)}
    # a second build reads the cached test games instead of replaying them; its GIFs take the
    # place of the first one's on each model's run (one per run, MLflow shows it there)
    again = rep.build("rep", games=4, tracking_uri=uri, progress=lambda s: None)
    assert all(m.eval_seconds is None for m in again.models)
    for m in again.models:
        gifs = [a.path for a in client.list_artifacts(m.run_id, "eval") if a.path.endswith(".gif")]
        assert gifs == (["eval/test_game-G4-S0.gif"] if m.seed == 0 else [])
    for name, shown in again.gifs.items():
        run_id = shown.artifact.split("/")[1]
        kept = Path(client.download_artifacts(run_id, "eval/test_game-G4-S0.gif", str(tmp_path)))
        assert kept.read_bytes() == shown.gif == r.gifs[name].gif  # the same game again
    assert all(
        np.array_equal(a.rewards, b.rewards) for a, b in zip(r.models, again.models, strict=True)
    )
    # how smoothly each method played: one row per method, from the same games, cached too
    acts = again.actions.set_index("method")
    assert list(acts.index) == ["DQN", "DQN+LSTM", "SARSA", "SARSA+LSTM"]
    assert ((acts["changes_per_step"] >= 0) & (acts["changes_per_step"] <= 1)).all()
    np.testing.assert_allclose(acts[list(PONG_ACTIONS)].sum(axis=1), 1.0)
    for a, b in zip(r.models, again.models, strict=True):
        assert a.actions.steps.sum() == b.actions.steps.sum() == a.actions.counts.sum() > 0
        assert np.array_equal(a.actions.changes, b.actions.changes)
    assert "How smoothly the agents play" in md
    _screenshot_is_not_blank(out / "report.html", tmp_path / "shot.png")


def _screenshot_is_not_blank(html, png):
    subprocess.run(
        [
            *headless_chromium(png.parent / "chrome"),
            f"--screenshot={png}",
            "--window-size=1200,1600",
            html.as_uri(),
        ],
        capture_output=True,
        timeout=120,
        check=False,
    )
    from PIL import Image

    img = np.asarray(Image.open(png).convert("L"), dtype=float)
    assert img.std() > 10 and (img < 128).mean() > 0.01  # text, tables and plots drawn


def test_evaluation_is_reproducible(models):
    _, uri = models
    a, _, meta = evaluate_model("models:/pong-dqn-none/1", games=3, seed=7, tracking_uri=uri)
    b, _, _ = evaluate_model("models:/pong-dqn-none/1", games=3, seed=7, tracking_uri=uri)
    assert meta["memory"] == "none" and len(a) == 3 and np.array_equal(a, b)


def test_evaluate_writes_a_gif_of_the_real_screen(models, tmp_path):
    _, uri = models
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [*pongexp_cmd(), "evaluate", "models:/pong-sarsa-lstm/1", "--games", "2", "--gif", "g.gif"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    check_game_gif((tmp_path / "g.gif").read_bytes())
    games, filmed = out.stdout.strip().splitlines()[-2:]
    low, high = (float(games.split(f"{k} ")[1].split(",")[0]) for k in ("min", "max"))
    reward = float(filmed.split("(")[1].split(")")[0])
    assert filmed.startswith("g.gif: game 0, ") and low <= reward <= high, out.stdout


def test_cli_errors_for_missing_models(models, tmp_path):
    _, uri = models
    env = {"MLFLOW_TRACKING_URI": uri, "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    for args, needle in (
        (["report", "nosuchstudy"], "no registered models"),
        (["evaluate", "models:/pong-dqn-none/99", "--games", "1"], "cannot load"),
    ):
        out = subprocess.run(
            [*pongexp_cmd(), *args],
            env=env,
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=300,
        )
        lines = out.stderr.strip().splitlines()
        assert out.returncode != 0 and len(lines) == 1 and needle in lines[0], out.stderr


def _cache_file(client, run_id: str, games: int) -> Path:
    """Where a model's cached test games lie in the store (its run's artifact folder)."""
    root = client.get_run(run_id).info.artifact_uri.removeprefix("file://")
    return Path(root) / "eval" / f"test_rewards-G{games}-S0.json"


DAMAGED_CACHES = {
    "fewer games": (lambda d: d | {"rewards": []}, "does not hold a list of 1 rewards"),
    "a NaN reward": (lambda d: d | {"rewards": [float("nan")]}, "no game can give"),
    "a score past 21": (lambda d: d | {"rewards": [30]}, "no game can give"),
    "counts that miss a step": (
        lambda d: d | {"action_steps": [d["action_steps"][0] + 1]},
        "do not add up",
    ),
    "more changes than steps": (
        lambda d: d | {"action_changes": [d["action_steps"][0]]},
        "do not add up",
    ),
    "action lists of another length": (
        lambda d: d | {"action_steps": d["action_steps"] * 2},
        "not 1 games each",
    ),
}


def test_a_damaged_cache_of_test_games_is_one_line_and_replay_replaces_it(models, tmp_path):
    root, uri = models
    client = mlflow_client(uri)
    first = rep.build("rep", games=1, tracking_uri=uri, gifs=False, progress=lambda s: None)
    m = first.models[0]
    path = _cache_file(client, m.run_id, 1)
    good = json.loads(path.read_text())
    assert good["rewards"] == m.rewards.tolist()
    for case, (spoil, needle) in DAMAGED_CACHES.items():
        path.write_text(json.dumps(spoil(dict(good))))
        with pytest.raises(ReportError) as refused:
            rep.build("rep", games=1, tracking_uri=uri, gifs=False, progress=lambda s: None)
        msg = str(refused.value)
        assert needle in msg and m.run_id in msg and "\n" not in msg, (case, msg)
    # the command says so in one line and exits non-zero; the file is left as it is
    out = subprocess.run(
        [*pongexp_cmd(), "report", "rep", "--games", "1", "--no-gif", "--out", str(tmp_path)],
        env={"MLFLOW_TRACKING_URI": uri, "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and len(lines) == 1 and "not 1 games each" in lines[0], out.stderr
    assert json.loads(path.read_text())["action_steps"] == good["action_steps"] * 2
    # --replay plays the games again and writes a sound cache, which the next report reads
    again = rep.build(
        "rep", games=1, tracking_uri=uri, gifs=False, replay=True, progress=lambda s: None
    )
    assert np.array_equal(again.models[0].rewards, m.rewards)  # same seed, same games
    assert json.loads(path.read_text()) == good
    # a cache from before action statistics (rewards alone) is played again, not refused
    path.write_text(json.dumps({"rewards": good["rewards"]}))
    old = rep.build("rep", games=1, tracking_uri=uri, gifs=False, progress=lambda s: None)
    assert old.models[0].eval_seconds is not None and old.models[1].eval_seconds is None
    assert json.loads(path.read_text()) == good


def test_a_model_whose_seed_tag_is_not_a_seed_is_one_line(models):
    # the tag is editable in the MLflow UI; it once ended the report with a ValueError
    _, uri = models
    client = mlflow_client(uri)
    try:
        client.set_model_version_tag("pong-sarsa-lstm", "1", "pongexp.seed", "abc")
        with pytest.raises(ReportError, match="pong-sarsa-lstm version 1: tag pongexp.seed 'abc'"):
            rep.build("rep", games=1, tracking_uri=uri, gifs=False, progress=lambda s: None)
    finally:
        client.set_model_version_tag("pong-sarsa-lstm", "1", "pongexp.seed", "0")


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("total_steps", float("nan"), "metric total_steps holds nan, not a count"),
        ("wall_seconds", -5.0, "metric wall_seconds holds -5.0, not a count"),
        ("steps_per_second", float("nan"), "metric steps_per_second holds nan"),
        ("episode_reward", float("nan"), "metric episode_reward holds nan, not a finite number"),
        ("eval_reward_mean", float("nan"), "metric eval_reward_mean holds nan"),
    ],
)
def test_a_run_metric_no_run_writes_is_one_line_before_any_game(
    models, tmp_path, key, value, needle
):
    # any writer of the store can log any number; a NaN once ended the report in a ValueError
    _, uri = models
    shutil.copy(uri.removeprefix("sqlite:///"), tmp_path / "copy.db")  # the runs, not their files
    copy = f"sqlite:///{tmp_path / 'copy.db'}"
    client = mlflow_client(copy)
    run_id = client.get_model_version("pong-dqn-none", "1").run_id
    client.log_metric(run_id, key, value, step=10**9)
    with pytest.raises(ReportError, match=needle) as refused:
        rep.build("rep", games=3, tracking_uri=copy, gifs=False, progress=lambda s: None)
    assert run_id in str(refused.value) and "\n" not in str(refused.value)
    assert not _cache_file(client, run_id, 3).exists()  # no game played


def test_action_plot_takes_seeds_that_played_alike():
    # agents that lose every game alike: the pooled change rate comes out one rounding step
    # below the seeds' minimum, and matplotlib refuses a negative error bar
    rate = 0.1 + 0.2  # 0.30000000000000004
    row = {"method": "DQN", "changes_per_step": 0.3, "seed_min": rate, "seed_max": rate}
    table = pd.DataFrame([row | {"NOOP": 1.0}])
    assert table["changes_per_step"][0] < table["seed_min"][0]
    assert plot_actions(table)[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_tables_write_large_counts_with_separators():
    df = pd.DataFrame(
        {"seed": [2], "steps": [500_005], "mean": [12.377], "u": [76_768.0], "reject": [True]}
    )
    row = markdown_table(df).splitlines()[2]
    assert row == "| 2 | 500,005 | 12.377 | 76,768 | yes |"
