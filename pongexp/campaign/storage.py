"""The Optuna storage behind the work queue: opened, checked, and a journal file repaired.

Stores:

- ``journal:PATH`` (default ``journal:optuna.journal``): Optuna's journal file, safe for several
  processes on one machine. A last record cut short by a crash is dropped before the next
  append; a damaged line is one error naming its line number.
- ``postgresql://...`` (or another RDB URL): several machines; heartbeats mark a dead worker's
  trial failed and Optuna's ``RetryHeartbeatStaleTrialCallback`` re-queues it.
"""

from __future__ import annotations

import os
from pathlib import Path

from pongexp.campaign.liveness import GRACE_S, HEARTBEAT_S
from pongexp.tracking.store import first_line, sqlite_path

DEFAULT_STORAGE = "journal:optuna.journal"
# the most connections one process holds to a PostgreSQL queue: no pool, so one for its
# requests and one for the heartbeat thread, and none while idle
CONNECTIONS_PER_PROCESS = 2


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
        raise StorageError(f"storage {url!r} is not reachable: {first_line(e)}") from None


def in_memory_sqlite(url: str) -> bool:
    """Whether ``url`` is an in-memory SQLite database (``sqlite://``, ``sqlite:///:memory:``,
    ``mode=memory``; with any driver, ``sqlite+pysqlite://``): one with no file to it."""
    scheme, _, rest = url.partition("://")
    if scheme.split("+", 1)[0] != "sqlite":
        return False
    return sqlite_path(f"sqlite:///{rest.removeprefix('/')}") is None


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
    path = sqlite_path(url)
    if path is not None and not path.parent.is_dir():
        raise StorageError(f"storage {url!r}: folder {str(path.parent)!r} does not exist")
    if url.startswith("sqlite"):
        return
    from pongexp.tracking.store_setup import ping_database

    try:
        ping_database(url, timeout=10)
    except Exception as e:  # noqa: BLE001 - any failure here means "storage unusable"
        raise StorageError(f"storage {url!r} is not reachable: {first_line(e)}") from None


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

    path = sqlite_path(url)  # open_storage refused an in-memory one
    if path is not None and not path.is_file():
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
