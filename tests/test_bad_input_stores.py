"""Bad input to the stores, paths and messages: each refusal is one line and a non-zero exit,
given before anything is created or written, and nothing recorded is lost.

The section "Stores, paths and messages" of docs/bad-input.md names the test of each case."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from conftest import REPO
from conftest import run_pongexp as run
from test_bad_input import _train, interrupted_run, one_line_error, tree  # noqa: F401

DEMO = str(REPO / "studies" / "demo.toml")


def grid_file(folder: Path, name: str = "real", seeds: str = "0, 1") -> Path:
    study = folder / f"{name}.toml"
    study.write_text(f'[study]\nname = "{name}"\n[grid]\nseed = [{seeds}]\n')
    return study


# --- a damaged queue ----------------------------------------------------------------------------
def test_a_damaged_journal_line_before_others_is_named_with_what_to_do(cli_env, tmp_path):
    from pongexp.campaign.grid import open_queue

    journal = tmp_path / "q.journal"
    queue = open_queue(f"journal:{journal}", "real")
    for cell in ("a", "b"):
        queue.enqueue_trial({}, user_attrs={"cell": cell, "name": cell})
    lines = journal.read_bytes().splitlines(keepends=True)
    for bad in (b"garbage\n", b"[1, 2]\n"):  # not JSON; JSON but not a record
        damaged = b"".join([lines[0], bad, *lines[1:]])
        journal.write_bytes(damaged)
        args = ["grid", str(grid_file(tmp_path)), "--status", "--storage", f"journal:{journal}"]
        line = one_line_error(run(args, cli_env, tmp_path), "line 2 is not a record")
        assert "restore a copy" in line and "not reachable" not in line
        assert journal.read_bytes() == damaged  # left as it was


# --- deeply nested JSON -------------------------------------------------------------------------
DEEP = "[" * 5000  # 5 KB: under every size limit, over Python's recursion limit


def test_deeply_nested_json_is_one_line_at_evaluate_and_import(cli_env, tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "policy.json").write_text(DEEP)
    (model / "MLmodel").write_text("flavors:\n  pongexp:\n    format: pongexp-policy\n")
    out = run(["evaluate", str(model), "--games", "1"], cli_env, tmp_path)
    one_line_error(out, "policy.json is nested too deeply")
    archive = tmp_path / "archive"
    archive.mkdir()
    (archive / "manifest.json").write_text(DEEP)
    before = tree(tmp_path)
    out = run(["import", str(archive)], cli_env, tmp_path)
    one_line_error(out, "manifest.json is nested too deeply")
    assert tree(tmp_path) == before


def test_deeply_nested_checkpoint_pointer_is_one_line_and_the_run_is_kept(
    interrupted_run,  # noqa: F811 - the fixture of test_bad_input
):
    from pongexp.tracking.checkpoint import CheckpointError

    cfg, c, run_id, folder = interrupted_run
    for deep in (DEEP, '{"a": ' * 40 + "1" + "}" * 40):  # past the parser, past the limit
        (folder / "latest.json").write_text(deep)
        with pytest.raises(CheckpointError, match="nested too deeply") as err:
            _train(cfg, c.tracking_uri)
        assert "\n" not in str(err.value)
        assert c.get_run(run_id).info.status == "FAILED"  # left as it was, not restarted
        assert (folder / "latest.json").read_text() == deep


# --- stores ---------------------------------------------------------------------------------------
def test_a_database_of_another_application_is_refused_untouched(cli_env, tmp_path):
    import sqlite3

    for name, tables in [("notes.db", ["notes"]), ("optuna.db", ["alembic_version", "studies"])]:
        db = tmp_path / name
        with sqlite3.connect(db) as con:  # another application's file (Optuna's uses alembic too)
            for table in tables:
                con.execute(f"CREATE TABLE {table} (id INTEGER, text TEXT)")
                con.execute(f"INSERT INTO {table} VALUES (1, 'keep me')")
        con.close()
        before = db.read_bytes()
        args = ["train", "--study", DEMO, "-q", "--tracking-uri", f"sqlite:///{db}"]
        line = one_line_error(run(args, cli_env, tmp_path), "is not an MLflow store")
        assert tables[-1] in line
        assert db.read_bytes() == before


def test_a_command_that_cannot_reach_a_store_creates_nothing(cli_env, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in cli_env.items() if k != "PONGEXP_STORAGE"}  # the default journal
    study = str(grid_file(tmp_path))
    out = run(["grid", study, "--tracking-uri", "http://127.0.0.1:1"], env, work)
    one_line_error(out, "not reachable")
    storage = "postgresql://nobody@127.0.0.1:1/x"
    out = run(["grid", study, "--storage", storage, "--tracking-uri", "sqlite:///m.db"], env, work)
    one_line_error(out, "not reachable")
    out = run(
        ["evaluate", "dbfs:/x", "--games", "1", "--tracking-uri", "sqlite:///o.db"], env, work
    )
    one_line_error(out, "give models:/NAME/VERSION")
    assert tree(work) == set()  # no optuna.journal, m.db, o.db or ./mlflow.db


# --- workers --------------------------------------------------------------------------------------
SMALL_RUN = "[run]\nepisodes = 1\nreplay_size = 5000\nlearning_starts = 100\nnum_envs = 1\n"


@pytest.mark.slow
def test_grid_workers_are_bounded_and_capped_at_the_cells_waiting(cli_env, tmp_path):
    study = grid_file(tmp_path)
    study.write_text(study.read_text() + SMALL_RUN)
    storage = f"journal:{tmp_path / 'q.journal'}"
    # --stop-after 0: the workers start and take no cell
    args = ["grid", str(study), "--workers", "6", "--storage", storage, "--stop-after", "0"]
    out = run(args, cli_env, tmp_path)
    assert "Traceback" not in out.stderr, out.stderr[-2000:]
    started = r"starting 2 worker\(s\) of \d+ torch thread\(s\) "
    started += r"\(2 cell\(s\) waiting; 6 asked for\)"
    assert re.search(started, out.stdout), out.stdout
    assert out.stdout.count(": ran 0 cell(s); --stop-after reached") == 2, out.stdout
    out = run(
        ["grid", str(study), "--workers", "65", "--storage", storage, "--stop-after", "0"],
        cli_env,
        tmp_path,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "'--workers': Input should be less than or equal to 64" in out.stderr


# --- study files ----------------------------------------------------------------------------------
def test_a_study_file_with_a_byte_order_mark_is_read(tmp_path):
    from pongexp.config import load_study

    study = grid_file(tmp_path, seeds="3, 4")
    study.write_bytes(b"\xef\xbb\xbf" + study.read_bytes())  # as a Windows editor saves it
    spec = load_study(study)
    assert spec.name == "real" and [c.seed for c in spec.cells()] == [3, 4]


# --- messages -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args, where, said",
    [
        (
            ["import", "a"],
            "pongexp.archive.import_runs.import_archive",
            "runs imported so far are kept",
        ),
        (["export", "s", "a"], "pongexp.archive.export.export_study", "to finish the archive"),
        (["report", "s"], "pongexp.report.build.build", "to write the report"),
    ],
)
def test_an_interrupt_of_a_command_without_checkpoints_says_what_it_leaves(
    args, where, said, monkeypatch, tmp_path
):
    import importlib

    from typer.testing import CliRunner

    from pongexp.cli import app

    def ctrl_c(*_, **__):
        raise KeyboardInterrupt

    module, name = where.rsplit(".", 1)
    monkeypatch.setattr(importlib.import_module(module), name, ctrl_c)  # Ctrl-C mid-command
    monkeypatch.chdir(tmp_path)
    out = CliRunner().invoke(app, [*args, "--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}"])
    lines = out.stderr.strip().splitlines()
    assert out.exit_code == 130 and len(lines) == 1, out.stderr
    assert lines[0].startswith("interrupted: ") and said in lines[0], lines[0]
    assert "checkpoint" not in lines[0]


# --- archives -------------------------------------------------------------------------------------
def test_export_into_an_archive_with_a_symlink_is_refused_before_writing(cli_env, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "dqn-none-s0-abc").mkdir(parents=True)
    (elsewhere / "dqn-none-s0-abc" / "keep.txt").write_text("mine")
    archive = tmp_path / "archive"
    archive.mkdir()
    (archive / "runs").symlink_to(elsewhere)
    before = tree(tmp_path)
    out = run(["export", "demo", str(archive)], cli_env, tmp_path)
    one_line_error(out, "'runs' is a symlink (refused)")
    assert tree(tmp_path) == before


def _caught_sigterm(pid: int) -> bool:
    import signal

    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


def test_export_removes_staging_folders_a_killed_export_left_and_sigterm_is_one_line(
    store, cli_env, tmp_path
):
    import os
    import signal
    import subprocess
    import time

    from conftest import pongexp_cmd
    from envs import bookkeeping_config

    cfg = bookkeeping_config("kept", 1)
    _train(cfg, store)  # a finished run to export
    runs = tmp_path / "archive" / "runs"
    runs.mkdir(parents=True)
    dead = 2**22 + 1  # above the largest pid Linux gives
    left = [
        runs / ".dqn-none-s0-abc.q1w2e3r4",  # an earlier export's staging form
        runs / f".dqn-none-s0-abc.staging-{dead}-a1b2c3d4",  # its process is gone
    ]
    live = runs / f".other-run.staging-{os.getpid()}-zz99yy88"  # an export still writing
    for folder in [*left, live]:
        folder.mkdir()
        (folder / "run.json").write_text("{}")
    out = run(["export", "kept", str(tmp_path / "archive")], cli_env, tmp_path)
    assert out.returncode == 0, out.stderr
    names = {p.name for p in runs.iterdir()}
    assert live.name in names and not any(p.name in names for p in left), names
    assert len(names) == 2  # the live one and the run exported
    # SIGTERM once the export is under way: one line, no staging folder of its own left
    proc = subprocess.Popen(
        [*pongexp_cmd(), "export", "kept", str(tmp_path / "archive")],
        env=cli_env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    while proc.poll() is None and not _caught_sigterm(proc.pid):
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == [
        "interrupted: run the command again to finish the archive"
    ], err
    assert {p.name for p in runs.iterdir()} == names


@pytest.mark.slow
def test_a_study_experiment_deleted_in_the_ui_is_named_with_what_to_do(
    store, cli_env, tmp_path, empty_store
):
    from envs import bookkeeping_config
    from mlflow.tracking import MlflowClient

    _train(bookkeeping_config("kept", 1), store)
    archive = tmp_path / "archive"
    assert run(["export", "kept", str(archive)], cli_env, tmp_path).returncode == 0
    other = empty_store(tmp_path / "other")  # a store where the study was deleted in the UI
    client = MlflowClient(other, other)
    client.delete_experiment(client.create_experiment("kept"))
    study = tmp_path / "kept.toml"
    study.write_text('[study]\nname = "kept"\n' + SMALL_RUN)
    env = {**cli_env, "MLFLOW_TRACKING_URI": other}
    journal = tmp_path / "q.journal"
    for args in (
        ["import", str(archive)],
        ["train", "--study", str(study), "-q"],
        ["grid", str(study), "--storage", f"journal:{journal}"],
    ):
        line = one_line_error(run(args, env, tmp_path), "experiment 'kept' (id ")
        assert "was deleted" in line and "mlflow experiments restore" in line
        assert "another name" in line
    assert not journal.exists()
    assert client.search_runs([client.get_experiment_by_name("kept").experiment_id]) == []


# --- viewing --------------------------------------------------------------------------------------
def test_ui_checks_its_port_and_study_before_anything_and_writes_nothing(store, cli_env, tmp_path):
    import socket

    from backends import free_port
    from mlflow.tracking import MlflowClient

    client = MlflowClient(store, store)
    client.create_experiment("kept")
    before = [e.name for e in client.search_experiments()]
    port = free_port()
    with socket.socket() as busy:  # another server on the port
        busy.bind(("127.0.0.1", port))
        busy.listen()
        out = run(["ui", "--study", "kept", "--port", str(port)], cli_env, tmp_path, timeout=60)
    one_line_error(out, f"--port {port}: 127.0.0.1:{port} is in use")
    assert out.stdout == ""  # no page printed that the other server would answer
    out = run(["ui", "--study", "typo", "--port", str(port)], cli_env, tmp_path, timeout=60)
    one_line_error(out, "no study 'typo' in tracking store")
    assert [e.name for e in client.search_experiments()] == before  # no empty 'typo'
    missing = tmp_path / "none.db"
    args = ["ui", "--study", "kept", "--port", str(port), "--tracking-uri", f"sqlite:///{missing}"]
    one_line_error(run(args, cli_env, tmp_path, timeout=60), "does not exist")
    assert not missing.exists()


def test_a_sqlite_path_with_a_percent_escape_is_refused_and_leaves_nothing(cli_env, tmp_path):
    for folder in ("p%41", "pA"):  # the folder named, and the one MLflow would read
        (tmp_path / folder).mkdir()
    before = tree(tmp_path)
    args = ["train", "--study", DEMO, "-q", "--tracking-uri", "sqlite:///p%41/m.db"]
    line = one_line_error(run(args, cli_env, tmp_path), "the path holds '%'")
    assert "not reachable" not in line
    assert tree(tmp_path) == before  # no store, no temporary store, in either folder


# --- a full disk ----------------------------------------------------------------------------------
def _report(gif_bytes: int):
    import pandas as pd

    from pongexp.report.build import Report
    from pongexp.report.games import ShownGame

    tables = [k for k, v in Report.__annotations__.items() if v == "pd.DataFrame"]
    return Report(
        study="s",
        games=1,
        models=[],
        notes=[],
        figures={f"fig_{n}.png": b"png" for n in ("actions", "runs", "test_hist", "training")},
        gifs={"a.gif": ShownGame("DQN", 0, "1", 21, 0, b"\0" * gif_bytes, "eval/a.gif")},
        **{k: pd.DataFrame() for k in tables},
    )


def test_a_report_onto_a_full_disk_is_one_line_and_leaves_the_folder_as_it_was(small_disk):
    from pongexp.report.files import write
    from pongexp.report.models import ReportError

    old = small_disk.path / "old"
    write(_report(1000), old)  # a report written before
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    assert "report.html" in before
    for out in (old, small_disk.path / "new" / "deeper"):
        with pytest.raises(ReportError, match="cannot be written: No space left on device") as e:
            write(_report(32 << 20), out)  # more than the disk holds
        assert "\n" not in str(e.value)
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before
    assert sorted(p.name for p in small_disk.path.iterdir()) == ["old"]  # no staging, no new/


# --- a store another client creates -------------------------------------------------------------
# another MLflow client (a `mlflow ui`, a notebook's MlflowClient) creating a new store, each of
# its ~150 schema steps a tenth of a second slower: a migration of 15 s or more
SLOW_MIGRATION = """
import sys, time
import alembic.operations as ops
invoke = ops.Operations.invoke
def slow(self, op):
    time.sleep(0.1)
    return invoke(self, op)
ops.Operations.invoke = slow
from mlflow.tracking import MlflowClient
MlflowClient(sys.argv[1]).search_experiments()
"""


@pytest.mark.slow
def test_a_store_another_client_is_migrating_is_waited_for(tmp_path):
    """The other client's migration is under way when the command opens the store: it waits
    for the newest schema instead of migrating beside it (which left the store half-made)."""
    import subprocess
    import sys
    import time

    from mlflow.tracking import MlflowClient

    from pongexp.tracking.store_setup import init_store

    path = tmp_path / "mlflow.db"
    uri = f"sqlite:///{path}"
    other = subprocess.Popen([sys.executable, "-c", SLOW_MIGRATION, uri], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (path.exists() and path.stat().st_size) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert other.poll() is None, "the other client finished before the test began"
        assert init_store(uri) == uri  # no "not reachable", no "half-migrated"
        assert MlflowClient(uri).search_experiments()  # the store answers, whole
    finally:
        _, err = other.communicate(timeout=300)
    assert other.returncode == 0, err.decode()[-2000:]
