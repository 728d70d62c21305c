"""Real stores for multi-worker tests: local (journal + SQLite) or PostgreSQL + MLflow server."""

from __future__ import annotations

import atexit
import functools
import os
import socket
import subprocess
import sys
import time
import urllib.parse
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
# the settings the README gives an mlflow server on PostgreSQL (with `--workers 1`), no job runner
SERVER_POOL = {
    "MLFLOW_SQLALCHEMYSTORE_POOL_SIZE": "1",
    "MLFLOW_SQLALCHEMYSTORE_MAX_OVERFLOW": "2",
    "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
}
# the most connections such a server then holds, for its two stores (tracking, registry): the
# `mlflow server` process keeps the one pooled connection each store opened when it created
# them, before it started uvicorn; the one uvicorn worker a pool of 1 + 2 for each store
STORES = 2
SERVER_CONNECTIONS = STORES * 1 + STORES * (1 + 2)


@dataclass
class Stores:
    storage: str
    tracking_uri: str
    server_pid: int = 0  # PostgreSQL: the process of the mlflow server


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
def database(template: str | None = None):
    """A PostgreSQL database of its own (a copy of ``template``'s, else empty), dropped
    afterwards; a test that needs one is marked ``postgres`` (conftest leaves it out where no
    server runs, outside CI)."""
    if why := postgres_unreachable():
        pytest.fail(f"needs PostgreSQL at {PG} ($PONGEXP_TEST_PG): {why}", pytrace=False)
    name = f"pongexp_{uuid.uuid4().hex[:10]}"
    _admin(f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else ""))
    try:
        yield f"{PG}/{name}"
    finally:
        _admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@functools.cache
def mlflow_schema() -> str:
    """A database holding MLflow's migrated schema and nothing else, made once per test
    process (dropped at its exit): an mlflow server on a copy of it starts without running
    MLflow's migrations again (about 6 s each on 2 busy cores)."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    name = f"pongexp_schema_{uuid.uuid4().hex[:10]}"
    _admin(f'CREATE DATABASE "{name}"')
    atexit.register(_admin, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    # the default experiment's artifact root as `mlflow server --artifacts-destination` has it
    store = SqlAlchemyStore(f"{PG}/{name}", "mlflow-artifacts:/")
    store.engine.dispose()  # a template must have no connection when it is copied
    return name


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    pid: int  # the `mlflow server` process; its uvicorn worker is a child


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
        yield Server(url, proc.pid)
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
    with database() as optuna_db, database(mlflow_schema()) as mlflow_db:
        with mlflow_server(mlflow_db, tmp_path / "artifacts") as server:
            yield Stores(optuna_db, server.url, server.pid)


def held_connections(root_pid: int) -> dict[str, int]:
    """How many connections to the PostgreSQL server at ``PG`` each process of ``root_pid``'s
    tree holds now, keyed by its pid and command line (those holding none left out), read from
    /proc on their side: a connection they have closed is not counted, though pg_stat_activity
    lists its backend until that has exited. A bound is checked on the sum; the keys say which
    process went over it."""
    port = urllib.parse.urlsplit(PG).port or 5432
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            # the command name, in parentheses, may hold spaces: fields after the last ")"
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue  # exited meanwhile
        children.setdefault(ppid, []).append(int(stat.parent.name))
    tree, todo = [], [root_pid]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo += children.get(pid, [])
    established = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            # remote address "HEX:PORT", state 01 = ESTABLISHED, then the socket's inode
            if int(f[2].rsplit(":", 1)[1], 16) == port and f[3] == "01":
                established.add(f[9])
    held: dict[str, int] = {}
    seen: set[str] = set()  # a socket two processes share (inherited) counts once
    for pid in tree:
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        sockets = set()
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            inode = target[8:-1]
            if target.startswith("socket:[") and inode in established and inode not in seen:
                sockets.add(inode)
        seen |= sockets
        if sockets:
            held[f"{pid} {command.strip()[:80]}"] = len(sockets)
    return held


def total(held: dict[str, int]) -> int:
    """The connections of a ``held_connections`` reading, all processes together."""
    return sum(held.values())
