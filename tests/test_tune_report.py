"""`pongexp tune-report` reads a real Optuna journal study and writes what it found."""

from __future__ import annotations

import math
import subprocess

import optuna
import pandas as pd
import pytest
from conftest import pongexp_cmd

from pongexp.campaign.storage import open_storage
from pongexp.tune.study import optuna_study_name

STUDY = """
[study]
name = "knobs"
[run]
episodes = 2
eval_every = 1000
[grid]
algorithm = ["dqn"]
memory = ["none"]
seed = [0]
[tune]
methods = [["dqn", "none"]]
trials = 12
objective = "eval_curve"
enqueue = [{ lr = 1e-4, eps_end = 0.02 }]
[tune.space]
lr = { low = 1e-5, high = 1e-2, log = true }
eps_end = { low = 0.0, high = 0.1 }
"""


def objective(trial: optuna.Trial) -> float:
    """Only lr matters (a peak at 1e-3); eps_end is noise-free and irrelevant."""
    lr = trial.suggest_float("lr", 1e-5, 1e-2, log=True)
    trial.suggest_float("eps_end", 0.0, 0.1)
    value = -((math.log10(lr) + 3.0) ** 2)
    for step in (1, 2, 3):
        trial.report(value * step / 3, step)
    return value


def _knobs_study(tmp_path, text: str = STUDY):
    """The study file ``text`` and its dqn-none tuning study in a new journal, as ``pongexp
    tune`` names it: (study file, storage URL, Optuna study)."""
    study_file = tmp_path / "knobs.toml"
    study_file.write_text(text)
    url = f"journal:{tmp_path / 'optuna.journal'}"
    study = optuna.create_study(
        study_name=optuna_study_name("knobs", "dqn", "none"),
        storage=open_storage(url),
        direction="maximize",
        sampler=optuna.samplers.RandomSampler(seed=0),
    )
    return study_file, url, study


def test_tune_report_writes_the_study_as_it_is_in_the_storage(tmp_path):
    study_file, url, study = _knobs_study(tmp_path)
    study.enqueue_trial({"lr": 1e-4, "eps_end": 0.02})
    study.optimize(objective, n_trials=12)
    stopped = study.ask({"lr": optuna.distributions.FloatDistribution(1e-5, 1e-2, log=True)})
    stopped.report(-7.5, 1)
    study.tell(stopped, state=optuna.trial.TrialState.PRUNED)
    out = tmp_path / "report"
    res = subprocess.run(
        [*pongexp_cmd(), "tune-report", str(study_file), "--out", str(out), "--storage", url],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    table = pd.read_csv(out / "dqn-none-trials.csv")
    assert list(table.number) == list(range(13))
    complete = table[table.state == "COMPLETE"]
    assert complete.value.tolist() == pytest.approx([t.value for t in study.trials[:12]])
    assert table.lr.tolist() == pytest.approx([t.params["lr"] for t in study.trials])
    assert table.state.iloc[12] == "PRUNED" and table.value.iloc[12] == -7.5  # its last report
    weights = pd.read_csv(out / "dqn-none-importances.csv", index_col=0)["importance"]
    assert weights["lr"] > 0.5 > weights["eps_end"]  # only lr moves the value
    for name in ("history", "curves", "slices", "importances"):
        assert (out / f"dqn-none-{name}.png").read_bytes()[:4] == b"\x89PNG"
    page = (out / "tune.md").read_text()
    best = study.best_trial
    assert f"Best: trial {best.number}, value {best.value:+.3f}" in page
    assert f"Enqueued (lr=0.0001, eps_end=0.02): {study.trials[0].value:+.3f}." in page
    assert "12 complete, 1 pruned" in page
    rows = [line for line in page.splitlines() if line.startswith("| ") and "number" not in line]
    numbers = [int(row.split(" | ")[0][2:]) for row in rows]
    by_value = sorted(study.trials[:12], key=lambda t: (-t.value, t.number))
    assert numbers == [t.number for t in by_value] + [12]  # every trial, the pruned one last
    assert rows[-1].startswith("| 12 | PRUNED | -7.500 | ") and "| 1 | -7.500 |" in rows[-1]


def test_tune_report_of_an_untuned_study_is_one_line(tmp_path):
    study_file = tmp_path / "knobs.toml"
    study_file.write_text(STUDY)
    journal = tmp_path / "optuna.journal"
    optuna.create_study(study_name="other", storage=open_storage(f"journal:{journal}"))
    res = subprocess.run(
        [*pongexp_cmd(), "tune-report", str(study_file), "--storage", f"journal:{journal}"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"error: no Optuna study 'knobs:tune:dqn-none' in storage 'journal:{journal}' "
        "(run `pongexp tune` on it first)"
    ]


def test_tune_report_of_two_seeds_per_trial_shows_each_seed_and_their_mean(tmp_path):
    """Trials as a two-seed worker records them (``MeanReporter``, ``seeds``, ``seed_values``,
    ``seed_curves``): trials.csv has each seed's value, seed-curves.png each seed's curve and
    the mean, and importances still come from the trials' (mean) values."""
    from pongexp.config import load_study
    from pongexp.tune.report import seed_curves, write_tune_report
    from pongexp.tune.seeds import MeanReporter

    two = 'seeds = [100, 101]\nobjective = "eval_curve"'
    study_file, url, study = _knobs_study(tmp_path, STUDY.replace('objective = "eval_curve"', two))

    def two_seeds(trial: optuna.Trial) -> float:
        lr = trial.suggest_float("lr", 1e-5, 1e-2, log=True)  # objective's peak, unreported
        trial.suggest_float("eps_end", 0.0, 0.1)
        value = -((math.log10(lr) + 3.0) ** 2)
        curves = {100: {1: value - 1.0, 2: value - 0.5}, 101: {1: value + 1.0, 2: value + 0.5}}
        reporter = MeanReporter(trial, 2, "step")
        for i, seed in enumerate(curves):
            reporter.add(i, curves[seed])
        trial.set_user_attr("seeds", [100, 101])
        trial.set_user_attr("seed_values", [value - 0.5, value + 0.5])
        trial.set_user_attr("seed_curves", {str(s): sorted(c.items()) for s, c in curves.items()})
        return value

    study.optimize(two_seeds, n_trials=6)
    out = tmp_path / "report"
    write_tune_report(load_study(study_file), out, url)
    table = pd.read_csv(out / "dqn-none-trials.csv")
    assert table.value_s100.tolist() == pytest.approx([t.value - 0.5 for t in study.trials])
    assert table.value_s101.tolist() == pytest.approx([t.value + 0.5 for t in study.trials])
    assert (table.value_s100 + table.value_s101).tolist() == pytest.approx(
        [2 * t.value for t in study.trials]
    )
    assert sorted(seed_curves(study)[0]) == ["100", "101"]
    for name in ("seed-curves", "importances", "history"):
        assert (out / f"dqn-none-{name}.png").read_bytes()[:4] == b"\x89PNG"
    assert "2 seed(s) per trial (100, 101)" in (out / "tune.md").read_text()
