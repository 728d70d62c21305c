"""A cell's MLflow run: its tags, finding it, taking the cell, starting or resuming it, logging
its metrics and ending it."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any

from pongexp.config import RunConfig
from pongexp.tracking import cell_lock
from pongexp.tracking.store import (
    TAG,
    TrackingError,
    check_writable,
    experiment_id,
    first_line,
    init_store,
    log_tags,
    mlflow_client,
    quoted,
    sqlite_path,
    store_write,
)


def cell_tags(cfg: RunConfig) -> dict[str, str]:
    """The tags naming a cell, on its run and on its registered model version."""
    return {
        f"{TAG}study": cfg.study,
        f"{TAG}algorithm": cfg.algorithm,
        f"{TAG}memory": cfg.memory,
        f"{TAG}seed": str(cfg.seed),
        f"{TAG}cell": cfg.cell_key,
    }


# on a run while ``pongexp import`` writes it, removed once the run is complete: a run that
# still has it is a half-import (the import was killed), no cell's run, redone by the next import
IMPORTING = f"{TAG}importing"


def find_run(client, exp_id: str, cell_key: str):
    """The run of ``cell_key`` in the experiment: its FINISHED run if it has one (a cell is
    done once: an archive imported beside an interrupted run of the same cell brings one),
    else its newest; None if it has none. A half-imported run (``IMPORTING``) is none."""
    runs = client.search_runs(
        [exp_id],
        filter_string=f"tags.`{TAG}cell` = '{quoted(cell_key)}'",
        max_results=50,
        order_by=["attributes.start_time DESC"],
    )
    runs = [r for r in runs if IMPORTING not in r.data.tags]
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
