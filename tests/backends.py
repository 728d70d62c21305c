"""Real stores for multi-worker tests: local (journal + SQLite) or PostgreSQL + MLflow server."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

PG = "postgresql://postgres@127.0.0.1:5432"


@dataclass
class Stores:
    storage: str
    tracking_uri: str


def _admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(f"{PG}/test", autocommit=True) as conn:
        conn.execute(sql)


@contextmanager
def database():
    """A PostgreSQL database of its own, dropped afterwards."""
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
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(120):
            try:
                if urllib.request.urlopen(f"{url}/health", timeout=2).status == 200:
                    break
            except OSError:
                pass
            assert proc.poll() is None, "mlflow server exited"
            time.sleep(0.5)
        else:
            raise AssertionError("mlflow server did not start")
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@contextmanager
def stores(kind: str, tmp_path: Path):
    """The stores of one backend kind for a test."""
    if kind == "local":
        journal, db = tmp_path / "optuna.journal", tmp_path / "mlflow.db"
        yield Stores(f"journal:{journal}", f"sqlite:///{db}")
        return
    with database() as optuna_db, database() as mlflow_db:
        with mlflow_server(mlflow_db, tmp_path / "artifacts") as url:
            yield Stores(optuna_db, url)
