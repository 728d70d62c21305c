"""`pongexp tune-check`: tuned values against the defaults on fresh seeds, or against a study's
own runs (real Pong, stores); the check's tests against scipy."""

from __future__ import annotations

import os
import re
import subprocess
from types import SimpleNamespace

import numpy as np
import optuna
import pandas as pd
import pytest
from conftest import pongexp_cmd
from mlflow.tracking import MlflowClient
from scipy import stats as sps

from pongexp.campaign.storage import open_storage
from pongexp.config import ConfigError, load_study
from pongexp.tune.check import check_tests, parse_methods, plan_check
from pongexp.tune.study import optuna_study_name

# one short Pong episode per run (1,000 frames), so a check of 2 arms x 2 seeds takes seconds
STUDY = """
[study]
name = "knob"
[run]
episodes = 1
total_steps = 0
num_envs = 1
max_episode_frames = 1000
learning_starts = 100
train_every = 16
batch_size = 16
replay_size = 1000
lr = 1e-4
eps_end = 0.02
checkpoint_every = 1
log_every = 200
precision = "fp32"
[grid]
algorithm = ["dqn"]
memory = ["none"]
seed = [0]
[tune]
methods = [["dqn", "none"]]
trials = 2
[tune.space]
lr = { low = 1e-5, high = 1e-3, log = true }
eps_end = { low = 0.0, high = 0.1 }
"""


def tuned_study(tmp_path):
    """The study file and a journal whose Optuna study has one complete trial (the best)."""
    study_file = tmp_path / "knob.toml"
    study_file.write_text(STUDY)
    url = f"journal:{tmp_path / 'optuna.journal'}"
    study = optuna.create_study(
        study_name=optuna_study_name("knob", "dqn", "none"),
        storage=open_storage(url),
        direction="maximize",
    )
    dists = {
        "lr": optuna.distributions.FloatDistribution(1e-5, 1e-3, log=True),
        "eps_end": optuna.distributions.FloatDistribution(0.0, 0.1),
    }
    study.add_trial(
        optuna.trial.create_trial(
            params={"lr": 3e-4, "eps_end": 0.05}, distributions=dists, value=-19.0
        )
    )
    study.add_trial(
        optuna.trial.create_trial(
            params={"lr": 2e-5, "eps_end": 0.08}, distributions=dists, value=-21.0
        )
    )
    return study_file, url


def check_cmd(study_file, url, store, out, *extra):
    return [
        *pongexp_cmd(),
        "tune-check",
        str(study_file),
        "--seeds",
        "7,8",
        "--games",
        "3",
        "--out",
        str(out),
        "--storage",
        url,
        "--tracking-uri",
        store,
        *extra,
    ]


@pytest.mark.slow
@pytest.mark.parametrize(
    "against, extra, needle",
    [
        (None, ["--seeds", "0,7"], "--seeds: [0] trained the tuning trials; pick fresh seeds"),
        (None, ["--seeds", "7,x"], "--seeds: '7,x' is not a comma-separated list of integers"),
        (
            None,
            ["--method", "sarsa-lstm"],
            "--method: 'sarsa-lstm' is not tuned here (one of dqn-none)",
        ),
        (
            None,
            ["--beside", "dqn-lstm"],
            "--beside: names methods of the --against study; give --against",
        ),
        (
            {"lr": 2e-4},
            [],
            "--against: the dqn-none runs of study 'other' are not the default arm's: lr differ",
        ),
    ],
)
def test_tune_check_bad_input_is_one_line_before_any_run(store, tmp_path, against, extra, needle):
    study_file, url = tuned_study(tmp_path)
    if against is not None:  # a study whose runs are not the default arm's
        extra = ["--against", base_study(tmp_path, "other", **against), *extra]
    res = subprocess.run(
        check_cmd(study_file, url, store, tmp_path / "check", *extra),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"error: {needle}"]
    assert not (tmp_path / "check").exists()


def base_study(tmp_path, name: str = "base", **changes) -> str:
    """A study file of DQN and DQN+LSTM on seeds 7 and 8 whose [run] is the tuning study's (the
    check's default arm), with ``changes`` to [run]."""
    head, rest = STUDY.split("[run]\n", 1)
    run, _ = rest.split("[grid]", 1)
    for key, value in changes.items():
        run = re.sub(rf"^{key} = .*$", f"{key} = {value!r}", run, flags=re.M)
    text = f'[study]\nname = "{name}"\n[run]\n{run}'
    text += '[grid]\nalgorithm = ["dqn"]\nmemory = ["none", "lstm"]\nseed = [7, 8]\n'
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return str(path)


def check_both_arms_on_fresh_seeds(study_file, url, store, out, env) -> None:
    """The check without --against trains the default arm and compares both arms' tests."""
    cmd = check_cmd(study_file, url, store, out)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "knob-check-tuned: all 2 cells are done; nothing to do" in res.stdout  # kept
    client = MlflowClient(store, store)
    lr = {}
    for arm in ("default", "tuned"):
        exp = client.get_experiment_by_name(f"knob-check-{arm}")
        runs = client.search_runs([exp.experiment_id])
        assert sorted(r.info.run_name for r in runs) == ["dqn-none-s7", "dqn-none-s8"]
        assert {r.info.status for r in runs} == {"FINISHED"}
        lr[arm] = {float(r.data.params["lr"]) for r in runs}
    assert lr == {"default": {1e-4}, "tuned": {3e-4}}  # the best trial's value, not the other
    table = pd.read_csv(out / "check.csv")
    assert sorted(zip(table.arm, table.seed, strict=True)) == [
        ("default", 7),
        ("default", 8),
        ("tuned", 7),
        ("tuned", 8),
    ]
    assert (table.games == 3).all() and table["mean"].between(-21, 21).all()
    arms = pd.read_csv(out / "check_arms.csv").set_index("arm")
    for arm in ("default", "tuned"):
        rows = table[table.arm == arm]
        assert arms.loc[arm, "games"] == 6
        assert arms.loc[arm, "mean"] == pytest.approx(rows["mean"].mean())  # equal game counts
    page = (out / "check.md").read_text()
    assert "Tuned: trial 0 (lr=0.0003, eps_end=0.05" in page and "Default: lr=0.0001" in page
    assert (out / "check.png").read_bytes()[:4] == b"\x89PNG"
    # again: nothing trained, no game replayed
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert again.returncode == 0, again.stderr
    assert "all 2 cells are done" in again.stdout and "played" not in again.stdout
    assert pd.read_csv(out / "check.csv").equals(table)
    # (a check on other seeds trains only its own cells: the grid's rule, tests/test_grid.py)


@pytest.mark.slow
def test_tune_check_against_a_studys_runs_and_on_fresh_seeds(store, tmp_path):
    """Against a study's runs only the tuned arm trains, and the study's models missing from
    the store are one line before anything trains; the plain check then trains the default arm
    beside the same tuned runs."""
    study_file, url = tuned_study(tmp_path)
    base = base_study(tmp_path)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = tmp_path / "check"
    cmd = check_cmd(study_file, url, store, out, "--against", base, "--beside", "dqn-lstm")
    # the base study's runs are not in this store yet: one line, and nothing trained
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        "error: study 'base' has no registered dqn-none model of seed 7 in this store: "
        "import its archive first (pongexp import DIR)"
    ]
    assert MlflowClient(store, store).get_experiment_by_name("knob-check-tuned") is None
    grid = [*pongexp_cmd(), "grid", base, "--storage", url, "--tracking-uri", store]
    res = subprocess.run(grid, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "knob-check-tuned: 0 of 2 cells done, 2 queued now" in res.stdout
    client = MlflowClient(store, store)
    assert client.get_experiment_by_name("knob-check-default") is None  # the base's runs
    tuned = client.search_runs([client.get_experiment_by_name("knob-check-tuned").experiment_id])
    assert sorted(r.info.run_name for r in tuned) == ["dqn-none-s7", "dqn-none-s8"]
    base_runs = client.search_runs([client.get_experiment_by_name("base").experiment_id])
    base_models = {
        (r.data.tags["pongexp.method"], int(r.data.params["seed"])): r.info.run_id
        for r in base_runs
    }
    table = pd.read_csv(out / "check.csv")
    assert list(dict.fromkeys(table.arm)) == ["default", "tuned", "DQN+LSTM"]
    for arm, method in (("default", "DQN"), ("DQN+LSTM", "DQN+LSTM")):  # the base study's models
        for row in table[table.arm == arm].itertuples():
            name, version = row.model.split("/")
            run_id = client.get_model_version(name, version).run_id
            assert run_id == base_models[(method, row.seed)]
    rewards = pd.read_csv(out / "check.csv")
    assert (rewards.games == 3).all()
    tests = pd.read_csv(out / "check_tests.csv")
    assert sorted(zip(tests.a, tests.b, strict=True)) == sorted(
        [("default", "tuned"), ("default", "DQN+LSTM"), ("tuned", "DQN+LSTM")]
    )
    assert tests.seed_p.isna().all()  # two seeds an arm: no test on seeds
    page = (out / "check.md").read_text()
    assert "Default: lr=0.0001, eps_end=0.02 (the runs of study base)" in page
    assert "DQN+LSTM: the runs of study base." in page and "| p (seeds) |" in page
    assert "default: the runs of study base" in res.stdout
    check_both_arms_on_fresh_seeds(study_file, url, store, tmp_path / "plain", env)


@pytest.mark.parametrize(
    "seeds, beside, needle",
    [
        ([7, 9], "", "--against: study 'other' has no run of dqn-none on seed 9"),
        ([7, 8], "sarsa-lstm", "--against: study 'other' has no run of sarsa-lstm on seed 7"),
        ([7, 8], "dqn-none", "--beside: dqn-none is the default arm already"),
        (
            [7, 8],
            "dqn-gru",
            "--beside: 'dqn-gru' is not a method "
            "(one of dqn-none, dqn-lstm, sarsa-none, sarsa-lstm)",
        ),
    ],
)
def test_a_check_against_a_study_needs_its_runs_of_every_arm(tmp_path, seeds, beside, needle):
    study_file, url = tuned_study(tmp_path)
    against = load_study(base_study(tmp_path, "other"))
    with pytest.raises(ConfigError) as err:
        plan_check(
            load_study(study_file), seeds, url, against=against, beside=parse_methods(beside)
        )
    assert str(err.value) == needle


def test_the_checks_tests_on_games_and_on_seeds_match_scipy():
    rng = np.random.default_rng(3)
    centre = {"default": -5.0, "tuned": 2.0, "DQN+LSTM": 2.5}
    models = [
        SimpleNamespace(method=arm, seed=s, rewards=rng.normal(c + s, 3.0, 20).round())
        for arm, c in centre.items()
        for s in range(5)
    ]
    games = {a: np.concatenate([m.rewards for m in models if m.method == a]) for a in centre}
    seeds = {a: np.array([m.rewards.mean() for m in models if m.method == a]) for a in centre}
    tests = check_tests(models).set_index(["a", "b"])
    assert list(tests.index) == [
        ("default", "tuned"),
        ("default", "DQN+LSTM"),
        ("tuned", "DQN+LSTM"),
    ]
    for (a, b), r in tests.iterrows():
        better, worse = (a, b) if games[a].mean() >= games[b].mean() else (b, a)
        assert (r.better, r.worse) == (better, worse)
        ref = sps.mannwhitneyu(games[better], games[worse], alternative="greater").pvalue
        assert r.p == pytest.approx(ref)
        seed_ref = sps.mannwhitneyu(seeds[better], seeds[worse], alternative="greater").pvalue
        assert r.seed_p == pytest.approx(seed_ref)
        wins = (seeds[better][:, None] > seeds[worse][None, :]).mean()
        ties = (seeds[better][:, None] == seeds[worse][None, :]).mean()
        assert r.seed_prob_improvement == pytest.approx(wins + 0.5 * ties)
    # default's five seeds all below tuned's: 1/252, under Bonferroni 0.05/3; tuned and
    # DQN+LSTM interleaved: not rejected
    assert tests.loc[("default", "tuned"), "seed_p"] == pytest.approx(1 / 252)
    assert tests.loc[("default", "tuned"), "seed_reject_bonferroni"]
    assert not tests.loc[("tuned", "DQN+LSTM"), "seed_reject_holm"]
    four = [m for m in models if m.seed < 4]
    assert check_tests(four)["seed_p"].isna().all()
    assert check_tests(four)["seed_reject_holm"].isna().all()
