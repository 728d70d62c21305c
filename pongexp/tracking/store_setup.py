"""Opening a tracking store: a URI checked and its store reached in seconds, a new SQLite
store created whole, one another client is creating or migrating waited for, and a SQLite
store's writability checked before work whose results would then be lost."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from pongexp.runtime import stop_signals, uninterrupted
from pongexp.tracking.store import (
    TrackingError,
    first_line,
    mlflow_client,
    resolve_uri,
    sqlite_path,
)


def init_store(uri: str | None = None) -> str:
    """Create and migrate the store once (before any worker starts) and check it answers.

    Fails in seconds, with one line, for a URI that cannot work: an in-memory SQLite database
    (everything would vanish at exit), a SQLite path that is not a usable database file, an
    http(s) server that does not answer, a database that refuses connections."""
    uri = resolve_uri(uri)
    if uri.startswith("file:") or "://" not in uri:
        raise TrackingError(
            f"tracking URI {uri!r}: use sqlite:///PATH, postgresql://... or http://"
        )
    existed = False
    if uri.startswith("sqlite:"):
        existed = _check_sqlite(uri)
    try:
        if uri.startswith(("http:", "https:")):
            _ping_server(uri)  # MLflow itself retries an unreachable server for minutes
        elif not uri.startswith("sqlite:"):
            ping_database(uri)  # MLflow itself retries a dead database for many seconds
        if uri.startswith("sqlite:") and not existed:
            _create_sqlite_store(sqlite_path(uri))
        if uri.startswith("sqlite:"):  # another client may be creating or migrating it now
            _wait_while_migrating(sqlite_path(uri))
        mlflow_client(uri).search_experiments(max_results=1)
    except Exception as e:  # noqa: BLE001 - any failure here means "store unusable"
        line = first_line(e)
        # not a schema's state: MLflow's own advice for an older schema, a busy database
        other = ("out-of-date database schema", "database is locked", "unable to open")
        if existed and not any(words in line for words in other):
            raise TrackingError(
                f"tracking store {uri!r} is half-migrated ({line}): a command cut short while "
                "it created or migrated the store leaves it so; restore a copy, or move the "
                "file away and run again (`pongexp import` brings a study's archive back)"
            ) from None
        raise TrackingError(f"tracking store {uri!r} is not reachable: {line}") from None
    return uri


MIN_FREE_BYTES = 128 << 10  # less than this left on its disk: the store is full


def check_writable(uri: str) -> None:
    """Raise TrackingError unless a SQLite store can take writes: its file and folder are
    writable, not on a read-only file system, and its disk has ``MIN_FREE_BYTES`` left.
    Checked before work whose results would then be lost; other stores tell on the write."""
    import shutil

    path = sqlite_path(uri)
    if path is None or not path.is_file():
        return
    if os.statvfs(path.parent).f_flag & os.ST_RDONLY:
        raise TrackingError(f"tracking store {uri!r} cannot be written: a read-only file system")
    for place in (path, path.parent):  # SQLite writes its journal beside the database
        if not os.access(place, os.W_OK):
            raise TrackingError(f"tracking store {uri!r} cannot be written: {str(place)!r}")
    free = shutil.disk_usage(path.parent).free
    if free < MIN_FREE_BYTES:
        raise TrackingError(
            f"tracking store {uri!r} cannot be written: its disk is full ({free >> 10} KiB left)"
        )


CREATING = ".creating-"  # ``.NAME.creating-PID``: a store being created beside NAME


def _create_sqlite_store(path: Path) -> None:
    """Create and migrate a new SQLite store all at once (a copy of the cached template
    where there is one: ``store_template``): into a temporary file beside ``path``, linked
    into place only when complete. Ctrl-C and SIGTERM wait for it; a process
    killed meanwhile leaves no store behind, only its temporary file, removed by the next
    creation. If another process put a store there first, that one is kept."""
    from pongexp.tracking.cell_lock import process_start
    from pongexp.tracking.store_template import create_store

    for stale in path.parent.glob(f".{path.name}{CREATING}*"):
        pid = stale.name.rsplit("-", 1)[1]
        if not (pid.isdigit() and process_start(int(pid))):
            stale.unlink(missing_ok=True)
    tmp = path.with_name(f".{path.name}{CREATING}{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:  # a signal waits for the block (raised in the middle of the migration, it could
        # also land in a garbage collector's callback, where Python drops it)
        with stop_signals(), uninterrupted():
            create_store(
                tmp,
                migrate=lambda p: mlflow_client(f"sqlite:///{p}").search_experiments(max_results=1),
            )
            if path.exists() and path.stat().st_size == 0:  # an empty file holds nothing
                os.replace(tmp, path)
            else:
                with contextlib.suppress(FileExistsError):  # another process's store wins
                    os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _schema_state(path: Path) -> str | None:
    """The SQLite store's schema revision (``alembic_version``), ``"locked"`` while another
    process writes it, None where it has no revision (yet)."""
    import sqlite3

    try:
        with contextlib.closing(
            sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=0.5)
        ) as db:
            row = db.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.OperationalError as e:
        return "locked" if "locked" in str(e) else None
    except sqlite3.Error:
        return None
    return str(row[0]) if row else None


MIGRATION_SETTLE_S = 5.0  # a schema that has not moved this long is not being migrated
MIGRATION_LIMIT_S = 300.0


def _wait_while_migrating(path: Path | None) -> None:
    """Wait while another process (a ``mlflow ui``, a notebook's client) creates or migrates
    the SQLite store at ``path``: until its schema is MLflow's newest, or has stood still for
    ``MIGRATION_SETTLE_S`` unlocked (then opening it says what is wrong), at most
    ``MIGRATION_LIMIT_S``. A store at the newest schema costs one read."""
    import time

    from mlflow.store.db.utils import _get_latest_schema_revision

    if path is None:
        return
    head = _get_latest_schema_revision()
    start = since = time.monotonic()
    last = _schema_state(path)
    while last != head and time.monotonic() - start < MIGRATION_LIMIT_S:
        time.sleep(0.25)
        state, now = _schema_state(path), time.monotonic()
        if state != last:
            last, since = state, now
        elif state != "locked" and now - since >= MIGRATION_SETTLE_S:
            return


def _check_sqlite(uri: str) -> bool:
    """Raise TrackingError unless ``uri`` names a usable SQLite file or a new one in an
    existing folder; whether the file exists (and is not empty), creating nothing."""
    import sqlite3

    path = sqlite_path(uri)
    if path is None:
        raise TrackingError(
            f"tracking URI {uri!r} is an in-memory database: every run and model would be "
            "lost at exit; use sqlite:///PATH"
        )
    if "%" in str(path):  # SQLAlchemy decodes %41 to A: MLflow would open another file
        raise TrackingError(
            f"tracking URI {uri!r}: the path holds '%', which MLflow reads as an escape "
            "(%41 is A) and so opens another file; name a path without '%'"
        )
    if path.is_dir():
        raise TrackingError(f"tracking URI {uri!r}: {str(path)!r} is a folder, not a database")
    if not path.parent.is_dir():
        raise TrackingError(f"tracking URI {uri!r}: folder {str(path.parent)!r} does not exist")
    if not path.is_file() or path.stat().st_size == 0:
        return False
    try:  # MLflow retries an unusable file for about 100 s; sqlite3 says why at once
        con = sqlite3.connect(f"file:{path}?mode=rw", uri=True, timeout=5)
        try:
            con.execute("pragma schema_version").fetchone()
            rows = con.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
        finally:
            con.close()
    except sqlite3.Error as e:
        raise TrackingError(f"tracking URI {uri!r}: not a usable SQLite database: {e}") from None
    tables = sorted(name for (name,) in rows if not name.startswith("sqlite_"))
    # MLflow would migrate any database in place, adding its tables to another application's
    # file; a store holds ``experiments``, and one stamped but cut short, alembic_version alone
    if tables and "experiments" not in tables and tables != ["alembic_version"]:
        shown = ", ".join(tables[:5]) + (", ..." if len(tables) > 5 else "")
        raise TrackingError(
            f"tracking URI {uri!r}: {str(path)!r} is not an MLflow store (it holds the tables "
            f"{shown} of another application); name another file"
        )
    return True


def _ping_server(uri: str, timeout: float = 10.0) -> None:
    """Raise unless an HTTP server answers at ``uri`` within ``timeout`` seconds."""
    import urllib.error
    import urllib.request

    context = None
    if os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").lower() == "true":
        import ssl

        context = ssl.create_default_context()  # unverified, as MLflow's own client then is
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout, context=context):
            pass
    except urllib.error.HTTPError:
        pass  # it answered: MLflow's own calls tell whether it is an MLflow server
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise ConnectionError(f"no answer within {timeout:.0f} s ({reason})") from None


def ping_database(uri: str, timeout: int = 5) -> None:
    """Raise unless the database at ``uri`` takes a connection within ``timeout`` seconds."""
    import sqlalchemy

    engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": timeout})
    try:
        with engine.connect():
            pass
    finally:
        engine.dispose()
