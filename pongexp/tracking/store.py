"""The MLflow boundary: the store (URIs, client, experiment, tags) and a cell's run.

All calls go through an ``MlflowClient`` made for an explicit URI, with explicit run ids:
several runs can be tracked from one process, and nothing sets or reads MLflow's global
tracking URI or "active run". Checkpoints are ``checkpoint``'s, the registry ``registry``'s;
both stand on this module, which imports neither.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import time
import warnings
from pathlib import Path
from typing import Any

from pongexp.config import RunConfig
from pongexp.runtime import stop_signals, uninterrupted
from pongexp.tracking import cell_lock

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
TAG = "pongexp."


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
        finally:
            con.close()
    except sqlite3.Error as e:
        raise TrackingError(f"tracking URI {uri!r}: not a usable SQLite database: {e}") from None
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
    with ``EXPERIMENT_KIND``."""
    key, kind = EXPERIMENT_KIND
    exp = client.get_experiment_by_name(study)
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


def runs_page(client, study: str, uri: str, ui: str) -> str:
    """The address of the study's training runs in the MLflow UI at ``ui``. MLflow 3.18's UI
    picks its GenAI or model-training pages by a ``workflowType`` it keeps in the browser
    (GenAI unless told), not by the experiment's kind tag; the address tells it."""
    exp = experiment_id(client, study, uri)
    return f"{ui.rstrip('/')}/#/experiments/{exp}/runs?workflowType=machine_learning"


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


def cell_tags(cfg: RunConfig) -> dict[str, str]:
    """The tags naming a cell, on its run and on its registered model version."""
    return {
        f"{TAG}study": cfg.study,
        f"{TAG}algorithm": cfg.algorithm,
        f"{TAG}memory": cfg.memory,
        f"{TAG}seed": str(cfg.seed),
        f"{TAG}cell": cfg.cell_key,
    }


def find_run(client, exp_id: str, cell_key: str):
    """The run of ``cell_key`` in the experiment: its FINISHED run if it has one (a cell is
    done once: an archive imported beside an interrupted run of the same cell brings one),
    else its newest; None if it has none."""
    runs = client.search_runs(
        [exp_id],
        filter_string=f"tags.`{TAG}cell` = '{quoted(cell_key)}'",
        max_results=50,
        order_by=["attributes.start_time DESC"],
    )
    finished = [r for r in runs if r.info.status == "FINISHED"]
    return (finished or runs or [None])[0]


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


class RunTracker:
    """One cell's MLflow run: find it, start it (new or resumed), metrics, end it."""

    def __init__(self, cfg: RunConfig, uri: str | None = None, extra_tags: dict | None = None):
        self.cfg = cfg
        self.uri = init_store(uri)
        check_writable(self.uri)
        self.client = mlflow_client(self.uri)
        try:
            self.exp_id = experiment_id(self.client, cfg.study, self.uri)
        except TrackingError:
            raise
        except Exception as e:  # noqa: BLE001 - the store refused to create the experiment
            raise TrackingError(f"tracking store {self.uri!r}: {first_line(e)}") from None
        self.extra_tags = extra_tags or {}
        self.run_id: str = ""
        self.status = "new"
        self.started = False  # whether this process started (or resumed) the run
        self._found = None
        self._last_step: dict[str, int] = {}
        sqlite = sqlite_path(self.uri)
        store = str(sqlite.resolve()) if sqlite is not None else self.uri
        self._lock = cell_lock.lock_path(store, cfg.study, cfg.cell_key)

    def find(self) -> str:
        """Take the cell (``cell_lock``: one process trains it at a time, CellBusy when
        another does) and look for its run, writing nothing. Returns "new", "resume" or
        "finished" (then the cell is let go at once)."""
        what = f"cell {self.cfg.run_name} of study {self.cfg.study!r}"
        cell_lock.acquire(self._lock, what)
        try:
            run = find_run(self.client, self.exp_id, self.cfg.cell_key)
            if run is not None and run.info.status == "RUNNING":
                stale_s = max(cell_lock.STALE_S, 3 * 60 * self.cfg.checkpoint_minutes)
                cell_lock.check_holder(run.data.tags, f"{what} (run {run.info.run_id})", stale_s)
        except BaseException:
            self.release()
            raise
        self._found = run
        if run is None:
            self.run_id, self.status = "", "new"
        else:
            self.run_id = run.info.run_id
            self.status = "finished" if run.info.status == "FINISHED" else "resume"
        if self.status == "finished":
            self.release()
        return self.status

    def release(self) -> None:
        """Let go of the cell (its run has ended, or was never started here)."""
        cell_lock.release(self._lock)

    def _holder_tags(self) -> dict[str, str]:
        return {cell_lock.HOLDER_TAG: cell_lock.holder(), cell_lock.HEARTBEAT_TAG: _now()}

    @store_write
    def start(self) -> None:
        """Mark the found run RUNNING again (clearing how it ended before), or create it with
        the cell's tags and every config field as a param."""
        self.started = True  # from here on the run is this process's to end, however it ends
        if self.status == "resume":
            self.client.update_run(self.run_id, status="RUNNING")
            log_tags(self.client, self.run_id, self._holder_tags())
            for key in (f"{TAG}failure", f"{TAG}stopped"):  # how it ended before
                if key in self._found.data.tags:
                    self.client.delete_tag(self.run_id, key)
            return
        cfg = self.cfg
        tags = {
            **cell_tags(cfg),
            f"{TAG}config_hash": cfg.config_hash,
            "mlflow.runName": cfg.run_name,
            **self._holder_tags(),
            **{k: str(v) for k, v in self.extra_tags.items()},
        }
        commit = _git_commit()
        if commit:
            tags["mlflow.source.git.commit"] = commit
        run = self.client.create_run(self.exp_id, tags=tags, run_name=cfg.run_name)
        self.run_id = run.info.run_id
        from mlflow.entities import Param

        params = [Param(k, v) for k, v in cfg.to_params().items()]
        for i in range(0, len(params), 100):
            self.client.log_batch(self.run_id, params=params[i : i + 100])

    def open(self) -> str:
        """``find`` and, unless the run had finished, ``start``; returns what ``find`` said."""
        if self.find() != "finished":
            self.start()
        return self.status

    # --- metrics -----------------------------------------------------------------------
    def _logged_until(self, key: str) -> int:
        if key not in self._last_step:
            hist = self.client.get_metric_history(self.run_id, key)
            self._last_step[key] = max((m.step for m in hist), default=-1)
        return self._last_step[key]

    @store_write
    def log_records(self, records: list[tuple[str, float, int, int]]) -> None:
        """Log (key, value, step, timestamp_ms) records in batches; a record whose step is not
        past what the run already holds for that key is skipped, so re-logging after a crash
        never duplicates a step."""
        from mlflow.entities import Metric, RunTag

        fresh = [r for r in records if r[2] > self._logged_until(r[0])]
        metrics = [Metric(k, float(v), int(ts), int(s)) for k, v, s, ts in fresh]
        heartbeat = [RunTag(cell_lock.HEARTBEAT_TAG, _now())]  # the holder is alive
        for i in range(0, max(len(metrics), 1), 1000):
            self.client.log_batch(self.run_id, metrics=metrics[i : i + 1000], tags=heartbeat)
        for k, _, s, _ in fresh:
            self._last_step[k] = max(self._last_step.get(k, -1), s)

    @store_write
    def set_tags(self, tags: dict[str, Any]) -> None:
        log_tags(self.client, self.run_id, tags)

    # --- end ---------------------------------------------------------------------------
    @store_write
    def finish(self, totals: dict[str, float]) -> None:
        """Final metrics (logged at step 0), status FINISHED."""
        now = int(time.time() * 1000)
        self.log_records([(k, v, 0, now) for k, v in totals.items()])
        self.client.set_terminated(self.run_id, status="FINISHED")
        self.release()

    @store_write
    def fail(self, reason: str) -> None:
        """End the run FAILED, the reason as tag ``pongexp.failure``."""
        if self.run_id:
            self.set_tags({f"{TAG}failure": reason[:4000]})
            self.client.set_terminated(self.run_id, status="FAILED")
        self.release()

    @store_write
    def stop(self, reason: str) -> None:
        """End the run KILLED (stopped on purpose), the reason as tag ``pongexp.stopped``."""
        if self.run_id:
            self.set_tags({f"{TAG}stopped": reason[:4000]})
            self.client.set_terminated(self.run_id, status="KILLED")
        self.release()


def _now() -> str:
    return f"{time.time():.0f}"
