"""Tuning on real Pong with real Optuna storages (journal file, PostgreSQL) and MLflow stores."""

from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys

import optuna
import pytest
from backends import stores
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState

from pongexp.agent.callbacks import Callbacks, Hooks
from pongexp.campaign.storage import open_storage
from pongexp.campaign.workers import ProgressAttr
from pongexp.config import ConfigError, load_study
from pongexp.runtime import StopTraining
from pongexp.tune.objective import Reporter, curve_value, eval_step
from pongexp.tune.run import parse_tune_table, tune
from pongexp.tune.study import optuna_study_name, pruner, running_line, trial_line

pytestmark = pytest.mark.slow

# 250 agent steps per episode (1,000 frames): a trial of 2 episodes takes a few seconds.
# eps_start is tuned so that trials differ deterministically: eps_start = 1 plays at random
# (the decay is far longer than the trial), eps_start = 0 plays the untrained net greedily,
# which loses every point and is pruned against the random trial at its second episode.
STUDY = """
[study]
name = "tiny"
[run]
episodes = 2
total_steps = 0
num_envs = 1
max_episode_frames = 1000
learning_starts = 100
train_every = 16
batch_size = 16
replay_size = 1000
eps_start = 1.0
eps_end = 0.0
eps_decay_steps = 100000
checkpoint_every = 10
log_every = 200
precision = "fp32"
{run}
[grid]
algorithm = ["dqn"]
memory = ["none"]
seed = [0]
[tune]
{header}
{tune}
[tune.space]
lr = {{ low = 1e-5, high = 1e-3, log = true }}
eps_start = {{ low = 0.0, high = 1.0 }}
eps_decay_steps = {{ low = 1000, high = 100000, log = true }}
{space}
"""

PRUNING = """
pruner = "median"
pruner_startup_trials = 1
pruner_warmup_steps = 0
enqueue = [
    { lr = 1e-4, eps_start = 1.0, eps_decay_steps = 100000 },
    { lr = 1e-4, eps_start = 0.0, eps_decay_steps = 100000 },
]
"""

HEADER = """
methods = [["dqn", "none"]]
trials = 4
report_every = 1
sampler_seed = 0
sampler_startup_trials = 2
"""

NAME = optuna_study_name("tiny", "dqn", "none")


def write_study(
    tmp_path, tune_lines: str = PRUNING, space: str = "", header: str = HEADER, run: str = ""
):
    p = tmp_path / "tiny.toml"
    p.write_text(STUDY.format(header=header, tune=tune_lines, space=space, run=run))
    return load_study(p)


def trials_of(storage: str) -> list:
    return optuna.load_study(study_name=NAME, storage=open_storage(storage)).get_trials()


def nested_runs(uri: str):
    c = MlflowClient(uri, uri)
    exp = c.get_experiment_by_name("tiny")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("pongexp.tune_study") == NAME]
    assert len(parents) == 1
    parent = parents[0]
    kids = {
        int(r.data.tags["pongexp.trial"]): r
        for r in runs
        if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id
    }
    assert len(kids) == len(runs) - 1  # every run but the parent is a trial
    return c, parent, kids


def test_tuning_study_prunes_tracks_every_trial_and_exports_the_best(store, tmp_path, capsys):
    study = write_study(tmp_path)
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    export = tmp_path / "tiny-tuned.toml"
    assert tune(study, None, 1, storage, store, str(export)) == 0
    out = capsys.readouterr().out
    assert "dqn-none:" in out and "best train_reward" in out
    assert "dqn-none: trial 1 pruned at episode 1 (" in out  # eps_start = 0: pruned at once

    ts = trials_of(storage)
    assert len(ts) == 4 and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in ts)
    assert ts[0].state == TrialState.COMPLETE and ts[0].params["eps_start"] == 1.0
    assert ts[1].state == TrialState.PRUNED and ts[1].params["eps_start"] == 0.0
    assert isinstance(ts[2].params["eps_decay_steps"], int)
    assert all(t.user_attrs["progress"]["episode"] >= 1 for t in ts)  # what the status shows
    assert all(t.user_attrs["progress"]["steps"] > 0 for t in ts)

    c, parent, kids = nested_runs(store)
    assert sorted(kids) == [0, 1, 2, 3]
    assert len({r.data.tags["pongexp.cell"] for r in kids.values()}) == 4
    for t in ts:
        run = kids[t.number]
        assert t.user_attrs["run_id"] == run.info.run_id
        assert run.data.tags["pongexp.optuna_study"] == NAME
        assert float(run.data.params["lr"]) == t.params["lr"]
        assert int(run.data.params["eps_decay_steps"]) == t.params["eps_decay_steps"]
        assert run.data.params["register_model"] == "False"
        if t.state == TrialState.PRUNED:
            assert run.info.status == "KILLED"
            assert run.data.tags["pongexp.pruned"] == "true"
            assert "pongexp.failure" not in run.data.tags
            assert run.data.tags["pongexp.stopped"].startswith("pruned at episode")
        else:
            assert run.info.status == "FINISHED" and "pongexp.pruned" not in run.data.tags
            assert run.data.metrics["tune_objective"] == pytest.approx(t.value)
    assert not c.search_registered_models()  # tuning trials register no model

    best = max((t for t in ts if t.state == TrialState.COMPLETE), key=lambda t: t.value)
    assert parent.info.status == "FINISHED" and parent.info.run_name == "tune-dqn-none"
    assert parent.data.metrics["best_value"] == pytest.approx(best.value)
    assert parent.data.metrics["best_lr"] == pytest.approx(best.params["lr"])
    assert parent.data.tags["best.trial"] == str(best.number)
    assert float(parent.data.tags["best.lr"]) == best.params["lr"]

    tuned = load_study(export)
    assert tuned.name == "tiny-tuned"
    assert tuned.base["lr"] == best.params["lr"]
    assert tuned.base["eps_decay_steps"] == best.params["eps_decay_steps"]
    assert tuned.base["max_episode_frames"] == 1000 and tuned.axes == study.axes
    assert tuned.cells()[0].lr == best.params["lr"]


def test_a_tuning_study_moves_to_another_store_with_its_trials_under_one_parent(
    store, tmp_path, capsys, empty_store
):
    """Export the study's trials (complete and pruned) and their parent, import them into an
    empty store, and tuning there goes on under the imported parent (one study, one parent)."""
    from pongexp.archive.export import export_study
    from pongexp.archive.import_runs import import_archive

    study = write_study(tmp_path)
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    assert tune(study, None, 1, storage, store, None) == 0
    _, parent_a, kids_a = nested_runs(store)
    assert export_study("tiny", tmp_path / "arc", store, progress=lambda s: None) == 5

    other = empty_store(tmp_path / "b")
    assert import_archive(tmp_path / "arc", other, progress=lambda s: None) == (5, 0)
    c, parent, kids = nested_runs(other)
    assert sorted(kids) == sorted(kids_a) == [0, 1, 2, 3]
    for n, run in kids.items():
        assert run.info.status == kids_a[n].info.status
        assert run.data.tags["pongexp.imported_from"] == kids_a[n].info.run_id
        assert run.data.metrics == kids_a[n].data.metrics
    assert kids[1].info.status == "KILLED" and kids[1].data.tags["pongexp.pruned"] == "true"
    assert parent.info.status == "FINISHED"
    assert parent.data.metrics["best_value"] == parent_a.data.metrics["best_value"]
    best = int(parent.data.tags["best.trial"])
    assert parent.data.tags["best.run_id"] == kids[best].info.run_id  # its id in this store
    assert import_archive(tmp_path / "arc", other, progress=lambda s: None) == (0, 5)

    assert tune(study, 5, 1, storage, other, None) == 0  # the next session goes on
    _, parent_b, kids = nested_runs(other)
    assert parent_b.info.run_id == parent.info.run_id and sorted(kids) == [0, 1, 2, 3, 4]
    assert "pongexp.imported_from" not in kids[4].data.tags
    assert parent_b.info.status == "FINISHED"

    # and on to a third store: the second store's archive names runs by the archive's ids
    assert export_study("tiny", tmp_path / "arc", other, progress=lambda s: None) == 6
    third = empty_store(tmp_path / "c")
    assert import_archive(tmp_path / "arc", third, progress=lambda s: None) == (6, 0)
    _, parent_c, kids = nested_runs(third)
    assert sorted(kids) == [0, 1, 2, 3, 4]  # every trial under the one parent
    best = int(parent_c.data.tags["best.trial"])
    assert parent_c.data.tags["best.run_id"] == kids[best].info.run_id


def _dead_pid() -> str:
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    return proc.stdout.strip()


def test_interrupted_tuning_continues_and_requeues_a_dead_workers_trial(store, tmp_path, capsys):
    study = write_study(tmp_path, 'objective = "eval"\neval_games = 1\npruner = "none"')
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    assert tune(study, 2, 1, storage, store, None) == 0
    first = [(t.number, t.state, t.params, t.value) for t in trials_of(storage)]
    assert [s for _, s, _, _ in first] == [TrialState.COMPLETE] * 2
    c, parent, _ = nested_runs(store)
    assert parent.info.status == "FINISHED"

    # a worker of this host took a trial and died (its pid is gone)
    o = optuna.load_study(study_name=NAME, storage=open_storage(storage))
    dead_params = {"lr": 3e-4, "eps_start": 1.0, "eps_decay_steps": 5000}
    o.enqueue_trial(dead_params)
    dead = o.ask()
    for dim in parse_tune_table(study).space:
        dim.suggest(dead)
    dead.set_user_attr("host", socket.gethostname())
    dead.set_user_attr("pid", _dead_pid())
    dead.set_user_attr("pid_start", "x")
    capsys.readouterr()

    assert tune(study, 3, 1, storage, store, None) == 0
    out = capsys.readouterr().out
    assert f"re-queued 1 trial(s) of dead workers: trial {dead.number}" in out
    ts = trials_of(storage)
    assert [(t.number, t.state, t.params, t.value) for t in ts[:2]] == first  # untouched
    assert ts[dead.number].state == TrialState.FAIL
    redo = ts[-1]
    assert redo.state == TrialState.COMPLETE and redo.params == dead_params
    assert redo.user_attrs["requeued_from"] == dead.number
    assert sum(t.state == TrialState.COMPLETE for t in ts) == 3 and len(ts) == 4
    c, parent, kids = nested_runs(store)
    assert sorted(kids) == [0, 1, redo.number] and parent.info.status == "FINISHED"
    assert all(r.info.status == "FINISHED" for r in kids.values())
    assert float(kids[redo.number].data.params["lr"]) == dead_params["lr"]

    assert tune(study, 3, 1, storage, store, None) == 0  # nothing left: no new trial
    assert "0 to run" in capsys.readouterr().out and len(trials_of(storage)) == 4


def test_seeds_per_trial_are_nested_runs_and_the_trial_scores_their_mean_eval_curve(
    store, tmp_path
):
    # 2 episodes of 250 agent steps; one greedy evaluation game at steps 200, 400 and the end
    study = write_study(
        tmp_path,
        'objective = "eval_curve"\nseeds_per_trial = 2\npruner = "none"',
        header='methods = [["dqn", "none"]]\ntrials = 2\nsampler_startup_trials = 2',
        run="eval_every = 200\neval_games = 1",
    )
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    assert tune(study, None, 1, storage, store, None) == 0
    ts = trials_of(storage)
    assert [t.state for t in ts] == [TrialState.COMPLETE] * 2
    client = MlflowClient(store, store)
    exp = client.get_experiment_by_name("tiny").experiment_id
    runs = {r.info.run_name: r for r in client.search_runs([exp]) if "pongexp.trial" in r.data.tags}
    assert set(runs) == {"trial-000-s0", "trial-000-s1", "trial-001-s0", "trial-001-s1"}
    for t in ts:
        seed_runs = [runs[f"trial-{t.number:03d}-s{seed}"] for seed in (0, 1)]
        assert [r.info.run_id for r in seed_runs] == t.user_attrs["run_ids"]
        assert t.user_attrs["run_id"] == seed_runs[0].info.run_id
        assert [int(r.data.params["seed"]) for r in seed_runs] == [0, 1]
        assert [r.data.tags["pongexp.trial_seed_index"] for r in seed_runs] == ["0", "1"]
        assert len({r.data.tags["mlflow.parentRunId"] for r in seed_runs}) == 1
        values = []
        for r in seed_runs:  # each seed's value: the mean of its evaluation curve
            curve = client.get_metric_history(r.info.run_id, "eval_reward_mean")
            assert sorted(m.step for m in curve) == [200, 400, 500]
            mean = sum(m.value for m in curve) / 3
            assert r.data.metrics["tune_objective"] == pytest.approx(mean)
            values.append(mean)
        assert t.user_attrs["seed_values"] == pytest.approx(values)
        assert t.value == pytest.approx(sum(values) / 2)


def test_eval_curve_reports_its_running_mean_by_agent_step_and_prunes(tmp_path):
    spec = parse_tune_table(
        write_study(
            tmp_path,
            'objective = "eval_curve"\npruner = "median"',
            run="eval_every = 100",
        )
    )
    assert curve_value([(100, -21.0), (200, -19.0), (300, -14.0)]) == pytest.approx(-18.0)
    study = optuna.create_study(
        direction="maximize", pruner=optuna.pruners.MedianPruner(n_startup_trials=1)
    )
    good = study.ask()
    reporter = Reporter(good, spec)
    reporter.on_episode(0, [-21.0])  # the training curve is not this objective's
    reporter.on_eval([(100, -20.0)])
    reporter.on_eval([(100, -20.0), (200, -10.0)])
    assert good.storage.get_trial(good._trial_id).intermediate_values == {100: -20.0, 200: -15.0}
    study.tell(good, -15.0)
    bad = study.ask()
    reporter = Reporter(bad, spec)
    with pytest.raises(StopTraining, match="pruned at step 100"):
        reporter.on_eval([(100, -21.0)])
    assert reporter.pruned_at == ("pongexp.pruned_at_step", 100)
    study.tell(bad, state=optuna.trial.TrialState.PRUNED)
    assert trial_line(study.trials[-1]).startswith("trial 1 pruned at step 100 (")


def test_eval_curve_reports_at_the_scheduled_steps_so_trials_are_compared(tmp_path):
    """Evaluations run at the first vector step past each multiple of eval_every, a few agent
    steps later in each trial; the trials must still report, and be judged at, equal steps."""
    spec = parse_tune_table(
        write_study(tmp_path, 'objective = "eval_curve"\npruner = "median"', run="eval_every = 100")
    )
    assert eval_step([(103, -20.0)], 100) == 100
    assert eval_step([(103, -20.0), (205, -19.0)], 100) == 200
    assert eval_step([(103, -20.0), (205, -19.0), (250, -18.0)], 100) == 250  # the final net's
    assert eval_step([(103, -20.0)], 0) == 103
    study = optuna.create_study(direction="maximize", pruner=pruner(spec_with(spec, 2)))
    for jitter in (3, 6):  # two complete trials, evaluated a few steps apart
        good = study.ask()
        reporter = Reporter(good, spec, 100)
        reporter.on_eval([(100 + jitter, -18.0)])
        reporter.on_eval([(100 + jitter, -18.0), (200 + jitter, -10.0)])
        study.tell(good, -14.0)
    assert [sorted(t.intermediate_values) for t in study.trials] == [[100, 200], [100, 200]]
    bad = study.ask()
    reporter = Reporter(bad, spec, 100)
    with pytest.raises(StopTraining, match="pruned at step 100"):
        reporter.on_eval([(107, -21.0)])  # below the median of both at 100


def spec_with(spec, startup: int):
    """``spec`` with median pruning from ``startup`` complete trials on."""
    return dataclasses.replace(spec, pruner_startup_trials=startup)


def test_the_median_pruner_needs_as_many_trials_at_a_step_as_its_startup_trials(tmp_path):
    spec = parse_tune_table(
        write_study(tmp_path, 'objective = "eval_curve"\npruner = "median"', run="eval_every = 100")
    )
    study = optuna.create_study(direction="maximize", pruner=pruner(spec_with(spec, 2)))
    for steps in ((100,), (100, 200)):  # two complete trials, one of them reported step 200
        good = study.ask()
        for step in steps:
            good.report(-10.0, step)
        study.tell(good, -10.0)
    early, late = study.ask(), study.ask()
    early.report(-21.0, 100)
    assert early.should_prune()
    late.report(-21.0, 200)
    assert not late.should_prune()  # one trial at step 200 is not a median of two


@pytest.mark.parametrize(
    ("objective", "budget", "resource"),
    [("eval_curve", "total_steps = 3000", 3000), ("train_reward", "episodes = 7", 7)],
)
def test_hyperband_counts_its_resource_in_the_unit_the_objective_reports(
    tmp_path, objective, budget, resource
):
    tune_table = f'objective = "{objective}"\npruner = "hyperband"\n{budget}'
    spec = parse_tune_table(write_study(tmp_path, tune_table, run="eval_every = 100"))
    assert pruner(spec)._max_resource == resource  # agent steps for eval_curve, else episodes


def test_a_running_trial_shows_its_progress_and_last_reported_value(tmp_path):
    study = optuna.create_study(direction="maximize")  # a real in-memory study
    trial = study.ask({"lr": optuna.distributions.FloatDistribution(1e-5, 1e-3, log=True)})
    progress = ProgressAttr(trial, every_s=3600.0)
    progress.on_episode(0, [-21.0])  # the first episode is written at once
    progress.on_episode(1, [-21.0, -19.0])  # then nothing for an hour
    assert study.trials[0].user_attrs["progress"] == {"episode": 1, "ewma": -21.0}
    trial.report(-20.5, step=150004)
    line = running_line(study.trials[0])
    assert line.startswith(f"trial 0 (lr={trial.params['lr']:.3g}): episode 1, reward(ewma) -21.00")
    assert line.endswith("reported -20.50 at 150,004")


def test_status_shows_a_runs_agent_steps_of_its_budget_rate_and_last_evaluation(store, tmp_path):
    """A run with a step budget: ``grid --status`` and ``tune`` say how far it is (agent steps
    of the budget), how fast it goes and its last evaluation, not only its episode count."""
    from envs import CueEnv, bookkeeping_config

    from pongexp.campaign import grid
    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    cfg = bookkeeping_config("steps", episodes=1).replace(
        episodes=0, total_steps=200, eval_every=100, eval_games=1
    )
    queue = grid.open_queue(f"journal:{tmp_path / 'q.journal'}", "steps")
    queue.enqueue_trial({}, user_attrs={"cell": cfg.cell_key, "name": cfg.run_name})
    trial = queue.ask()  # a real queue's running cell
    progress = ProgressAttr(trial, every_s=0.0)  # written at every episode
    runner = Runner(
        cfg,
        RunTracker(cfg, store),
        env=CueEnv(2),
        eval_env=CueEnv(1),
        progress=False,
        callbacks=[progress],
    )
    progress.watch(runner.trainer)
    res = runner.run()
    (cell,) = grid.workqueue.cell_states(queue)
    shown = cell.progress
    assert shown["steps"] == res.steps == 200 and shown["total_steps"] == 200
    # the last evaluation before the last episode's end (the final one, at 200, comes after)
    assert [s for s, _ in res.evals] == [100, 200] and shown["eval"] == (
        100,
        round(res.evals[0][1], 2),
    )
    assert shown["steps_per_s"] > 0
    text, _ = grid.status_table(queue)
    rate, mean = f"{shown['steps_per_s']:,.0f} steps/s", shown["eval"][1]
    assert f"steps 200 of 200  {rate}  eval {mean:+.2f} at 100" in text, text
    line = running_line(queue.trials[0])
    assert f"reward(ewma) {shown['ewma']:+.2f}, steps 200 of 200, {rate}, " in line, line
    assert line.endswith(f", eval {mean:+.2f} at 100"), line


def test_a_resumed_run_shows_its_episodes_before_its_first_new_one(store):
    """``grid --status`` and ``tune`` of a run resumed from a checkpoint: the episodes it
    holds at once, not ``episode 0`` until its first new game ends (minutes on Pong)."""
    from envs import CueEnv, bookkeeping_config

    from pongexp.runner import Runner
    from pongexp.stats import smoothed
    from pongexp.tracking.run import RunTracker

    cfg = bookkeeping_config("resumed", episodes=6)

    def stop_at_the_fourth(i, rewards):
        if i == 3:  # the 4th game ended before its checkpoint: the last holds 3
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Runner(
            cfg,
            RunTracker(cfg, store),
            env=CueEnv(2),
            progress=False,
            callbacks=[Hooks(on_episode=stop_at_the_fourth)],
        ).run()
    study = optuna.create_study()  # a real in-memory study: the resumed cell's new trial
    trial = study.ask()
    progress = ProgressAttr(trial, every_s=3600.0)
    seen, held = [], []

    class Watch(Callbacks):
        def on_resume(self, episodes, rewards):
            held.extend(rewards)
            progress.on_resume(episodes, rewards)

        def on_episode(self, index, rewards):
            seen.append(study.trials[0].user_attrs.get("progress"))
            progress.on_episode(index, rewards)

    res = Runner(
        cfg, RunTracker(cfg, store), env=CueEnv(2), progress=False, callbacks=[Watch()]
    ).run()
    assert res.resumed_from == 3 and len(held) == 3
    assert seen[0] == {"episode": 3, "ewma": round(smoothed(held), 2)}
    assert study.trials[0].user_attrs["progress"]["episode"] == 4  # then the first new game


def test_a_trial_without_a_value_fails_with_the_reason(store, tmp_path, capsys):
    # 60 agent steps: no episode ends, so the trial has no training reward
    study = write_study(tmp_path, "episodes = 0\ntotal_steps = 60\nmax_failures = 2")
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    assert tune(study, 1, 1, storage, store, str(tmp_path / "x.toml")) == 1
    ts = trials_of(storage)
    assert [t.state for t in ts] == [TrialState.FAIL] * 2  # then it gives up (max_failures)
    assert all("no training episode finished" in t.user_attrs["error"] for t in ts)
    _, _, kids = nested_runs(store)
    assert all(r.info.status == "FAILED" for r in kids.values())
    assert all("no training episode" in r.data.tags["pongexp.failure"] for r in kids.values())
    assert not (tmp_path / "x.toml").exists()
    assert "no complete trial" in capsys.readouterr().out


@pytest.mark.parametrize(
    "tune_lines, space, key",
    [
        ("", "gamma = { low = 0.999, high = 0.9 }", "tune.space.gamma"),
        ("", "nonsense = { low = 1, high = 2 }", "tune.space.nonsense"),
        ("", "batch_size = { low = 16.0, high = 64 }", "tune.space.batch_size.low"),
        ("", "gamma = { low = 0.0, high = 0.99, log = true }", "tune.space.gamma.low"),
        ("", "grad_clip = { low = 0.0, high = 1.0, lg = true }", "tune.space.grad_clip.lg"),
        ("", "memory = { choices = ['none'] }", "tune.space.memory"),
        ('objective = "best_reward"', "", "tune.objective"),
        ('objective = "eval_curve"', "", "tune.objective"),  # no eval_every in [run]
        ("seeds_per_trial = 0", "", "tune.seeds_per_trial"),
        ("seeds = [100, 100]", "", "tune.seeds"),
        ("seeds = []", "", "tune.seeds"),
        ("seeds = [-1]", "", "tune.seeds"),
        ("seeds = [100, 101]\nseeds_per_trial = 3", "", "tune.seeds"),
        ('pruner = "sometimes"', "", "tune.pruner"),
        ("trails = 3", "", "tune.trails"),
        ('methods = [["dqn", "gru"]]', "", "tune.methods"),
        ("report_every = 0", "", "tune.report_every"),
        ("enqueue = [{ gamma = 0.9 }]", "", "tune.enqueue[0].gamma"),
        ("enqueue = [{ lr = 0.5 }]", "", "tune.enqueue[0].lr"),  # outside its low..high
    ],
)
def test_bad_tune_table_is_one_line_naming_the_key_before_any_trial(
    tmp_path, tune_lines, space, key
):
    study = write_study(tmp_path, tune_lines, space, header="")
    journal, db = tmp_path / "optuna.journal", tmp_path / "mlflow.db"
    with pytest.raises(ConfigError) as e:
        tune(study, None, 1, f"journal:{journal}", f"sqlite:///{db}", None)
    msg = str(e.value)
    assert msg.startswith(key + ":") and "\n" not in msg, msg
    assert not journal.exists() and not db.exists()  # nothing written anywhere


def test_no_tune_table_is_a_config_error(tmp_path):
    p = tmp_path / "plain.toml"
    p.write_text('[study]\nname = "plain"\n[run]\nepisodes = 1\n')
    with pytest.raises(ConfigError, match=r"^tune: .*no \[tune\] table"):
        parse_tune_table(load_study(p))


@pytest.mark.parametrize("kind", ["local", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_two_workers_share_one_study(kind, tmp_path, monkeypatch):
    # local: journal file + SQLite; postgres: Optuna RDB (heartbeats) + an MLflow server on PG
    monkeypatch.chdir(tmp_path)  # a SQLite store keeps its artifacts under ./mlruns
    study = write_study(tmp_path, 'pruner = "none"')
    with stores(kind, tmp_path) as s:
        assert tune(study, 2, 2, s.storage, s.tracking_uri, None) == 0
        ts = trials_of(s.storage)
        done = [t for t in ts if t.state == TrialState.COMPLETE]
        assert len(done) == 2 and done[0].params != done[1].params  # each samples its own
        assert all(t.user_attrs.get("surplus") for t in ts if t.state != TrialState.COMPLETE)
        _, parent, kids = nested_runs(s.tracking_uri)
        assert sorted(kids) == sorted(t.number for t in done)
        assert parent.info.status == "FINISHED"


def test_stop_after_starts_no_trial_and_the_next_call_runs_them(store, tmp_path, capsys):
    study = write_study(tmp_path, 'pruner = "none"')
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    assert tune(study, 1, 1, storage, store, None, stop_after=0) == 1
    out = capsys.readouterr().out
    assert "--stop-after reached" in out and "0 complete, 0 pruned" in out
    assert trials_of(storage) == []  # none started (none enqueued here)
    assert tune(study, 1, 1, storage, store, None, stop_after=30) == 0
    assert [t.state for t in trials_of(storage)] == [TrialState.COMPLETE]


def test_ctrl_c_before_training_starts_requeues_the_trial_with_its_values(
    store, tmp_path, monkeypatch
):
    # Ctrl-C while a trial builds its trainer (env, replay: seconds of setup) once lost its
    # sampled values; now any interrupt after sampling queues them again
    from pongexp.agent.trainer import Trainer

    study = write_study(tmp_path, 'pruner = "none"')
    storage = f"journal:{tmp_path / 'optuna.journal'}"
    real_init = Trainer.__init__

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "__init__", interrupted)
    assert tune(study, 1, 1, storage, store, None) == 130  # "run the same command again"
    first, again = trials_of(storage)
    assert first.state == TrialState.FAIL and "error" not in first.user_attrs  # not counted
    assert again.state == TrialState.WAITING and again.user_attrs["requeued_from"] == 0
    monkeypatch.setattr(Trainer, "__init__", real_init)
    assert tune(study, 1, 1, storage, store, None) == 0
    done = trials_of(storage)[1]
    assert done.state == TrialState.COMPLETE and done.params == first.params
