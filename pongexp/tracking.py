"""MLflow glue: find-or-create a run by cell key, batched metrics, checkpoints, registry.

All calls go through ``MlflowClient`` with explicit run ids, so several runs can be tracked
from one process and nothing depends on mlflow's global "active run".
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

from pongexp.config import RunConfig

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
CKPT_DIR = "checkpoints"
TAG = "pongexp."

log = logging.getLogger(__name__)


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message is one line."""


def _quiet() -> None:
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    for name in ("mlflow", "alembic", "urllib3"):
        logging.getLogger(name).setLevel(logging.WARNING)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module="mlflow")


def resolve_uri(uri: str | None) -> str:
    """The tracking URI to use: the argument, else $MLFLOW_TRACKING_URI, else ./mlflow.db."""
    return uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


def client(uri: str | None = None):
    """An MlflowClient on ``uri`` (tracking and registry on the same store)."""
    _quiet()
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
    if uri.startswith("sqlite:"):
        _check_sqlite(uri)
    try:
        if uri.startswith(("http:", "https:")):
            _ping_server(uri)  # MLflow itself retries an unreachable server for minutes
        elif not uri.startswith("sqlite:"):
            _ping_database(uri)  # MLflow itself retries a dead database for many seconds
        client(uri).search_experiments(max_results=1)
    except Exception as e:  # noqa: BLE001 - any failure here means "store unusable"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise TrackingError(f"tracking store {uri!r} is not reachable: {first[:200]}") from None
    return uri


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///PATH`` URI; None for an in-memory database."""
    if not uri.startswith("sqlite:///"):
        return None
    raw = uri[len("sqlite:///") :].split("?", 1)[0]
    if raw in ("", ":memory:") or "mode=memory" in uri:
        return None
    return Path(raw)


def _check_sqlite(uri: str) -> None:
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
    try:  # MLflow retries an unusable file for about 100 s; sqlite3 says why at once
        con = sqlite3.connect(str(path), timeout=5)
        try:
            con.execute("pragma schema_version").fetchone()
        finally:
            con.close()
    except sqlite3.Error as e:
        raise TrackingError(f"tracking URI {uri!r}: not a usable SQLite database: {e}") from None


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


def experiment_id(c, study: str, uri: str) -> str:
    """Id of the experiment named ``study``, created if needed (safe under races)."""
    exp = c.get_experiment_by_name(study)
    if exp is not None:
        return exp.experiment_id
    try:
        return c.create_experiment(study, artifact_location=_artifact_root(uri, study))
    except Exception:  # noqa: BLE001 - another worker created it first
        exp = c.get_experiment_by_name(study)
        if exp is None:
            raise
        return exp.experiment_id


def find_run(c, exp_id: str, cell_key: str):
    """The newest run of ``cell_key`` in the experiment, or None."""
    runs = c.search_runs(
        [exp_id],
        filter_string=f"tags.`{TAG}cell` = '{cell_key}'",
        max_results=5,
        order_by=["attributes.start_time DESC"],
    )
    return runs[0] if runs else None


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
    """One cell's MLflow run: open (new or resumed), metrics, checkpoints, finish."""

    def __init__(self, cfg: RunConfig, uri: str | None = None, extra_tags: dict | None = None):
        self.cfg = cfg
        self.uri = init_store(uri)
        self.c = client(self.uri)
        self.exp_id = experiment_id(self.c, cfg.study, self.uri)
        self.extra_tags = extra_tags or {}
        self.run_id: str = ""
        self.status = "new"
        self._last_step: dict[str, int] = {}
        self._resume_checkpoint: dict | None = None  # read by open() for load_checkpoint()

    def open(self) -> str:
        """Find or create the cell's run. Returns "new", "resume" or "finished"."""
        run = find_run(self.c, self.exp_id, self.cfg.cell_key)
        if run is not None and run.info.status == "FINISHED":
            self.run_id, self.status = run.info.run_id, "finished"
            return self.status
        if run is not None:
            self.run_id, self.status = run.info.run_id, "resume"
            # read and check the checkpoint before touching the run: a bad pointer or a store
            # error leaves the run as it was
            self._resume_checkpoint = self._read_checkpoint() or {}
            self.c.update_run(self.run_id, status="RUNNING")
            for key in (f"{TAG}failure", f"{TAG}stopped"):  # how it ended before
                if key in run.data.tags:
                    self.c.delete_tag(self.run_id, key)
            return self.status
        cfg = self.cfg
        tags = {
            f"{TAG}study": cfg.study,
            f"{TAG}algorithm": cfg.algorithm,
            f"{TAG}memory": cfg.memory,
            f"{TAG}seed": str(cfg.seed),
            f"{TAG}cell": cfg.cell_key,
            f"{TAG}config_hash": cfg.config_hash,
            "mlflow.runName": cfg.run_name,
            **{k: str(v) for k, v in self.extra_tags.items()},
        }
        commit = _git_commit()
        if commit:
            tags["mlflow.source.git.commit"] = commit
        run = self.c.create_run(self.exp_id, tags=tags, run_name=cfg.run_name)
        self.run_id = run.info.run_id
        from mlflow.entities import Param

        params = [Param(k, v) for k, v in cfg.to_params().items()]
        for i in range(0, len(params), 100):
            self.c.log_batch(self.run_id, params=params[i : i + 100])
        self.status = "new"
        return self.status

    # --- metrics -----------------------------------------------------------------------
    def _logged_until(self, key: str) -> int:
        if key not in self._last_step:
            hist = self.c.get_metric_history(self.run_id, key)
            self._last_step[key] = max((m.step for m in hist), default=-1)
        return self._last_step[key]

    def log_records(self, records: list[tuple[str, float, int, int]]) -> None:
        """Log (key, value, step, timestamp_ms) records in batches; a record whose step is not
        past what the run already holds for that key is skipped, so re-logging after a crash
        never duplicates a step."""
        from mlflow.entities import Metric

        fresh = [r for r in records if r[2] > self._logged_until(r[0])]
        metrics = [Metric(k, float(v), int(ts), int(s)) for k, v, s, ts in fresh]
        for i in range(0, len(metrics), 1000):
            self.c.log_batch(self.run_id, metrics=metrics[i : i + 1000])
        for k, _, s, _ in fresh:
            self._last_step[k] = max(self._last_step.get(k, -1), s)

    def set_tags(self, tags: dict[str, Any]) -> None:
        from mlflow.entities import RunTag

        self.c.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    # --- checkpoints -------------------------------------------------------------------
    def save_checkpoint(self, payload: dict, episodes: int) -> None:
        """Write ``payload`` atomically as ``checkpoints/ckpt-EPISODES.pt`` of the run, then
        point ``checkpoints/latest.json`` at it. A kill during the copy leaves the pointer on
        the previous complete checkpoint."""
        import torch

        from pongexp.checkpoint import checkpoint_name

        name = checkpoint_name(episodes)
        try:
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / name
                torch.save(payload, path.with_suffix(".part"))
                os.replace(path.with_suffix(".part"), path)
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
                self.c.log_artifact(self.run_id, str(path), CKPT_DIR)
                pointer = Path(tmp) / "latest.json"
                pointer.write_text(
                    json.dumps({"file": name, "sha256": digest, "episodes": episodes})
                )
                self.c.log_artifact(self.run_id, str(pointer), CKPT_DIR)
        except (OSError, RuntimeError) as e:  # disk full, store gone: the old pointer holds
            why = getattr(e, "strerror", None) or (str(e).strip().splitlines() or [""])[0]
            raise TrackingError(
                f"cannot write checkpoint {name} of run {self.run_id}: {why[:200]}; the run "
                "keeps its previous checkpoint (free space, then run the command again)"
            ) from None
        self._prune_checkpoints(keep=name)

    def _prune_checkpoints(self, keep: str) -> None:
        """Delete older checkpoint files where the artifact store allows it."""
        try:
            from mlflow.artifacts import get_artifact_repository  # type: ignore[attr-defined]
        except ImportError:
            from mlflow.store.artifact.artifact_repository_registry import (
                get_artifact_repository,
            )
        try:
            root = self.c.get_run(self.run_id).info.artifact_uri
            repo = get_artifact_repository(root)
            for f in repo.list_artifacts(CKPT_DIR):
                base = f.path.rsplit("/", 1)[-1]
                if base.startswith("ckpt-") and base != keep:
                    repo.delete_artifacts(f.path)
        except Exception as e:  # noqa: BLE001 - pruning is best effort
            log.debug("could not prune checkpoints: %s", e)

    def load_checkpoint(self) -> dict | None:
        """The run's latest checkpoint, or None if the run has none (no ``latest.json``).

        Raises CheckpointError (one line) for a damaged or foreign pointer or checkpoint, and
        TrackingError when the store cannot be read: a resume never silently starts over.
        Only ``checkpoints/ckpt-N.pt`` files of the run itself are ever read."""
        if self._resume_checkpoint is not None:  # read (and checked) by open()
            ck, self._resume_checkpoint = self._resume_checkpoint, None
            return ck or None
        return self._read_checkpoint()

    def _store_error(self, what: str, e: Exception) -> TrackingError:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        return TrackingError(
            f"cannot read {what} of run {self.run_id}: {first}; the run and its checkpoints "
            "are left as they were (run the command again once the store answers)"
        )

    def _read_checkpoint(self) -> dict | None:
        from pongexp.checkpoint import (
            POINTER,
            CheckpointError,
            check_training_state,
            parse_pointer,
            read_checkpoint,
        )

        try:
            held = {f.path.rsplit("/", 1)[-1] for f in self.c.list_artifacts(self.run_id, CKPT_DIR)}
        except Exception as e:  # noqa: BLE001 - the store did not answer
            raise self._store_error(f"{CKPT_DIR}/", e) from None
        if POINTER not in held:
            return None  # never checkpointed: the run starts from episode 0
        with tempfile.TemporaryDirectory() as tmp:
            try:
                pointer = self.c.download_artifacts(self.run_id, f"{CKPT_DIR}/{POINTER}", tmp)
            except Exception as e:  # noqa: BLE001
                raise self._store_error(f"{CKPT_DIR}/{POINTER}", e) from None
            meta = parse_pointer(pointer, f"{CKPT_DIR}")
            name = meta["file"]
            if name not in held:
                raise CheckpointError(
                    f"{CKPT_DIR}/{POINTER} names {name!r}, which run {self.run_id} does not hold"
                )
            try:
                path = self.c.download_artifacts(self.run_id, f"{CKPT_DIR}/{name}", tmp)
            except Exception as e:  # noqa: BLE001
                raise self._store_error(f"{CKPT_DIR}/{name}", e) from None
            base = Path(tmp).resolve()
            if not Path(path).resolve().is_relative_to(base):  # pragma: no cover - belt
                raise CheckpointError(f"checkpoint {name!r} was not read from the run")
            return check_training_state(read_checkpoint(path, meta["sha256"]), name)

    # --- end ---------------------------------------------------------------------------
    def finish(self, totals: dict[str, float], net, model_meta: dict[str, Any]) -> str | None:
        """Final metrics, the model (registered when asked), status FINISHED.
        Returns the registered model version, if any."""
        now = int(time.time() * 1000)
        self.log_records([(k, v, 0, now) for k, v in totals.items()])
        version = None
        if self.cfg.register_model:
            version = self._register(net, model_meta)
        self.c.set_terminated(self.run_id, status="FINISHED")
        return version

    def fail(self, reason: str) -> None:
        """End the run FAILED, the reason as tag ``pongexp.failure``."""
        if self.run_id:
            self.set_tags({f"{TAG}failure": reason[:4000]})
            self.c.set_terminated(self.run_id, status="FAILED")

    def stop(self, reason: str) -> None:
        """End the run KILLED (stopped on purpose), the reason as tag ``pongexp.stopped``."""
        if self.run_id:
            self.set_tags({f"{TAG}stopped": reason[:4000]})
            self.c.set_terminated(self.run_id, status="KILLED")

    def _register(self, net, meta: dict[str, Any]) -> str:
        from pongexp.model_io import log_policy

        name = self.cfg.registered_model_name
        for mv in self.c.search_model_versions(f"name = '{name}'"):
            if mv.run_id == self.run_id:
                return mv.version  # registered before a crash: do not register twice
        return log_policy(self, net, meta)
