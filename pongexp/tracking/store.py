"""The MLflow store: URIs, checks, a new SQLite store created whole, writability, the client,
experiments and tags.

All calls go through an ``MlflowClient`` made for an explicit URI, with explicit run ids:
several runs can be tracked from one process, and nothing sets or reads MLflow's global
tracking URI or "active run". A cell's run is ``run``'s, checkpoints ``checkpoint``'s, the
registry ``registry``'s; all stand on this module, which imports none of them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

from pongexp.runtime import stop_signals, uninterrupted
from pongexp.tracking import cell_lock

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
TAG = "pongexp."
METHOD_TAG = f"{TAG}method"  # a cell's method (``config.LABELS``) on its run and model
# a model's test score, which the report writes onto its run (the metrics and the tags) and its
# model version (all four as tags)
TEST_METRICS = ("test_reward_mean", "test_reward_iqm")
TEST_GAMES_TAG, TEST_SEED_TAG = f"{TAG}test_games", f"{TAG}test_seed"


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message is one line."""


def quiet_mlflow() -> None:
    """Keep MLflow, alembic and urllib3 to warnings; no progress bars."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    for name in ("mlflow", "alembic", "urllib3"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # its errors are raised too, and each becomes one line (TrackingError): not also logged
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", module="mlflow")


def resolve_uri(uri: str | None) -> str:
    """The tracking URI to use: the argument, else $MLFLOW_TRACKING_URI, else ./mlflow.db."""
    return uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


def mlflow_client(uri: str | None = None):
    """An MlflowClient on ``uri`` (tracking and registry on the same store)."""
    quiet_mlflow()
    from mlflow.tracking import MlflowClient

    uri = resolve_uri(uri)
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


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
            _ping_database(uri)  # MLflow itself retries a dead database for many seconds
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


def store_write(method):
    """A RunTracker write done whole (``uninterrupted``) whose failure is one TrackingError
    line naming the store, not MLflow's and SQLAlchemy's stacked tracebacks."""
    import functools

    @functools.wraps(method)
    def write(self, *args, **kwargs):
        with uninterrupted():
            try:
                return method(self, *args, **kwargs)
            except (TrackingError, cell_lock.CellBusy):
                raise
            except Exception as e:  # noqa: BLE001 - any failure of a write is the store's
                raise TrackingError(
                    f"tracking store {self.uri!r} cannot be written: {first_line(e)}"
                ) from None

    return write


CREATING = ".creating-"  # ``.NAME.creating-PID``: a store being created beside NAME


def _create_sqlite_store(path: Path) -> None:
    """Create and migrate a new SQLite store all at once: into a temporary file beside
    ``path``, linked into place only when complete. Ctrl-C and SIGTERM wait for it; a process
    killed meanwhile leaves no store behind, only its temporary file, removed by the next
    creation. If another process put a store there first, that one is kept."""
    from pongexp.tracking.cell_lock import process_start

    for stale in path.parent.glob(f".{path.name}{CREATING}*"):
        pid = stale.name.rsplit("-", 1)[1]
        if not (pid.isdigit() and process_start(int(pid))):
            stale.unlink(missing_ok=True)
    tmp = path.with_name(f".{path.name}{CREATING}{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:  # a signal waits for the block (raised in the middle of the migration, it could
        # also land in a garbage collector's callback, where Python drops it)
        with stop_signals(), uninterrupted():
            mlflow_client(f"sqlite:///{tmp}").search_experiments(max_results=1)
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


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///PATH`` URI; None for an in-memory database."""
    if not uri.startswith("sqlite:///"):
        return None
    raw = uri[len("sqlite:///") :].split("?", 1)[0]
    if raw in ("", ":memory:") or "mode=memory" in uri:
        return None
    return Path(raw)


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


def _ping_database(uri: str) -> None:
    import sqlalchemy

    engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": 5})
    try:
        with engine.connect():
            pass
    finally:
        engine.dispose()


def _artifact_root(uri: str, study: str) -> str | None:
    """``mlartifacts/STUDY`` beside a SQLite database; a study name that would leave that
    folder (``..``, a path separator) is refused."""
    path = sqlite_path(uri)
    if path is None:
        return None  # a tracking server chooses (artifact proxying)
    base = (path.resolve().parent / "mlartifacts").resolve()
    root = (base / study).resolve()
    if root.parent != base or study in ("", ".", "..") or "/" in study or "\\" in study:
        raise TrackingError(f"experiment {study!r}: not a plain folder name under mlartifacts/")
    return root.as_uri()


# MLflow 3's experiment kind: a training study is "custom model development" (runs and
# charts), not GenAI. MLflow 3.18's UI follows a workflowType kept in the browser instead
# (``runs_page``), but the tag says what the experiment holds to any client reading it.
EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")


def experiment_id(client, study: str, uri: str) -> str:
    """Id of the experiment named ``study``, created if needed (safe under races) and tagged
    with ``EXPERIMENT_KIND``; a deleted one is a TrackingError saying how to restore it."""
    key, kind = EXPERIMENT_KIND
    exp = _not_deleted(client.get_experiment_by_name(study), study, uri)
    if exp is None:
        try:
            return client.create_experiment(
                study, artifact_location=_artifact_root(uri, study), tags={key: kind}
            )
        except Exception:  # noqa: BLE001 - another worker created it first
            exp = client.get_experiment_by_name(study)
            if exp is None:
                raise
    if exp.tags.get(key) != kind:  # an experiment created before the tag existed
        client.set_experiment_tag(exp.experiment_id, key, kind)
    return exp.experiment_id


def _not_deleted(exp, study: str, uri: str):
    """``exp`` (an experiment or None), unless it was deleted (in the MLflow UI, say): then a
    TrackingError saying how to restore it."""
    if exp is not None and exp.lifecycle_stage == "deleted":
        raise TrackingError(
            f"experiment {study!r} (id {exp.experiment_id}) was deleted in tracking store "
            f"{uri!r}: restore it (MLFLOW_TRACKING_URI={uri} mlflow experiments restore "
            f"--experiment-id {exp.experiment_id}), or give the study another name"
        )
    return exp


def existing_experiment(client, study: str, uri: str) -> str:
    """Id of the experiment named ``study``, which must exist (a viewer creates nothing)."""
    exp = _not_deleted(client.get_experiment_by_name(study), study, uri)
    if exp is None:
        raise TrackingError(f"no study {study!r} in tracking store {uri!r} (nothing trained yet)")
    return exp.experiment_id


def runs_page(experiment: str, ui: str) -> str:
    """The address of the training runs of experiment id ``experiment`` in the MLflow UI at
    ``ui``. MLflow 3.18's UI picks its GenAI or model-training pages by a ``workflowType`` it
    keeps in the browser (GenAI unless told), not by the experiment's kind tag; the address
    tells it."""
    return f"{ui.rstrip('/')}/#/experiments/{experiment}/runs?workflowType=machine_learning"


def _chart(key: str, kind: str = "LINE") -> dict[str, Any]:
    """A chart of metric ``key`` in the MLflow UI's view state: a line by step, or a bar of
    the latest value (``BAR``), over every run shown."""
    chart = {"uuid": f"pongexp-{key}", "type": kind, "metricKey": key, "deleted": False}
    chart |= {"metricSectionId": "pongexp", "isGenerated": False, "runsCountToCompare": 1000}
    if kind == "LINE":
        chart |= {"selectedMetricKeys": [key], "xAxisKey": "step", "useGlobalXaxisKey": False}
        chart |= {"scaleType": "linear", "xAxisScaleType": "linear", "yAxisKey": "metric"}
        chart |= {"lineSmoothness": 0, "useGlobalLineSmoothing": True, "range": {}}
    return chart


# the MLflow UI's view comparing the study's methods, kept as the experiment tag of a view the
# UI's "Share" button makes (``mlflow.sharedViewState.KEY``; its page: ``viewStateShareKey``):
# runs grouped by method (each group one method's seeds, its curves their mean), sorted by the
# test score the report writes, every run shown on the charts (the UI's default: the first 10),
# the charts the curves by agent step and the test score
METHODS_VIEW_KEY = "pongexp-methods"
METHODS_VIEW = {
    "compareRunCharts": [
        _chart("episode_reward_by_step"),
        _chart("eval_reward_mean"),
        _chart(TEST_METRICS[0], "BAR"),
        _chart("episode_length_by_step"),
        _chart("loss"),
    ],
    "compareRunSections": [
        {"uuid": "pongexp", "name": "Methods compared", "display": True, "isReordered": False}
    ],
    "orderByKey": f"metrics.`{TEST_METRICS[0]}`",
    "orderByAsc": False,
    "selectedColumns": [
        *(f"metrics.`{key}`" for key in (*TEST_METRICS, "total_steps")),
        *(f"tags.`{key}`" for key in (METHOD_TAG, f"{TAG}seed", TEST_GAMES_TAG)),
    ],
    "groupBy": {
        "aggregateFunction": "average",
        "groupByKeys": [{"mode": "tag", "groupByData": METHOD_TAG}],
    },
    "runsHiddenMode": "SHOW_ALL",
}


METHODS_VIEW_TAG = f"mlflow.sharedViewState.{METHODS_VIEW_KEY}"


def write_methods_view(client, experiment: str) -> None:
    """Put ``METHODS_VIEW`` onto the training runs' experiment id ``experiment`` where it is
    not there as it is now (training, import and the report write it; the UI only reads)."""
    view = json.dumps(METHODS_VIEW)
    if client.get_experiment(experiment).tags.get(METHODS_VIEW_TAG) != view:
        client.set_experiment_tag(experiment, METHODS_VIEW_TAG, view)


def methods_page(client, experiment: str, ui: str) -> str | None:
    """The address of the methods compared in the MLflow UI at ``ui``: the runs page of
    experiment id ``experiment`` (``runs_page``) in chart mode with ``METHODS_VIEW``; None
    where the experiment holds no view yet (runs written before it, until a report)."""
    if METHODS_VIEW_TAG not in client.get_experiment(experiment).tags:
        return None
    return f"{runs_page(experiment, ui)}&compareRunsMode=CHART&viewStateShareKey={METHODS_VIEW_KEY}"


def report_experiment(study: str) -> str:
    """The experiment of a study's report runs, beside its training runs' so that a report
    never shows up in the runs' table and charts."""
    return f"{study}-report"


def quoted(value: str) -> str:
    """``value`` inside a single-quoted MLflow filter string."""
    return value.replace("\\", "\\\\").replace("'", "\\'")


def first_line(e: BaseException) -> str:
    """The first line of an exception's message (its type's name if it has none), cut short."""
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


def log_tags(client, run_id: str, tags: dict[str, Any]) -> None:
    """Set ``tags`` (values as strings) on run ``run_id`` in one call."""
    from mlflow.entities import RunTag

    client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])
