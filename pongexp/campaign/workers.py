"""What grids and tuning both stand on: the store pre-flight, the worker loop, local workers.

A campaign is a set of cells (grid cells, tuning trials) on an Optuna queue (``workqueue``).
Each command first checks both stores (``open_stores``); a worker takes one trial at a time
(``serve``) and runs its cell (``run_cell``); ``grid`` and ``tune`` start N local workers as
``pongexp worker`` processes, each with its share of the cores, show where they stand and
stop them on Ctrl-C (``spawn``, ``watch``, ``stop``).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from pongexp.agent.callbacks import Callbacks
from pongexp.campaign.storage import check_storage, open_storage, resolve_storage
from pongexp.config import ConfigError
from pongexp.runtime import StopTraining, Terminated, stop_signals
from pongexp.stats import smoothed
from pongexp.tracking.store import experiment_id, mlflow_client
from pongexp.tracking.store_setup import init_store
from pongexp.tracking.ui_views import write_methods_view

WATCH_EVERY_S = 30.0  # a status line this often when stdout is not a terminal
STOP_GRACE_S = 15.0  # what a worker gets to end its run and re-queue its trial


@dataclass(frozen=True)
class Stores:
    """Both stores of a campaign, checked: the Optuna storage and the MLflow store."""

    storage: Any  # an Optuna storage object
    storage_url: str
    tracking_uri: str
    client: Any  # an MlflowClient on tracking_uri
    experiment_id: str


def open_stores(storage: str | None, tracking_uri: str | None, study: str) -> Stores:
    """Check the Optuna storage first, then create and migrate the MLflow store and the
    study's experiment, once, before any worker starts; the storage is created last, so an
    unusable store of either kind fails before anything is written. Raises StorageError /
    TrackingError (one line)."""
    check_storage(storage)
    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    exp_id = experiment_id(client, study, uri)
    write_methods_view(client, exp_id)  # once here, before the workers start their runs
    storage_obj = open_storage(storage)
    return Stores(storage_obj, resolve_storage(storage), uri, client, exp_id)


# --- one worker ------------------------------------------------------------------------------
class Served(NamedTuple):
    """What ``serve`` did: how many trials it took, and whether ``--stop-after`` ended it
    (False: ``more()`` said there was nothing left)."""

    taken: int
    out_of_time: bool


def serve(
    optuna_study,
    objective: Callable,
    *,
    more: Callable[[], bool],
    catch: tuple[type[Exception], ...] = (Exception,),
    callbacks: Sequence[Callable] = (),
    deadline: float | None = None,
) -> Served:
    """Take trials of ``optuna_study`` one at a time while ``more()``.

    No trial starts after ``deadline`` (a ``time.time()``; see ``deadline_after``), as with
    Optuna's ``timeout``: the one running then finishes. ``optimize(n_trials=1)`` pops a
    waiting (enqueued) trial atomically, or asks the sampler for a new one, and runs the
    heartbeat on RDB storages. A failure is recorded on its trial, not logged (the caller
    says it in one line)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    taken = 0
    while True:
        if deadline is not None and time.time() >= deadline:
            print("--stop-after reached: no new trial starts here", flush=True)
            return Served(taken, out_of_time=True)
        if not more():
            return Served(taken, out_of_time=False)
        optuna_study.optimize(objective, n_trials=1, catch=catch, callbacks=list(callbacks))
        taken += 1


def deadline_after(minutes: float | None) -> float | None:
    """The ``time.time()`` that is ``minutes`` from now (``--stop-after``); None: no limit."""
    if minutes is None:
        return None
    if not math.isfinite(minutes) or minutes < 0:
        raise ConfigError(f"--stop-after: must be a number of minutes >= 0, got {minutes}")
    return time.time() + 60.0 * minutes


def minutes_left(deadline: float | None) -> list[str]:
    """The ``--stop-after`` arguments that give a spawned worker the same ``deadline``."""
    if deadline is None:
        return []
    return ["--stop-after", f"{max(0.0, deadline - time.time()) / 60.0:.4f}"]


class ProgressAttr(Callbacks):
    """Keeps a running trial's ``progress`` attribute (as ``grid --status`` and ``tune`` show
    it) at most every ``every_s`` seconds, so the storage is not written at every episode:
    episodes so far and the smoothed reward; once ``watch`` gave it the run's trainer, also
    its agent steps (and budget), steps/s since the last write and last evaluation. Written
    at once when the run resumes."""

    def __init__(self, trial, every_s: float):
        self.trial, self.every_s, self.last = trial, every_s, -math.inf  # the first: now
        self.trainer = None
        self.written: tuple[float, int] | None = None  # (clock, agent steps) of the last write

    def watch(self, trainer) -> None:
        """Write ``trainer``'s agent steps, rate and evaluations with each progress."""
        self.trainer = trainer

    def on_resume(self, episodes: int, rewards: list[float]) -> None:
        self.write(episodes, rewards)

    def on_episode(self, index: int, rewards: list[float]) -> None:
        if time.monotonic() - self.last > self.every_s:
            self.last = time.monotonic()
            self.write(index + 1, rewards)

    def write(self, episodes: int, rewards: list[float]) -> None:
        value = smoothed(rewards)
        ewma = round(value, 2) if math.isfinite(value) else 0.0
        progress: dict[str, Any] = {"episode": episodes, "ewma": ewma}
        if self.trainer is not None:
            now, steps = time.monotonic(), int(self.trainer.agent.steps)
            progress |= {"steps": steps, "total_steps": int(self.trainer.cfg.total_steps)}
            if self.written is not None and now > self.written[0] and steps >= self.written[1]:
                progress["steps_per_s"] = round(
                    (steps - self.written[1]) / (now - self.written[0]), 1
                )
            if self.trainer.evals:
                step, mean = self.trainer.evals[-1]
                progress["eval"] = [int(step), round(float(mean), 2)]
            self.written = (now, steps)
        self.trial.set_user_attr("progress", progress)


def failure_reason(error: BaseException) -> str:
    """The one-line reason a trial failed, as its ``error`` attribute holds it."""
    return f"{type(error).__name__}: {error}"[:500]


def run_cell(trial, runner):
    """Run ``runner`` (one cell's ``Runner``) as ``trial``'s work; returns its RunResult.

    A failure is recorded as the trial's ``error``; a stop on purpose (``StopTraining``, a
    pruned trial) is not a failure."""
    try:
        result = runner.run()
    except StopTraining:
        raise
    except Exception as e:
        trial.set_user_attr("error", failure_reason(e))
        raise
    return result


# --- local workers ---------------------------------------------------------------------------
def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as ``nproc`` counts them)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def worker_threads(workers: int) -> tuple[int, dict[str, str]]:
    """Torch threads per local worker process (cores // workers, at least 1: one each for
    one worker per core) and the environment to start it with, so OpenMP does not
    oversubscribe the cores."""
    threads = max(1, usable_cores() // workers)
    return threads, {**os.environ, "OMP_NUM_THREADS": str(threads)}


def spawn(workers: int, args: list[str], per_worker: Callable[[int], list[str]] | None = None):
    """Start ``workers`` local ``pongexp worker ARGS`` processes, each with ``cores / workers``
    torch threads; ``per_worker(i)`` adds the arguments of worker i."""
    threads, env = worker_threads(workers)
    base = [sys.executable, "-m", "pongexp.cli", "worker", *args, "--threads", str(threads)]
    return [
        subprocess.Popen([*base, *(per_worker(i) if per_worker else [])], env=env)
        for i in range(workers)
    ]


def watch(procs: list[subprocess.Popen], status: Callable[[], str]) -> int:
    """Show ``status()`` until every worker has exited: a live view on a terminal, else a line
    every 30 s. Ctrl-C, or SIGTERM under ``stop_signals`` (``Terminated``), stops the workers
    (``stop``) and is raised again. Returns 0 when every worker exited with 0, else 1."""
    try:
        with stop_signals():  # SIGTERM to this process alone (`kill PID`) stops the workers too
            if sys.stdout.isatty():
                from rich.live import Live

                with Live(refresh_per_second=1) as live:
                    while any(p.poll() is None for p in procs):
                        live.update(status())
                        time.sleep(2)
            else:
                last = time.monotonic()
                while any(p.poll() is None for p in procs):
                    if time.monotonic() - last > WATCH_EVERY_S:
                        last = time.monotonic()
                        print(status(), flush=True)
                    time.sleep(1)
    except KeyboardInterrupt as e:
        stop(procs, forward=isinstance(e, Terminated))
        raise
    return int(any(p.returncode != 0 for p in procs))


def stop(
    procs: list[subprocess.Popen], *, grace_s: float = STOP_GRACE_S, forward: bool = False
) -> None:
    """Stop local workers: each had the Ctrl-C too (one process group) and gets ``grace_s`` to
    end its run KILLED and re-queue its trial; one still running then gets SIGTERM, which
    does the same, and is killed if it does not end within ``grace_s`` more. ``forward``: the
    signal reached this process alone (``kill PID``), so each worker gets SIGTERM at once."""
    if forward:
        for p in procs:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
