"""A store survives what a user's machine does to it: a signal while a new store is created,
a journal whose last record was cut by a crash, a store left half-migrated."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from conftest import REPO, ctrl_c_as_from_a_terminal, pongexp_cmd, run_pongexp, signal_state
from mlflow.tracking import MlflowClient

from pongexp.tracking.store import TrackingError
from pongexp.tracking.store_setup import init_store

DEMO = str(REPO / "studies" / "demo.toml")


@pytest.mark.slow  # a signal to a train command while it migrates its store
@pytest.mark.parametrize(
    "sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"]
)
def test_a_signal_while_a_new_store_is_created_leaves_no_half_store(sig, cli_env, tmp_path):
    db = tmp_path / "t.db"
    uri = f"sqlite:///{db}"
    args = [*pongexp_cmd(), "train", "--study", DEMO, "--tracking-uri", uri]
    proc = subprocess.Popen(
        args,
        cwd=tmp_path,
        env={**cli_env, "PONGEXP_CACHE_DIR": str(tmp_path / "cache")},  # no template: migrated
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=ctrl_c_as_from_a_terminal,
    )
    t0 = time.time()
    while not list(tmp_path.glob(".t.db.creating-*")):  # the store is being migrated
        assert proc.poll() is None and time.time() - t0 < 120, proc.stderr.read()
        time.sleep(0.02)
    time.sleep(0.5)  # well inside the migration (several seconds)
    state = signal_state(proc.pid)
    proc.send_signal(sig)
    out = proc.communicate(timeout=120)[1]
    if sig == signal.SIGKILL:  # no store, only the cut creation's file
        assert proc.returncode == -sig and not db.exists()
    else:  # Ctrl-C and SIGTERM waited for the store: it is whole
        assert proc.returncode == 128 + sig, f"{state}; {out[-1000:]}"
    assert init_store(uri) == uri  # whole, or made whole now
    assert [e.name for e in MlflowClient(uri, uri).search_experiments()] == ["Default"]
    assert not list(tmp_path.glob(".t.db.creating-*"))  # a cut creation's file removed


def test_a_half_migrated_store_is_named_so_with_what_to_do(tmp_path):
    db = tmp_path / "half.db"
    with sqlite3.connect(db) as con:  # a schema stamped at a revision MLflow cannot go on from
        con.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)")
        con.execute("INSERT INTO alembic_version VALUES ('0123456789ab')")
    with pytest.raises(TrackingError, match=r"is half-migrated .*move the file away") as e:
        init_store(f"sqlite:///{db}")
    assert "\n" not in str(e.value)
    assert db.stat().st_size > 0  # left as it was, for the user to restore or move


def test_a_journal_whose_last_record_was_cut_keeps_every_record_after_it(tmp_path):
    import optuna

    from pongexp.campaign.storage import open_storage

    journal = tmp_path / "optuna.journal"
    url = f"journal:{journal}"
    optuna.create_study(study_name="q", storage=open_storage(url)).enqueue_trial(
        {"x": 1.0}, user_attrs={"n": 1}
    )
    cut = b'{"op_code":5,"worker_id":"w-1","trial_id":0,"us'  # a crash mid-record
    with open(journal, "ab") as f:
        f.write(cut)
    optuna.load_study(study_name="q", storage=open_storage(url)).enqueue_trial(
        {"x": 2.0}, user_attrs={"n": 2}
    )
    optuna.load_study(study_name="q", storage=open_storage(url)).enqueue_trial(
        {"x": 3.0}, user_attrs={"n": 3}
    )
    again = optuna.load_study(study_name="q", storage=open_storage(url, read_only=True))
    assert [t.user_attrs["n"] for t in again.get_trials()] == [1, 2, 3]
    assert (tmp_path / "optuna.journal.cut").read_bytes() == cut + b"\n"  # kept aside
    assert journal.read_bytes().endswith(b"}\n")


def test_queue_records_of_the_wrong_shape_do_not_break_grid_status(cli_env, tmp_path):
    # any writer of the storage can put any JSON in a trial's attributes
    from pongexp.campaign.grid import open_queue

    journal = tmp_path / "optuna.journal"
    queue = open_queue(f"journal:{journal}", "shapes")
    queue.enqueue_trial({}, user_attrs={"cell": "a", "name": 5, "progress": "nope"})
    queue.enqueue_trial({}, user_attrs={"cell": [1], "name": "list-cell"})
    queue.enqueue_trial({}, user_attrs={"cell": "c", "error": {"x": 1}})
    running = queue.ask()  # takes the first waiting one: cell "a"
    bad = {"episode": "3", "ewma": "x", "steps": -5, "steps_per_s": True, "eval": ["x", 1]}
    running.set_user_attr("progress", bad)
    running.set_user_attr("host", __import__("socket").gethostname())
    running.set_user_attr("pid_start", "1")
    running.set_user_attr("pid", "abc")
    study = tmp_path / "shapes.toml"
    study.write_text('[study]\nname = "shapes"\n[run]\nepisodes = 1\n')
    args = ["grid", str(study), "--status", "--storage", f"journal:{journal}"]
    out = run_pongexp(args, cli_env, tmp_path)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "running  5" not in out.stdout and "running  a " in out.stdout, out.stdout
    assert "steps" not in out.stdout and "eval" not in out.stdout, out.stdout


def _store_on(disk) -> str:
    """A new store on ``disk``, made by another process (one that holds it open here keeps
    the disk from being remounted read-only)."""
    uri = f"sqlite:///{disk.path / 'mlflow.db'}"
    code = f"from pongexp.tracking.store_setup import init_store; init_store({uri!r})"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    return uri


@pytest.mark.slow  # three commands: one makes the store, then train and report on it
def test_a_read_only_store_is_one_line_before_train_or_report_work(small_disk, cli_env, tmp_path):
    # train once printed five stacked tracebacks; report failed only after its games
    uri = _store_on(small_disk)
    small_disk.remount(ro=True)
    try:
        for args in (["train", "--study", DEMO], ["report", DEMO, "--games", "1"]):
            out = run_pongexp([*args, "--tracking-uri", uri], cli_env, tmp_path, timeout=120)
            lines = out.stderr.strip().splitlines()
            assert out.returncode == 2 and len(lines) == 1, out.stderr[-2000:]
            assert "cannot be written: a read-only file system" in lines[0]
    finally:
        small_disk.remount(ro=False)


def test_a_store_write_that_fails_mid_run_is_one_line(small_disk):
    from envs import bookkeeping_config

    from pongexp.tracking.run import RunTracker

    uri = _store_on(small_disk)
    tracker = RunTracker(bookkeeping_config("rw", 1), uri)
    tracker.open()
    small_disk.fill()  # the disk fills up while the run trains
    with pytest.raises(TrackingError, match=r"cannot be written: .*full") as e:
        tracker.set_tags({"pongexp.note": "x" * 8000})
    assert "\n" not in str(e.value)
    (small_disk.path / "filler").unlink()
    tracker.stop("test")


def test_a_gif_name_without_gif_is_one_line_before_any_game(cli_env, tmp_path):
    gif = str(tmp_path / "movie.txt")
    out = run_pongexp(["evaluate", "models:/none/1", "--gif", gif], cli_env, tmp_path, 120)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "must end in .gif" in lines[0], out.stderr


def test_a_gif_onto_a_full_disk_is_one_line_and_no_partial_file(small_disk):
    import numpy as np

    from pongexp.agent.movie import Movie
    from pongexp.config import ConfigError
    from pongexp.report.games import save_gif

    small_disk.fill()
    movie = Movie(step_ms=1000 / 15)
    for i in range(60):
        noise = np.random.default_rng(i).integers(0, 255, (210, 160, 3), np.uint8)
        movie.add(noise, noise[:80, :64, 0])
    gif = small_disk.path / "movie.gif"
    with pytest.raises(ConfigError, match=r"cannot be written: No space left") as e:
        save_gif(movie, str(gif))
    assert "\n" not in str(e.value) and not gif.exists()
