"""Bad input that skipped work or misattributed it (a lost queue, a silent restart, an adopted
half-import, a setting ignored), and input that reached the store before it was known good.

The table of docs/bad-input.md names the test of each case."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import run_pongexp as run
from mlflow.tracking import MlflowClient
from test_bad_input import hand_made_model, one_line_error

from pongexp.agent.callbacks import Hooks
from pongexp.archive.export import export_study
from pongexp.archive.import_runs import import_archive
from pongexp.archive.read import ArchiveError

STUDY = "runs"
# the tests of the module's archive run on one worker, which builds it once (--dist loadgroup)
ON_THE_ARCHIVE_WORKER = pytest.mark.xdist_group("bad-input-runs-archive")


def _cue_train(cfg, uri: str, **kw):
    from envs import CueEnv

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    return Runner(cfg, RunTracker(cfg, uri), env=CueEnv(2), progress=False, **kw).run()


def _cue_cfg(seed: int = 0, episodes: int = 2, register_model: bool = False):
    from dataclasses import replace

    from envs import bookkeeping_config

    return replace(bookkeeping_config(STUDY, episodes), seed=seed, register_model=register_model)


def new_store(folder: Path) -> str:
    """The URI of a store in ``folder``, not yet created."""
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


@pytest.fixture(scope="module")
def archive(tmp_path_factory, empty_store) -> Path:
    """An archive of two finished runs (seeds 0 and 1) of study ``runs`` on CueEnv, each
    with its registered model."""
    root = tmp_path_factory.mktemp("source")
    uri = empty_store(root / "store")
    for seed in (0, 1):
        assert _cue_train(_cue_cfg(seed, register_model=True), uri).status == "finished"
    assert export_study(STUDY, root / "archive", uri, progress=lambda s: None) == 2
    return root / "archive"


def _runs_of(uri: str) -> list:
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name(STUDY)
    return [] if exp is None else client.search_runs([exp.experiment_id], run_view_type=3)


# --- import: the whole archive checked before anything is written ----------------------------
@ON_THE_ARCHIVE_WORKER
@pytest.mark.parametrize(
    "value", ["NaN", "Infinity", "-Infinity", "1" + "0" * 400], ids=["nan", "inf", "-inf", "big"]
)
def test_a_metric_no_float_holds_is_refused_before_the_store_is_written(value, archive, tmp_path):
    # once: NaN and Infinity imported (every report of the study failed or printed a 309-digit
    # step count), and an int beyond a float's range a traceback with the first run written
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    last = sorted((bad / "runs").iterdir())[-1]
    metrics = json.loads((last / "metrics.json").read_text())
    key = sorted(metrics)[0]
    text = json.dumps(metrics).replace(
        json.dumps(metrics[key][0]), f"[{metrics[key][0][0]}, {metrics[key][0][1]}, {value}]", 1
    )
    (last / "metrics.json").write_text(text)
    uri = new_store(tmp_path / "b")
    with pytest.raises(ArchiveError, match="is not a finite number") as refused:
        import_archive(bad, uri, progress=lambda s: None)
    assert "\n" not in str(refused.value) and last.name in str(refused.value)
    assert not (tmp_path / "b" / "mlflow.db").exists()  # checked before the store is opened


# --- import: a killed import leaves no run that train adopts ---------------------------------
KILLED_AT_METRICS = """
import os, signal, sys
from mlflow.tracking import MlflowClient
log_batch = MlflowClient.log_batch
def at_metrics(self, run_id, metrics=(), *args, **kwargs):
    if metrics:  # the first run's metrics: the run exists, half written
        os.kill(os.getpid(), signal.{sig})
    return log_batch(self, run_id, metrics, *args, **kwargs)
MlflowClient.log_batch = at_metrics
from pongexp.cli import app
sys.argv = ["pongexp", "import", sys.argv[1], "--tracking-uri", sys.argv[2]]
app()
"""


def _import_signalled(sig: str, archive: Path, uri: str) -> subprocess.CompletedProcess:
    """``pongexp import ARCHIVE`` in a child process that gets ``sig`` while it writes the
    metrics of the archive's first run."""
    code = KILLED_AT_METRICS.format(sig=sig)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", code, str(archive), uri],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


@pytest.mark.slow
@ON_THE_ARCHIVE_WORKER
def test_a_run_half_imported_by_a_killed_import_is_not_adopted_by_train(
    archive, tmp_path, empty_store
):
    # once: train found the RUNNING half-import and trained from episode 0 inside it
    uri = empty_store(tmp_path / "b")
    out = _import_signalled("SIGKILL", archive, uri)
    assert out.returncode == -signal.SIGKILL, out.stderr[-2000:]
    (half,) = _runs_of(uri)
    assert half.info.status == "RUNNING"
    res = _cue_train(_cue_cfg(0), uri)
    assert res.status == "finished" and res.run_id != half.info.run_id
    client = MlflowClient(uri, uri)
    assert client.get_run(half.info.run_id).data.params == half.data.params  # left as it was
    imported, skipped = import_archive(archive, uri, progress=lambda s: None)
    assert (imported, skipped) == (1, 1)  # seed 0 trained here meanwhile, seed 1 imported
    runs = _runs_of(uri)
    assert client.get_run(half.info.run_id).info.lifecycle_stage == "deleted"
    assert sorted(r.info.status for r in runs if r.info.lifecycle_stage == "active") == [
        "FINISHED",
        "FINISHED",
    ]


@pytest.mark.slow
@ON_THE_ARCHIVE_WORKER
def test_sigterm_during_import_is_one_line_and_the_next_import_redoes_it(archive, tmp_path):
    # once: SIGTERM ended the import without a word and left a RUNNING half-imported run
    uri = new_store(tmp_path / "b")
    out = _import_signalled("SIGTERM", archive, uri)
    assert out.returncode == 128 + signal.SIGTERM, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "interrupted: the runs imported so far are kept"
    ), out.stderr[-2000:]
    assert [r.info.status for r in _runs_of(uri) if r.info.lifecycle_stage == "active"] == []
    assert import_archive(archive, uri, progress=lambda s: None) == (2, 0)


# --- resume: a run whose checkpoints are gone does not restart inside itself ------------------
def _killed_run(uri: str, episodes_done: int = 2):
    """A run of 4 episodes that Ctrl-C stopped after ``episodes_done`` (each checkpointed):
    (config, client, run id, its checkpoints folder)."""
    cfg = _cue_cfg(episodes=4)

    def interrupt(i, rewards):
        if i == episodes_done:  # this episode ends, interrupted before its checkpoint
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _cue_train(cfg, uri, callbacks=[Hooks(on_episode=interrupt)])
    client = MlflowClient(uri, uri)
    (run,) = _runs_of(uri)
    assert run.info.status == "KILLED"
    folder = Path(run.info.artifact_uri.removeprefix("file://")) / "checkpoints"
    return cfg, client, run.info.run_id, folder


def test_a_killed_run_whose_checkpoints_were_deleted_is_refused_not_restarted(store):
    # once: it trained again from episode 0 inside the same run, beside its logged episodes
    from pongexp.tracking.checkpoint import CheckpointError

    cfg, client, run_id, folder = _killed_run(store)
    logged = sorted(m.step for m in client.get_metric_history(run_id, "episode_reward"))
    assert logged == [0, 1] and (folder / "latest.json").exists()
    shutil.rmtree(folder)
    with pytest.raises(CheckpointError, match=f"run {run_id} logged 2 episode") as err:
        _cue_train(cfg, store)
    assert "\n" not in str(err.value) and "mlflow runs delete" in str(err.value)
    assert client.get_run(run_id).info.status == "KILLED"
    assert sorted(m.step for m in client.get_metric_history(run_id, "episode_reward")) == logged


# --- a queue that would be lost ---------------------------------------------------------------
@pytest.mark.parametrize("storage", ["sqlite://", "sqlite:///:memory:"])
@pytest.mark.parametrize("command", ["grid", "tune"])
def test_an_in_memory_optuna_storage_is_refused(command, storage, cli_env, tmp_path):
    # once: grid queued its cells where no worker saw them and said "run the command again"
    # for ever; tune tuned into a storage lost at exit
    study = tmp_path / "mem.toml"
    study.write_text(
        '[study]\nname = "mem"\n[run]\nepisodes = 1\n[grid]\nseed = [0]\n'
        "[tune]\ntrials = 1\n[tune.space]\nlr = { low = 1e-5, high = 1e-3 }\n"
    )
    out = run([command, str(study), "--storage", storage], cli_env, tmp_path, timeout=120)
    one_line_error(out, "is an in-memory database")
    assert not (tmp_path / "mlartifacts").exists()  # refused before any training


# --- a setting silently dropped ---------------------------------------------------------------
def test_a_study_in_the_grid_table_is_refused(cli_env, tmp_path):
    # once: every cell ran in the file's [study] name, the [grid] study axis ignored
    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "s"\n[grid]\nstudy = ["other"]\nseed = [0]\n')
    out = run(["grid", str(study), "--storage", f"journal:{tmp_path / 'q.log'}"], cli_env, tmp_path)
    one_line_error(out, "grid.study: a run's study is the file's [study] name")
    assert not (tmp_path / "q.log").exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--memory", "none", "--set", "memory=lstm"], "--set memory: also given as --memory"),
        (["--seed", "1", "--set", "seed=2"], "--set seed: also given as --seed"),
        (["--set", "lr=0.001", "--set", "lr=0.002"], "--set lr: given twice"),
    ],
    ids=["memory", "seed", "set-twice"],
)
def test_a_field_given_twice_on_the_command_line_is_refused(args, needle, cli_env, tmp_path):
    # once: train --memory none --set memory=lstm trained memory none without a word
    demo = str(Path(__file__).resolve().parents[1] / "studies" / "demo.toml")
    out = run(["train", "--study", demo, "-q", *args], cli_env, tmp_path)
    one_line_error(out, needle)
    assert not (tmp_path / "mlartifacts").exists()


# --- values that pass their checks but crash ALE or torch once the run is created ------------
@pytest.mark.parametrize(
    "setting, needle",
    [
        ("max_episode_frames=2147483648", "max_episode_frames: 2147483648 is out of range"),
        ("noop_max=2147483648", "noop_max: 2147483648 is out of range"),
        ("noop_max=27000", "noop_max: 27000 no-ops of 4 frames fill an episode"),
        ("torch_threads=9223372036854775808", "torch_threads: 9223372036854775808 is out of"),
    ],
    ids=["frames", "noops", "noops-fill-the-episode", "threads"],
)
def test_a_value_beyond_what_ale_or_torch_takes_is_one_line_before_any_work(
    setting, needle, cli_env, tmp_path
):
    # once: a traceback from ALE or torch after the store, experiment and run were created
    demo = str(Path(__file__).resolve().parents[1] / "studies" / "demo.toml")
    out = run(["train", "--study", demo, "-q", "--set", setting], cli_env, tmp_path)
    one_line_error(out, needle)
    assert not (tmp_path / "mlartifacts").exists()


@pytest.mark.parametrize(
    ("meta", "needle"),
    [
        ({"max_episode_frames": 2**31}, "max_episode_frames: 2147483648 is out of range"),
        ({"game": "nosuchgame"}, "game: 'nosuchgame' is not an ALE game"),
    ],
)
def test_a_model_whose_env_settings_no_env_takes_is_one_line_before_any_game(
    cli_env, tmp_path, meta, needle
):
    # once: imported fine, then evaluate and report crashed in ALE; the line names the model
    folder = hand_made_model(tmp_path / "model", meta={"study": "other", "game": "pong", **meta})
    out = run(["evaluate", str(folder), "--games", "1"], cli_env, tmp_path, timeout=120)
    one_line_error(out, f"cannot load model {str(folder)!r}: policy.json meta {needle}")


# --- a checkpoint with the right pointer and checksum, and the wrong content ------------------
def _net_key_removed(data):
    del data["net"][next(iter(data["net"]))]


def _replay_reshaped(data):
    import torch

    data["replay"]["frames"] = torch.zeros(3, 5, dtype=torch.uint8)


CONTENTS = {
    "a string counter": (lambda d: d["counters"].update(steps="10"), "counters.steps '10'"),
    "replay of the wrong shape": (_replay_reshaped, "does not fit this run: replay frames"),
    "a net without a key": (_net_key_removed, "does not fit this run: .*Missing key"),
    "string rewards": (lambda d: d.update(rewards=["a", "b"]), "rewards holds a value"),
    "a bad metric record": (lambda d: d.update(pending=[["loss", "x", 0, 0]]), "pending holds"),
}


@pytest.mark.parametrize("case", list(CONTENTS))
def test_a_checkpoint_of_the_wrong_content_is_one_line_and_the_run_stays_killed(case, store):
    # once: a traceback from the trainer, and the run flipped from KILLED to FAILED
    import hashlib

    import torch

    from pongexp.tracking.checkpoint import CheckpointError

    cfg, client, run_id, folder = _killed_run(store)
    pointer = json.loads((folder / "latest.json").read_text())
    ckpt = folder / pointer["file"]
    data = torch.load(ckpt, weights_only=True)
    spoil, needle = CONTENTS[case]
    spoil(data)
    torch.save(data, ckpt)
    pointer["sha256"] = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    (folder / "latest.json").write_text(json.dumps(pointer))
    logged = sorted(m.step for m in client.get_metric_history(run_id, "episode_reward"))
    with pytest.raises(CheckpointError, match=needle) as err:
        _cue_train(cfg, store)
    assert "\n" not in str(err.value)
    assert client.get_run(run_id).info.status == "KILLED"
    assert sorted(m.step for m in client.get_metric_history(run_id, "episode_reward")) == logged


# --- import onto a store that cannot take it --------------------------------------------------
def _store_copy_on(disk, empty_store, tmp_path) -> str:
    """A new store on ``disk``, copied there (a store this process opened would keep the disk
    from being remounted read-only)."""
    template = empty_store(tmp_path / "template")
    shutil.copyfile(template.removeprefix("sqlite:///"), disk.path / "mlflow.db")
    return f"sqlite:///{disk.path / 'mlflow.db'}"


def _files_under(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


@pytest.mark.slow
@ON_THE_ARCHIVE_WORKER
def test_import_onto_a_read_only_store_is_one_line(archive, small_disk, empty_store, tmp_path):
    # once: MLflow's traceback, 390 lines
    uri = _store_copy_on(small_disk, empty_store, tmp_path)
    before = _files_under(small_disk.path)
    small_disk.remount(ro=True)
    try:
        out = run(["import", str(archive), "--tracking-uri", uri], dict(os.environ), tmp_path)
    finally:
        small_disk.remount(ro=False)
    one_line_error(out, "cannot be written: a read-only file system")
    assert _files_under(small_disk.path) == before


@pytest.mark.slow
@ON_THE_ARCHIVE_WORKER
def test_import_onto_a_full_disk_is_one_line_and_leaves_no_half_run(
    archive, small_disk, empty_store, tmp_path
):
    # once: MLflow's traceback (554 lines), a RUNNING half-imported run, a truncated weights.pt
    uri = _store_copy_on(small_disk, empty_store, tmp_path)
    small_disk.fill(leave=320 << 10)  # room for the database's rows, not for a model's weights
    out = run(["import", str(archive), "--tracking-uri", uri], dict(os.environ), tmp_path)
    line = one_line_error(out, "cannot be written")
    assert "No space left on device; 0 of 2 run(s) were imported" in line, line
    client = MlflowClient(uri, uri)
    assert [r for r in _runs_of(uri) if r.info.lifecycle_stage == "active"] == []
    assert not [f for f in _files_under(small_disk.path) if f.endswith("weights.pt")]
    (small_disk.path / "filler").unlink()
    assert import_archive(archive, uri, progress=lambda s: None) == (2, 0)
    for run_ in _runs_of(uri):
        if run_.info.lifecycle_stage == "active":
            assert run_.info.status == "FINISHED" and "pongexp.importing" not in run_.data.tags
    assert len(client.search_model_versions("name = 'pong-dqn-none'")) == 2
