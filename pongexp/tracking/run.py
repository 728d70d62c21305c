"""A cell's MLflow run: its tags, finding it, taking the cell, starting or resuming it, logging
its metrics and ending it."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any, Literal

from pongexp.config import LABELS, RunConfig
from pongexp.tracking import cell_lock
from pongexp.tracking.store import (
    METHOD_TAG,
    TAG,
    TrackingError,
    experiment_id,
    first_line,
    log_tags,
    mlflow_client,
    quoted,
    sqlite_path,
    store_write,
)
from pongexp.tracking.store_setup import check_writable, init_store
from pongexp.tracking.ui_views import write_methods_view

# what a cell's run is when a process takes the cell: none yet, unfinished, or done
CellRun = Literal["new", "resume", "finished"]


def cell_tags(cfg: RunConfig) -> dict[str, str]:
    """The tags naming a cell, on its run and on its registered model version."""
    return {
        f"{TAG}study": cfg.study,
        METHOD_TAG: LABELS[(cfg.algorithm, cfg.memory)],
        f"{TAG}algorithm": cfg.algorithm,
        f"{TAG}memory": cfg.memory,
        f"{TAG}seed": str(cfg.seed),
        f"{TAG}cell": cfg.cell_key,
    }


def method_tag(tags: dict[str, str]) -> dict[str, str]:
    """``{pongexp.method: LABEL}`` for the tags of a cell's run or model that name a method
    (algorithm and memory) but not its label (written before runs carried it); else ``{}``."""
    method = (tags.get(f"{TAG}algorithm"), tags.get(f"{TAG}memory"))
    if METHOD_TAG in tags or method not in LABELS:
        return {}
    return {METHOD_TAG: LABELS[method]}


# episode metrics (step: episode index) logged again by agent step, as ``KEY_by_step``
BY_STEP = ("episode_reward", "episode_length", "episode_wall_seconds")


def by_agent_step(records: list[tuple[str, float, int, int]]) -> list[list[tuple]]:
    """``records`` (key, value, step, timestamp_ms) in groups, each record followed by its
    twin by agent step: an episode metric of ``BY_STEP`` at episode index i is also
    ``KEY_by_step`` at the agent steps done then (the ``episode_steps`` record of episode i in
    ``records``; one that is not a step, in a damaged archive, gives no twin), so that every
    training curve can be drawn against agent steps."""
    steps = {
        s: int(v)
        for k, v, s, _ in records
        if k == "episode_steps" and 0 <= v < 2**63 and float(v).is_integer()
    }
    out = []
    for key, value, step, ts in records:
        group = [(key, value, step, ts)]
        if key in BY_STEP and step in steps:
            group.append((f"{key}_by_step", value, steps[step], ts))
        out.append(group)
    return out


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
            write_methods_view(self.client, self.exp_id, replace=False)
        except TrackingError:
            raise
        except Exception as e:  # noqa: BLE001 - the store refused to create the experiment
            raise TrackingError(f"tracking store {self.uri!r}: {first_line(e)}") from None
        self.extra_tags = extra_tags or {}
        self.run_id: str = ""
        self.status: CellRun = "new"
        self.started = False  # whether this process started (or resumed) the run
        self._found = None
        self._last_step: dict[str, int] = {}
        sqlite = sqlite_path(self.uri)
        store = str(sqlite.resolve()) if sqlite is not None else self.uri
        self._lock = cell_lock.lock_path(store, cfg.study, cfg.cell_key)

    def find(self) -> CellRun:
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
        """Log (key, value, step, timestamp_ms) records in batches, each episode metric with
        its twin by agent step (``by_agent_step``) in the same batch; a record whose step is
        not past what the run already holds for that key is skipped with its twin, so
        re-logging after a crash never duplicates a step nor loses a twin."""
        from mlflow.entities import Metric, RunTag

        groups = [g for g in by_agent_step(records) if g[0][2] > self._logged_until(g[0][0])]
        fresh = [g[0] for g in groups]
        heartbeat = [RunTag(cell_lock.HEARTBEAT_TAG, _now())]  # the holder is alive
        batches: list[list] = [[]]
        for group in groups:
            if len(batches[-1]) + len(group) > 1000:  # MLflow's most metrics in one batch
                batches.append([])
            batches[-1] += [Metric(k, float(v), int(ts), int(s)) for k, v, s, ts in group]
        for metrics in batches:
            self.client.log_batch(self.run_id, metrics=metrics, tags=heartbeat)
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
