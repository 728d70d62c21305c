"""New SQLite stores copied from the cached migrated template: the same store as a migrated
one, a template that is not whole or not empty never used, an unwritable cache harmless."""

from __future__ import annotations

import sqlite3
import time

import mlflow.store.db.utils
import pytest
from mlflow.store.db.utils import _get_latest_schema_revision
from mlflow.tracking import MlflowClient

from pongexp.tracking.store_setup import init_store
from pongexp.tracking.store_template import is_template, template_path


def schema(path) -> list[tuple]:
    with sqlite3.connect(path) as db:
        return db.execute("SELECT type, name, sql FROM sqlite_master ORDER BY name").fetchall()


def refuse_to_migrate(engine) -> None:
    raise AssertionError("migrated, not copied")


def new_store(folder, monkeypatch) -> str:
    """A new store ``folder/mlflow.db`` created from ``folder`` (its working directory)."""
    folder.mkdir()
    monkeypatch.chdir(folder)
    return init_store(f"sqlite:///{folder / 'mlflow.db'}")


@pytest.mark.slow  # three migrations of a new store
def test_a_new_store_from_the_template_is_the_migrated_store(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("PONGEXP_CACHE_DIR", str(cache))
    head = _get_latest_schema_revision()
    template = template_path(head)
    # a cache that cannot be written (a file where its folder would be): migrated, none kept
    cache.write_text("")
    new_store(tmp_path / "a", monkeypatch)
    assert cache.is_file()
    cache.unlink()
    migrated = new_store(tmp_path / "b", monkeypatch)  # migrated, and kept
    assert is_template(template, head)
    began = time.time() * 1000
    with monkeypatch.context() as m:  # copied: not one migration step
        m.setattr(mlflow.store.db.utils, "_upgrade_db", refuse_to_migrate)
        copied = new_store(tmp_path / "c", monkeypatch)
    assert schema(tmp_path / "c" / "mlflow.db") == schema(tmp_path / "b" / "mlflow.db")
    # the Default experiment is the copy's own: its folder's artifact location, made now
    (default,) = MlflowClient(copied, copied).search_experiments()
    assert default.experiment_id == "0" and default.name == "Default"
    assert default.artifact_location == str(tmp_path / "c" / "mlruns" / "0")
    assert default.creation_time >= began
    client = MlflowClient(copied, copied)
    run = client.create_run(client.create_experiment("x")).info.run_id
    client.log_metric(run, "m", 1.0)
    assert client.get_metric_history(run, "m")[0].value == 1.0
    assert MlflowClient(migrated, migrated).search_experiments()[0].name == "Default"
    # a template that holds a run is not used, and the next new store replaces it
    with sqlite3.connect(template) as db:
        db.execute("INSERT INTO experiments (experiment_id, name) VALUES (5, 'planted')")
    assert not is_template(template, head)
    copied = new_store(tmp_path / "d", monkeypatch)
    names = [e.name for e in MlflowClient(copied, copied).search_experiments()]
    assert names == ["Default"] and is_template(template, head)


@pytest.mark.parametrize(
    "damage",
    [b"not a database", b"SQLite format 3\0" + b"\xff" * 4000],
    ids=["garbage", "cut header"],
)
def test_a_template_that_is_not_a_whole_store_is_not_one(tmp_path, damage):
    path = tmp_path / "t.db"
    path.write_bytes(damage)
    assert not is_template(path, _get_latest_schema_revision())


def test_a_template_of_another_revision_is_not_one(tmp_path, empty_store):
    empty_store(tmp_path / "s")
    path = tmp_path / "s" / "mlflow.db"
    with sqlite3.connect(path) as db:
        db.execute("DELETE FROM experiments")
    assert is_template(path, _get_latest_schema_revision())
    assert not is_template(path, "0123456789ab")
