"""A crash-safe work queue of cells on Optuna storage (used by the grid and the tuner).

Each cell is an enqueued Optuna trial whose user attributes hold the cell key and its full
RunConfig as JSON, so a worker needs only the storage URL and the study name. Workers take
trials with ``Study.optimize(n_trials=1)``, which pops a waiting trial atomically, runs the
heartbeat on RDB storages and fails stale trials. Stores:

- ``journal:PATH`` (default ``journal:optuna.journal``): Optuna's journal file, safe for several
  processes on one machine. A worker that died is found by host and pid and its cell re-queued.
- ``postgresql://...`` (or another RDB URL): several machines; heartbeats mark a dead worker's
  trial failed and Optuna's ``RetryHeartbeatStaleTrialCallback`` re-queues it.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

from pongexp.config import is_count, is_real
from pongexp.tracking.cell_lock import process_start

DEFAULT_STORAGE = "journal:optuna.journal"
HEARTBEAT_S = 20
GRACE_S = 60
# the most connections one process holds to a PostgreSQL queue: no pool, so one for its
# requests and one for the heartbeat thread, and none while idle
CONNECTIONS_PER_PROCESS = 2
# user attribute of an enqueued trial holding the params it was enqueued with (Optuna keeps
# them only in a private system attribute)
QUEUED_PARAMS = "queued_params"


class StorageError(RuntimeError):
    """The Optuna storage cannot be used; one line."""


def resolve_storage(url: str | None) -> str:
    """The storage URL: the argument, else $PONGEXP_STORAGE, else the local journal file."""
    return url or os.environ.get("PONGEXP_STORAGE") or DEFAULT_STORAGE


def open_storage(url: str | None = None, read_only: bool = False):
    """An Optuna storage for ``url``; raises StorageError (one line) when it is unusable.

    ``read_only``: only look (``grid --status``): a missing journal file is an error instead
    of being created, and no table is created in a database."""
    import warnings

    import optuna
    from optuna.storages import JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback
    from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    url = resolve_storage(url)
    try:
        if url.startswith("journal:"):
            path = _journal_path(url, read_only)
            lock = RepairingLock(JournalFileSymlinkLock(str(path)), path)
            return JournalStorage(checked_journal(JournalFileBackend)(str(path), lock_obj=lock))
        if "://" not in url:
            raise StorageError(f"storage {url!r}: use journal:PATH or postgresql://...")
        if in_memory_sqlite(url):  # each process would have a queue of its own, lost at exit
            raise StorageError(
                f"storage {url!r} is an in-memory database: the queue and its trials would be "
                "lost at exit, and no worker would see them; use journal:PATH or sqlite:///PATH"
            )
        kwargs: dict = {"skip_table_creation": True} if read_only else {}
        if not url.startswith("sqlite") and not read_only:
            kwargs = dict(
                heartbeat_interval=HEARTBEAT_S,
                grace_period=GRACE_S,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=3),
            )
        engine: dict = {"pool_pre_ping": True}
        if url.startswith("postgresql"):
            # a worker makes a request every few seconds at most: a connection per request
            # (no pool) keeps a fleet far below the server's max_connections
            from sqlalchemy.pool import NullPool

            engine = {"poolclass": NullPool, "connect_args": {"connect_timeout": 10}}
        if read_only:
            _require_schema(url, engine)
        return RDBStorage(url, engine_kwargs=engine, **kwargs)
    except StorageError:
        raise
    except Exception as e:  # noqa: BLE001 - any failure here means "storage unusable"
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StorageError(f"storage {url!r} is not reachable: {first[:200]}") from None


def in_memory_sqlite(url: str) -> bool:
    """Whether ``url`` is an in-memory SQLite database: ``sqlite://``, ``sqlite:///:memory:``
    (with any driver, ``sqlite+pysqlite://``), or ``mode=memory``."""
    scheme, _, rest = url.partition("://")
    if scheme.split("+", 1)[0] != "sqlite":
        return False
    path = rest.removeprefix("/").split("?", 1)[0]
    return path in ("", ":memory:") or "mode=memory" in rest


def _journal_path(url: str, read_only: bool = False) -> Path:
    """The file of a ``journal:PATH`` storage, if it can be one; else StorageError."""
    path = Path(url[len("journal:") :]).expanduser()
    if path.parent and not path.parent.is_dir():
        raise StorageError(f"storage {url!r}: folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise StorageError(f"storage {url!r}: {str(path)!r} is a folder, not a file")
    if path.exists() and not path.is_file():  # /dev/null, /dev/full, a pipe
        raise StorageError(f"storage {url!r}: {str(path)!r} is not a regular file")
    if read_only and not path.is_file():
        raise StorageError(f"storage {url!r}: {str(path)!r} does not exist (nothing queued yet)")
    return path


def check_storage(url: str | None = None) -> None:
    """Raise StorageError unless the storage at ``url`` can be used, creating nothing: a
    journal's file can be one, an existing journal reads, a database answers."""
    url = resolve_storage(url)
    if url.startswith("journal:"):
        if _journal_path(url).is_file():
            open_storage(url, read_only=True)  # reads it: a damaged line is said now
        return
    if "://" not in url:
        raise StorageError(f"storage {url!r}: use journal:PATH or postgresql://...")
    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///") :]).parent.is_dir():
        folder = str(Path(url[len("sqlite:///") :]).parent)
        raise StorageError(f"storage {url!r}: folder {folder!r} does not exist")
    if url.startswith("sqlite"):
        return
    import sqlalchemy as sa

    try:
        eng = sa.create_engine(url, connect_args={"connect_timeout": 10})
        try:
            with eng.connect():
                pass
        finally:
            eng.dispose()
    except Exception as e:  # noqa: BLE001 - any failure here means "storage unusable"
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StorageError(f"storage {url!r} is not reachable: {first[:200]}") from None


class RepairingLock:
    """Optuna's journal lock, which also drops a last record cut short by a crash before the
    holder appends: every committed record ends with a newline and is written under this
    lock, so a last line without one was never committed, and the next record glued onto it
    would make both unreadable (and every record after them, for every reader). The cut
    bytes are kept in ``PATH.cut``."""

    def __init__(self, lock, path: Path):
        self.lock, self.path = lock, path

    def acquire(self) -> bool:
        got = self.lock.acquire()
        drop_cut_record(self.path)
        return got

    def release(self) -> None:
        self.lock.release()


def checked_journal(backend: type) -> type:
    """``backend`` (Optuna's journal file) whose records are checked as they are read: a line
    that is not a JSON record of Optuna's raises StorageError naming its line number, not
    "Expecting value: line 1 column 1" for the whole queue. (A cut last line is dropped by
    ``RepairingLock``; a damaged line before others cannot be: the records after it build on
    the ones before.)"""

    class CheckedJournalFile(backend):
        def read_logs(self, log_number_from: int):
            line = log_number_from + 1  # Optuna yields the records from there, one a line
            try:
                for log in super().read_logs(log_number_from):
                    if not (isinstance(log, dict) and "op_code" in log):
                        raise ValueError("not a record")
                    yield log
                    line += 1
            except ValueError:  # json.JSONDecodeError too
                raise StorageError(
                    f"storage 'journal:{self._file_path}': line {line} is not a record Optuna "
                    "wrote, and no cell of the queue can be read past it; restore a copy of "
                    "the file, or delete that line if nothing but it was damaged"
                ) from None

    return CheckedJournalFile


def drop_cut_record(path: Path) -> int:
    """Cut ``path`` back to its last newline, appending what was cut to ``PATH.cut``; returns
    how many bytes were cut (0 when the file ends with a whole record, or is empty)."""
    import sys

    try:
        f = open(path, "rb+")
    except FileNotFoundError:
        return 0
    with f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return 0
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return 0  # the journal ends with a whole record: one byte read per append
        end = size
        while end > 0:  # back to the last newline, a block at a time
            start = max(0, end - 65536)
            f.seek(start)
            block = f.read(end - start)
            at = block.rfind(b"\n")
            if at >= 0:
                end = start + at + 1
                break
            end = start
        if end == size:
            return 0
        f.seek(end)
        cut = f.read()
        with open(f"{path}.cut", "ab") as kept:
            kept.write(cut + b"\n")
        f.truncate(end)
        f.flush()
        os.fsync(f.fileno())
    print(
        f"storage {str(path)!r}: dropped a last record cut short by a crash ({len(cut)} bytes, "
        f"kept in {str(path)}.cut)",
        file=sys.stderr,
    )
    return len(cut)


def _require_schema(url: str, engine_kwargs: dict) -> None:
    """Raise StorageError unless Optuna has finished creating its tables in the database at
    ``url``. Even with ``skip_table_creation`` an RDBStorage writes to a database whose schema
    is not yet stamped (a version row, the alembic_version table): a reader doing so while
    ``pongexp grid`` created the tables failed the grid on PostgreSQL (a duplicate type)."""
    import sqlalchemy as sa

    if url.startswith("sqlite:///") and not Path(url[len("sqlite:///") :]).is_file():
        raise StorageError(f"storage {url!r}: the file does not exist (nothing queued yet)")
    eng = sa.create_engine(url, **engine_kwargs)
    try:
        with eng.connect() as conn:
            stamped = sa.inspect(conn).has_table("alembic_version") and (
                conn.execute(sa.text("SELECT version_num FROM alembic_version")).first()
            )
    finally:
        eng.dispose()
    if not stamped:
        raise StorageError(f"storage {url!r}: no Optuna tables yet (nothing queued yet)")


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as ``nproc`` counts them)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def worker_threads(workers: int) -> tuple[int, dict[str, str]]:
    """Torch threads per local worker process (cores // workers, at least 1: one each for
    one worker per core) and the environment to start it with, so OpenMP does not
    oversubscribe the cores."""
    threads = max(1, usable_cores() // workers)
    return threads, {**os.environ, "OMP_NUM_THREADS": str(threads)}


def worker_identity() -> dict[str, str]:
    """Host, pid and process start time: enough to tell later whether this worker is alive."""
    pid = os.getpid()
    # written in this order, one attribute at a time: "pid" last, so a reader that sees it
    # also sees the start time it is checked against
    return {"host": socket.gethostname(), "pid_start": process_start(pid), "pid": str(pid)}


def is_alive_here(attrs: dict) -> bool | None:
    """Whether the worker recorded in ``attrs`` is alive; None if it ran on another host."""
    if attrs.get("host") != socket.gethostname() or not attrs.get("pid"):
        return None
    if "pid_start" not in attrs:  # its worker is still writing who it is
        return None
    if not str(attrs["pid"]).isdigit():  # not written by a worker of ours
        return None
    pid = int(attrs["pid"])
    return process_start(pid) != "" and process_start(pid) == attrs.get("pid_start", "")


@dataclass
class CellState:
    """Where one cell stands in the queue."""

    key: str
    name: str
    state: str  # done | running | waiting | failed
    trial: int
    progress: dict = field(default_factory=dict)
    error: str = ""


def cell_states(study) -> list[CellState]:
    """One entry per cell, from its most telling trial (complete > running > waiting > failed)."""
    from optuna.trial import TrialState

    rank = {TrialState.COMPLETE: 3, TrialState.RUNNING: 2, TrialState.WAITING: 1}
    best: dict[str, object] = {}
    for t in study.get_trials(deepcopy=False):
        key = t.user_attrs.get("cell")
        if not isinstance(key, str):  # not a cell (a tuning trial), or not one of ours
            continue
        old = best.get(key)
        if old is None or (rank.get(t.state, 0), t.number) > (rank.get(old.state, 0), old.number):
            best[key] = t
    names = {
        TrialState.COMPLETE: "done",
        TrialState.RUNNING: "running",
        TrialState.WAITING: "waiting",
    }
    out = []
    for key, t in best.items():
        name = t.user_attrs.get("name", key)
        error = t.user_attrs.get("error", "")
        out.append(
            CellState(
                key=str(key),
                name=name if isinstance(name, str) else str(key),
                state=names.get(t.state, "failed"),
                trial=t.number,
                progress=read_progress(t.user_attrs.get("progress")),
                error=error if isinstance(error, str) else repr(error)[:200],
            )
        )
    return sorted(out, key=lambda c: c.name)


def read_progress(raw) -> dict:
    """A trial's ``progress`` attribute as a status view reads it: ``episode``, ``steps`` and
    ``total_steps`` non-negative ints, ``ewma`` and ``steps_per_s`` finite numbers, ``eval`` an
    (agent step, mean reward) pair; each left out when the storage holds something else (any
    writer of the storage can put any JSON there)."""
    if not isinstance(raw, dict):
        return {}
    out: dict = {}
    for key in ("episode", "steps", "total_steps"):
        if is_count(raw.get(key)):
            out[key] = raw[key]
    for key in ("ewma", "steps_per_s"):
        if is_real(raw.get(key)):
            out[key] = float(raw[key])
    pair = raw.get("eval")
    if isinstance(pair, list) and len(pair) == 2 and is_count(pair[0]) and is_real(pair[1]):
        out["eval"] = (pair[0], float(pair[1]))
    return out


def progress_parts(progress: dict) -> list[str]:
    """What a progress attribute (as ``read_progress`` checked it) says beyond its
    episodes and reward: agent steps of the budget, recent steps/s, the last evaluation."""
    parts = []
    if "steps" in progress:
        total = progress.get("total_steps", 0)
        parts.append(f"steps {progress['steps']:,}" + (f" of {total:,}" if total else ""))
    if "steps_per_s" in progress:
        parts.append(f"{progress['steps_per_s']:,.0f} steps/s")
    if "eval" in progress:
        step, mean = progress["eval"]
        parts.append(f"eval {mean:+.2f} at {step:,}")
    return parts


def recover_dead_local(study) -> list[str]:
    """Re-queue the trials whose RUNNING worker died on this host (found by host and pid).

    Each is marked FAIL and a copy is enqueued with the same params (a tuning trial's sampled
    values; ``{}`` for a grid cell) and queue attributes, so no work is lost. Returns the
    recovered cells' keys, or ``trial N`` for trials without a cell (tuning)."""
    from optuna.trial import TrialState

    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    queued = {t.user_attrs.get("requeued_from") for t in waiting}
    recovered = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if is_alive_here(t.user_attrs) is not False:
            continue
        study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
        if t.number not in queued:  # an interrupted worker may have re-queued it already
            params = t.params or t.user_attrs.get(QUEUED_PARAMS, {})
            attrs = {**_queue_attrs(t.user_attrs), "requeued_from": t.number}
            if params:
                attrs[QUEUED_PARAMS] = params
            study.enqueue_trial(params, user_attrs=attrs)
        recovered.append(t.user_attrs.get("cell", f"trial {t.number}"))
    return recovered


def requeued_first(study) -> int:
    """Put a grid's started cells (a worker took them before: dead, interrupted or failed,
    so they resume from their checkpoints) ahead of the cells that never ran, so that
    started runs finish first.

    Optuna hands out waiting trials in number order. When a never-run cell waits ahead of a
    started one, every waiting trial is taken as a worker takes one (``ask``: atomic, so a
    worker elsewhere never gets the same one), ended FAIL and enqueued again: the started
    cells first, then the others, each group in its old order. A worker elsewhere that takes
    cells meanwhile only shortens the list. Grids only: with no trial waiting, ``ask``
    samples a new one. Returns how many cells were queued again (0: the order was right)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    started = {t.user_attrs.get("cell") for t in trials if "pid" in t.user_attrs}  # claimed
    waiting = [t for t in trials if t.state == TrialState.WAITING]
    is_started = [t.user_attrs.get("cell") in started for t in waiting]  # in number order
    if is_started == sorted(is_started, reverse=True):  # no never-run cell before a started one
        return 0
    taken = []
    for _ in waiting:
        trial = study.ask()
        attrs = dict(trial.user_attrs)
        study.tell(trial, state=TrialState.FAIL)
        if "cell" not in attrs:  # nothing was waiting any more (workers elsewhere took them)
            break
        taken.append((trial.number, attrs))
    taken.sort(key=lambda item: item[1]["cell"] not in started)  # stable: started first
    for number, attrs in taken:
        kept = {k: attrs[k] for k in ("requeued_from",) if k in attrs}
        study.enqueue_trial({}, user_attrs={**_queue_attrs(attrs), **kept, "moved_from": number})
    return len(taken)


def _queue_attrs(attrs: dict) -> dict:
    keep = ("cell", "name", "config")
    return {k: attrs[k] for k in keep if k in attrs}


def enqueue_missing(study, cells: list[tuple[str, str, dict]]) -> int:
    """Enqueue each (key, name, config) cell that is neither done, running nor waiting."""
    states = {c.key: c.state for c in cell_states(study)}
    n = 0
    for key, name, config in cells:
        if states.get(key) in ("done", "running", "waiting"):
            continue
        study.enqueue_trial(
            {}, user_attrs={"cell": key, "name": name, "config": json.dumps(config)}
        )
        n += 1
    return n


def record_done(study, cells: list[tuple[str, str, dict, float, str]]) -> int:
    """Record each (key, name, config, value, run_id) cell that finished outside the queue as a
    COMPLETE trial, unless the queue holds it already; returns how many were recorded."""
    import optuna

    states = {c.key: c.state for c in cell_states(study)}
    n = 0
    for key, name, config, value, run_id in cells:
        if states.get(key) in ("done", "running", "waiting"):
            continue
        attrs = {"cell": key, "name": name, "config": json.dumps(config), "run_id": run_id}
        study.add_trial(
            optuna.trial.create_trial(
                state=optuna.trial.TrialState.COMPLETE, value=value, user_attrs=attrs
            )
        )
        n += 1
    return n


def has_waiting(study) -> bool:
    from optuna.trial import TrialState

    return bool(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
