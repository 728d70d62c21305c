"""A store survives what a user's machine does to it: a signal while a new store is created,
a journal whose last record was cut by a crash, a store left half-migrated."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time

import pytest
from conftest import REPO, pongexp_cmd
from mlflow.tracking import MlflowClient

from pongexp.tracking import TrackingError, init_store

DEMO = str(REPO / "studies" / "demo.toml")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_while_a_new_store_is_created_leaves_no_half_store(sig, cli_env, tmp_path):
    db = tmp_path / "t.db"
    uri = f"sqlite:///{db}"
    args = [*pongexp_cmd(), "train", "--study", DEMO, "--tracking-uri", uri]
    proc = subprocess.Popen(args, cwd=tmp_path, env=cli_env, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not list(tmp_path.glob(".t.db.creating-*")):  # the store is being migrated
        assert proc.poll() is None and time.time() - t0 < 120, proc.stderr.read()
        time.sleep(0.02)
    time.sleep(0.5)  # well inside the migration (several seconds)
    proc.send_signal(sig)
    proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert not db.exists()  # all or nothing: no store, rather than half of one
    assert init_store(uri) == uri  # the next command creates it whole
    assert MlflowClient(uri, uri).search_experiments()
    assert not list(tmp_path.glob(".t.db.creating-*"))  # the cut creation's file is gone


def test_a_half_migrated_store_is_named_so_with_what_to_do(tmp_path):
    db = tmp_path / "half.db"
    with sqlite3.connect(db) as con:  # a schema stamped at a revision MLflow cannot go on from
        con.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)")
        con.execute("INSERT INTO alembic_version VALUES ('0123456789ab')")
    with pytest.raises(TrackingError, match=r"is half-migrated .*move the file away") as e:
        init_store(f"sqlite:///{db}")
    assert "\n" not in str(e.value)
    assert db.stat().st_size > 0  # left as it was, for the user to restore or move
