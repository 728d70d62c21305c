"""`pongexp tune-check`: tuned values against the defaults on fresh seeds (real Pong, stores)."""

from __future__ import annotations

import os
import subprocess

import optuna
import pandas as pd
import pytest
from conftest import pongexp_cmd
from mlflow.tracking import MlflowClient

from pongexp.campaign.storage import open_storage
from pongexp.tune.study import optuna_study_name

pytestmark = pytest.mark.slow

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


def test_tune_check_trains_both_arms_on_fresh_seeds_and_compares_their_tests(store, tmp_path):
    study_file, url = tuned_study(tmp_path)
    out = tmp_path / "check"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = check_cmd(study_file, url, store, out)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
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


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--seeds", "0,7"], "--seeds: [0] trained the tuning trials; pick fresh seeds"),
        (["--seeds", "7,x"], "--seeds: '7,x' is not a comma-separated list of integers"),
        (["--method", "sarsa-lstm"], "--method: 'sarsa-lstm' is not tuned here (one of dqn-none)"),
    ],
)
def test_tune_check_bad_input_is_one_line_before_any_run(store, tmp_path, extra, needle):
    study_file, url = tuned_study(tmp_path)
    res = subprocess.run(
        check_cmd(study_file, url, store, tmp_path / "check", *extra),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"error: {needle}"]
    assert not (tmp_path / "check").exists()
