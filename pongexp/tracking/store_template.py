"""New SQLite stores as copies of a migrated empty one.

MLflow creates a SQLite store by running every one of its schema migrations (7-12 s on two
cores). The first store created at MLflow's newest schema revision is kept, emptied of its
Default experiment, as a template in the user's cache (``$PONGEXP_CACHE_DIR``, else
``$XDG_CACHE_HOME/pongexp``, else ``~/.cache/pongexp``); a later new store starts as a copy of
it, and MLflow adds the Default experiment (its artifact location under the folder of the
process that opens the store, the time of then) when it first opens the copy, as it does in a
new store. A template that is not whole, not at the newest revision or not empty is not used;
a cache that cannot be written keeps nothing. Either way the store is migrated as before.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
from collections.abc import Callable
from pathlib import Path

# the tables a freshly migrated store fills: its revision, and MLflow's default workspace;
# every other table of a template is empty (the Default experiment is taken out)
FILLED_BY_MIGRATION = frozenset({"alembic_version", "workspaces", "sqlite_sequence"})


def cache_dir() -> Path:
    """The folder of pongexp's cache."""
    if folder := os.environ.get("PONGEXP_CACHE_DIR"):
        return Path(folder)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pongexp"


def _head() -> str:
    from mlflow.store.db.utils import _get_latest_schema_revision

    return str(_get_latest_schema_revision())


def template_path(head: str) -> Path:
    """Where the template of schema revision ``head`` of this MLflow is kept."""
    import mlflow

    return cache_dir() / f"mlflow-{mlflow.__version__}-{head}.db"


def is_template(path: Path, head: str) -> bool:
    """Whether ``path`` is a whole SQLite store at revision ``head`` holding nothing but what
    a migration writes, without its Default experiment."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            if db.execute("PRAGMA quick_check").fetchone() != ("ok",):
                return False
            if db.execute("SELECT version_num FROM alembic_version").fetchall() != [(head,)]:
                return False
            rows = db.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
            tables = [name for (name,) in rows]
            if "experiments" not in tables:
                return False
            for table in tables:
                if table not in FILLED_BY_MIGRATION:
                    if db.execute(f'SELECT 1 FROM "{table}" LIMIT 1').fetchone():
                        return False
    except sqlite3.Error:
        return False
    return True


def create_store(dest: Path, migrate: Callable[[Path], None]) -> None:
    """Write a new, empty store to ``dest``: a copy of the template at MLflow's newest
    revision where the cache holds a usable one, else ``migrate(dest)``, and ``dest`` kept as
    the template (unless the cache cannot be written)."""
    head = _head()
    path = template_path(head)
    if path.is_file() and is_template(path, head):
        try:  # a template is replaced whole (os.replace): the copy is of one or the other
            shutil.copyfile(path, dest)
            return
        except OSError:
            dest.unlink(missing_ok=True)
    migrate(dest)
    _keep(dest, path, head)


def _keep(store: Path, path: Path, head: str) -> None:
    """Keep ``store``, a store just migrated to ``head`` and not yet used, as the template
    ``path``; nothing where the cache cannot be written."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(store, tmp)
        with contextlib.closing(sqlite3.connect(tmp)) as db:
            db.execute("DELETE FROM experiments")  # the Default experiment, made at each open
            db.commit()
        if is_template(tmp, head):
            os.replace(tmp, path)
    except (OSError, sqlite3.Error):
        pass  # no template kept: the next new store is migrated too
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
