"""Trials of several seeds: trained at once, pruned on the mean of their curves, kept in an
archive as they end and resumed from it on fresh stores (real Optuna, MLflow and Pong)."""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState
from test_tune import NAME, trials_of, write_study

from pongexp.archive.read import ArchiveError
from pongexp.config import load_study
from pongexp.tune.config import parse_tune_table
from pongexp.tune.run import tune
from pongexp.tune.seeds import MeanReporter
from pongexp.tune.trial import trial_config

SEEDS = "seeds_per_trial = 2\n"
STUDIES = Path(__file__).resolve().parents[1] / "studies"


def test_the_dqn_tuning_study_tunes_the_fast_profile_on_two_seeds_of_its_own():
    tuning, fast = load_study(STUDIES / "tune-dqn.toml"), load_study(STUDIES / "fast.toml")
    spec = parse_tune_table(tuning)
    assert tuning.base == fast.base  # the fast profile in fp32, what the export runs
    assert spec.trial_seeds(tuning.run_config().seed) == [100, 101]
    assert not {100, 101} & set(fast.axes["seed"])
    assert spec.methods == (("dqn", "none"),) and spec.trials >= 16
    assert [p.name for p in spec.space] == [
        "lr",
        "eps_end",
        "eps_decay_steps",
        "target_update",
        "n_step",
    ]
    first = dict(spec.enqueue[0])  # the study's own values, tried first
    assert first == {k: fast.base[k] for k in first} and len(first) == len(spec.space)
    assert spec.sampler_startup_trials == 6 and spec.objective == "eval_curve"
    cfg = trial_config(tuning, spec, ("dqn", "none"), first)
    assert cfg.total_steps == 300_000 and cfg.precision == "fp32" and not cfg.register_model


def _judged_study():
    """A real in-memory study with one complete trial at -15 at step 100: the median."""
    study = optuna.create_study(
        direction="maximize", pruner=optuna.pruners.MedianPruner(n_startup_trials=1)
    )
    done = study.ask()
    done.report(-15.0, step=100)
    study.tell(done, -15.0)
    return study


def test_a_trial_is_pruned_on_the_mean_of_its_seeds_not_on_its_first_seed():
    study = _judged_study()
    lucky = study.ask()  # the first seed is good, the mean is bad
    reporter = MeanReporter(lucky, 2, "step")
    assert reporter.add(0, {100: -10.0}) is None
    assert study.trials[-1].intermediate_values == {}  # not until both seeds are at 100
    assert reporter.add(1, {100: -21.0}) == 100  # mean -15.5 < -15
    assert study.trials[-1].intermediate_values == {100: -15.5}
    assert study.trials[-1].user_attrs["pruned_at"] == "step 100"
    study.tell(lucky, state=TrialState.PRUNED)

    unlucky = study.ask()  # the first seed is bad, the mean is good
    reporter = MeanReporter(unlucky, 2, "step")
    assert reporter.add(0, {100: -21.0}) is None
    assert reporter.add(1, {100: -5.0}) is None  # mean -13 > -15: it goes on
    assert study.trials[-1].intermediate_values == {100: -13.0}
    assert reporter.add(1, {200: -4.0}) is None  # seed 1 ahead: step 200 waits for seed 0
    assert set(study.trials[-1].intermediate_values) == {100}


@pytest.mark.slow
def test_seeds_train_at_once_are_pruned_together_and_resume_from_the_archive(
    store, tmp_path, capsys, empty_store
):
    """Two seeds per trial: trial 0 (random play) completes, trial 1 (greedy untrained net)
    is pruned at its first episode with both seed runs KILLED and tagged; each trial is
    exported as it ends; fresh stores imported from the archive go on to a third trial and
    train neither of the first two again."""
    study = write_study(
        tmp_path,
        SEEDS + 'pruner = "median"\npruner_startup_trials = 1\n'
        "enqueue = [{ lr = 1e-4, eps_start = 1.0, eps_decay_steps = 100000 },"
        " { lr = 1e-4, eps_start = 0.0, eps_decay_steps = 100000 }]",
        header='methods = [["dqn", "none"]]\nsampler_startup_trials = 2\nreport_every = 1',
    )
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    archive = tmp_path / "arc"
    assert tune(study, 2, 1, storage, store, None, archive=str(archive)) == 0
    assert "trial 1 pruned at episode 1 (" in capsys.readouterr().out
    first = trials_of(storage)
    assert [t.state for t in first] == [TrialState.COMPLETE, TrialState.PRUNED]
    client = MlflowClient(store, store)
    exp = client.get_experiment_by_name("tiny").experiment_id
    runs = {r.info.run_name: r for r in client.search_runs([exp]) if "pongexp.trial" in r.data.tags}
    assert set(runs) == {"trial-000-s0", "trial-000-s1", "trial-001-s0", "trial-001-s1"}
    for seed in (0, 1):
        pruned = runs[f"trial-001-s{seed}"]
        assert pruned.info.status == "KILLED" and pruned.data.tags["pongexp.pruned"] == "true"
        assert pruned.data.tags["pongexp.stopped"].startswith("pruned at episode 1")
        assert runs[f"trial-000-s{seed}"].info.status == "FINISHED"
    assert first[0].value == pytest.approx(sum(first[0].user_attrs["seed_values"]) / 2)
    assert sorted(first[1].user_attrs["seed_curves"]) == ["0", "1"]
    assert (archive / "optuna.journal").is_file() and (archive / "manifest.json").is_file()

    # a new machine: fresh MLflow store and fresh Optuna storage, only the archive
    other = empty_store(tmp_path / "b")
    fresh = f"journal:{tmp_path / 'b' / 'optuna.journal'}"
    assert tune(study, 3, 1, fresh, other, None, archive=str(archive)) == 0
    out = capsys.readouterr().out
    assert f"imported 5 run(s), the trials of {NAME}" in out
    assert "2 of 3 trials finished; 1 to run" in out
    again = trials_of(fresh)
    assert [(t.number, t.state, t.params, t.value) for t in again[:2]] == [
        (t.number, t.state, t.params, t.value) for t in first
    ]
    assert again[2].state in (TrialState.COMPLETE, TrialState.PRUNED) and len(again) == 3
    c = MlflowClient(other, other)
    exp = c.get_experiment_by_name("tiny").experiment_id
    trial_runs = [r for r in c.search_runs([exp]) if "pongexp.trial" in r.data.tags]
    trained_here = sorted(
        r.info.run_name for r in trial_runs if "pongexp.imported_from" not in r.data.tags
    )
    assert trained_here == ["trial-002-s0", "trial-002-s1"]  # trials 0 and 1 not trained again
    (parent,) = [r for r in c.search_runs([exp]) if "pongexp.tune_study" in r.data.tags]
    assert parent.info.status == "FINISHED"  # one parent: the imported one, joined
    assert {r.data.tags["mlflow.parentRunId"] for r in trial_runs} == {parent.info.run_id}


def test_a_damaged_archive_journal_is_one_line_and_trains_nothing(store, tmp_path):
    study = write_study(tmp_path, SEEDS)
    archive = tmp_path / "arc"
    archive.mkdir()
    (archive / "optuna.journal").write_text('{"op_code": 0, "worker_id": "x", "study_na\n[]\n')
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    with pytest.raises(ArchiveError) as e:
        tune(study, 1, 1, storage, store, None, archive=str(archive))
    assert str(e.value).startswith(f"archive '{archive / 'optuna.journal'}' is not an Optuna")
    assert "\n" not in str(e.value)
    assert not MlflowClient(store, store).search_runs(
        [MlflowClient(store, store).get_experiment_by_name("tiny").experiment_id]
    )
