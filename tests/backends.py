"""Real stores for multi-worker tests: local (journal + SQLite) or PostgreSQL + MLflow server."""

from __future__ import annotations

import functools
import os
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

# the PostgreSQL server of the scale-out tests: a role that may create databases
PG = os.environ.get("PONGEXP_TEST_PG", "postgresql://postgres@127.0.0.1:5432").rstrip("/")
# how long an mlflow server may take to answer /health: 15-30 s on a quiet 2-core machine,
# over 60 s while the other test worker trains
SERVER_START_S = 240
# the settings the README gives an mlflow server on PostgreSQL, and the most connections it
# then holds: a pool of 1 + 2 for each of its two stores (tracking, registry), no job runner
SERVER_POOL = {
    "MLFLOW_SQLALCHEMYSTORE_POOL_SIZE": "1",
    "MLFLOW_SQLALCHEMYSTORE_MAX_OVERFLOW": "2",
    "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
}
SERVER_CONNECTIONS = 6


@dataclass
class Stores:
    storage: str
    tracking_uri: str
    databases: tuple[str, ...] = ()  # PostgreSQL: the Optuna and MLflow databases' names


def _admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(f"{PG}/postgres", autocommit=True, connect_timeout=10) as conn:
        conn.execute(sql)


@functools.cache
def postgres_unreachable() -> str:
    """Why the PostgreSQL server at ``PG`` cannot be used ("" when it can)."""
    try:
        _admin("SELECT 1")
    except Exception as e:  # noqa: BLE001 - any failure means "not usable"
        return (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
    return ""


@contextmanager
def database():
    """A PostgreSQL database of its own, dropped afterwards; a test that needs one is marked
    ``postgres`` (conftest leaves it out where no server runs, outside CI)."""
    if why := postgres_unreachable():
        pytest.fail(f"needs PostgreSQL at {PG} ($PONGEXP_TEST_PG): {why}", pytrace=False)
    name = f"pongexp_{uuid.uuid4().hex[:10]}"
    _admin(f'CREATE DATABASE "{name}"')
    try:
        yield f"{PG}/{name}"
    finally:
        _admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def mlflow_server(backend_uri: str, artifacts: Path):
    """``mlflow server`` on a free loopback port, backed by ``backend_uri``, serving artifacts."""
    port = free_port()
    log = open(artifacts.parent / f"mlflow-server-{port}.log", "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--backend-store-uri",
            backend_uri,
            "--artifacts-destination",
            str(artifacts),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, **SERVER_POOL},
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for_server(url, proc, Path(log.name))
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def wait_for_server(url: str, proc: subprocess.Popen, log: Path) -> None:
    """Return once ``url``/health answers; fail naming the server and its log's tail when it
    exits or does not answer within ``SERVER_START_S``."""
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        try:
            if urllib.request.urlopen(f"{url}/health", timeout=5).status == 200:
                return
        except OSError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    state = f"exited ({proc.returncode})" if proc.poll() is not None else "gave no answer"
    tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
    raise AssertionError(
        f"mlflow server at {url} {state} within {SERVER_START_S} s; {log} ends:\n{tail}"
    )


@contextmanager
def stores(kind: str, tmp_path: Path):
    """The stores of one backend kind for a test."""
    if kind == "local":
        journal, db = tmp_path / "optuna.journal", tmp_path / "mlflow.db"
        yield Stores(f"journal:{journal}", f"sqlite:///{db}")
        return
    with database() as optuna_db, database() as mlflow_db:
        with mlflow_server(mlflow_db, tmp_path / "artifacts") as url:
            names = tuple(db.rsplit("/", 1)[1] for db in (optuna_db, mlflow_db))
            yield Stores(optuna_db, url, names)


def connections(databases: tuple[str, ...]) -> dict[str, int]:
    """How many server connections each database has now (``pg_stat_activity``)."""
    import psycopg

    with psycopg.connect(f"{PG}/postgres", autocommit=True, connect_timeout=10) as conn:
        rows = conn.execute(
            "SELECT datname, count(*) FROM pg_stat_activity WHERE datname = ANY(%s) "
            "GROUP BY datname",
            (list(databases),),
        ).fetchall()
    return {name: 0 for name in databases} | dict(rows)
