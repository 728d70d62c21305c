"""The MLflow store: URIs, the client, a write's failure as one line, experiments and tags.

All calls go through an ``MlflowClient`` made for an explicit URI, with explicit run ids:
several runs can be tracked from one process, and nothing sets or reads MLflow's global
tracking URI or "active run". Opening a store (checks, creation, migration, writability) is
``store_setup``'s, the UI's pages ``ui_views``', a cell's run ``run``'s, checkpoints
``checkpoint``'s, the registry ``registry``'s, loading a policy ``policy_load``'s; all stand on
this module, which imports none of them.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any

from pongexp.runtime import uninterrupted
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


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///PATH`` URI; None for an in-memory database."""
    if not uri.startswith("sqlite:///"):
        return None
    raw = uri[len("sqlite:///") :].split("?", 1)[0]
    if raw in ("", ":memory:") or "mode=memory" in uri:
        return None
    return Path(raw)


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
