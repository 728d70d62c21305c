"""Grids: every cell of a study, run by crash-safe workers over the Optuna queue (workqueue)."""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter

from pongexp.campaign import workqueue
from pongexp.campaign.liveness import claim
from pongexp.campaign.storage import StorageError, open_storage, resolve_storage
from pongexp.campaign.workers import (
    ProgressAttr,
    Served,
    deadline_after,
    failure_reason,
    minutes_left,
    open_stores,
    run_cell,
    serve,
    spawn,
    watch,
    worker_threads,
)
from pongexp.config import StudyConfig, make_config
from pongexp.runtime import interrupted_status
from pongexp.stats import recent_mean
from pongexp.tracking.store import resolve_uri

PROGRESS_EVERY_S = 5.0
VALUE_EPISODES = 20  # a finished cell's trial value: its mean reward over the last 20 episodes


def queue_name(study: str) -> str:
    """The Optuna study that holds a grid's cells."""
    return f"{study}:grid"


def open_queue(storage: str | None, study: str):
    import optuna

    return optuna.create_study(
        study_name=queue_name(study),
        storage=open_storage(storage),
        load_if_exists=True,
        direction="maximize",
    )


def load_queue(storage: str | None, study: str):
    """The grid queue of ``study``, read-only: a StorageError (one line) if no grid of that
    name was ever queued in ``storage`` (``pongexp grid STUDY`` queues it)."""
    import optuna

    backend = open_storage(storage, read_only=True)
    try:
        return optuna.load_study(study_name=queue_name(study), storage=backend)
    except KeyError:
        raise StorageError(
            f"no grid named {study!r} in storage {resolve_storage(storage)!r} "
            "(queue it first with `pongexp grid STUDY_FILE`)"
        ) from None


def prepare(study: StudyConfig, storage: str | None, tracking_uri: str | None):
    """Check both stores, create the MLflow store and experiment once, queue missing cells.

    Returns (the cell queue, number newly queued, cells recovered from dead workers)."""
    stores = open_stores(storage, tracking_uri, study.name)
    cell_queue = open_queue(storage, study.name)
    recovered = workqueue.recover_dead_local(cell_queue)
    cells = [(cell.cell_key, cell.run_name, dataclasses.asdict(cell)) for cell in study.cells()]
    workqueue.record_done(cell_queue, finished_in_store(stores, cells))
    queued = workqueue.enqueue_missing(cell_queue, cells)  # an interrupted cell, at the back
    workqueue.requeued_first(cell_queue)  # started runs finish before new ones start
    return cell_queue, queued, recovered


def finished_in_store(stores, cells: list[tuple[str, str, dict]]) -> list[tuple]:
    """The cells whose MLflow run is FINISHED (trained alone, or imported from an archive),
    with the value their trial would have had."""
    from pongexp.tracking.run import find_run

    done = []
    for key, name, config in cells:
        run = find_run(stores.client, stores.experiment_id, key)
        if run is not None and run.info.status == "FINISHED":
            hist = stores.client.get_metric_history(run.info.run_id, "episode_reward")
            rewards = [m.value for m in sorted(hist, key=lambda m: m.step)]
            value = recent_mean(rewards, VALUE_EPISODES)
            value = value if math.isfinite(value) else 0.0
            done.append((key, name, config, value, run.info.run_id))
    return done


def run_worker(
    storage: str | None,
    study: str,
    tracking_uri: str | None,
    threads: int = 0,
    deadline: float | None = None,
) -> tuple[Served, list[str]]:
    """Take cells until none is waiting (none after ``deadline``, ``campaign.serve``);
    returns (what this worker ran and why it stopped, the failed cells as ``name: reason``).
    A failure is recorded on its trial (``grid --status``), not logged: the caller reports it
    in one line."""
    import optuna

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    cell_queue = open_queue(storage, study)
    uri = resolve_uri(tracking_uri)
    failed: list[str] = []

    def objective(trial: optuna.Trial) -> float:
        attrs = trial.user_attrs
        if "cell" not in attrs:  # the queue emptied between our check and our ask
            trial.set_user_attr("empty", True)
            raise optuna.TrialPruned()
        claim(trial)
        progress = ProgressAttr(trial, PROGRESS_EVERY_S)

        try:  # its config or its store: the reason --status shows
            cfg = make_config(json.loads(attrs["config"]))
            if threads:
                cfg = cfg.replace(torch_threads=threads)
            tracker = RunTracker(cfg, uri, extra_tags={"pongexp.trial": trial.number})
            runner = Runner(cfg, tracker, progress=False, callbacks=[progress])
            progress.watch(runner.trainer)
        except Exception as e:
            trial.set_user_attr("error", failure_reason(e))
            raise
        result = run_cell(trial, runner)
        trial.set_user_attr("run_id", result.run_id)
        progress.write(result.episodes or cfg.episodes, result.rewards)
        value = recent_mean(result.rewards, VALUE_EPISODES)
        return value if math.isfinite(value) else 0.0

    def record_failure(_, trial) -> None:
        if trial.state.name == "FAIL" and "error" in trial.user_attrs:
            name = trial.user_attrs.get("name", trial.user_attrs.get("cell"))
            failed.append(f"{name}: {trial.user_attrs['error']}")

    more = lambda: workqueue.has_waiting(cell_queue)  # noqa: E731
    served = serve(cell_queue, objective, more=more, callbacks=[record_failure], deadline=deadline)
    return served, failed


def status_table(cell_queue) -> tuple[str, Counter]:
    """A text table of the cells and the count per state."""
    cells = workqueue.cell_states(cell_queue)
    count = Counter(cell.state for cell in cells)
    lines = [
        f"cells: {count['done']} done, {count['running']} running, {count['waiting']} waiting, "
        f"{count['failed']} failed (of {len(cells)})"
    ]
    for cell in cells:
        if cell.state == "running":
            progress = cell.progress
            ewma = f"{progress['ewma']:+6.2f}" if "ewma" in progress else "     -"  # none yet
            episode = progress.get("episode", 0)
            line = f"  running  {cell.name:<18} episode {episode:>4}  reward(ewma) {ewma}"
            lines.append("  ".join([line, *workqueue.progress_parts(progress)]))
        elif cell.state == "failed":
            lines.append(f"  failed   {cell.name:<18} {cell.error[:80]}")
    return "\n".join(lines), count


def done_of(cell_queue, keys: set[str]) -> int:
    """How many of the cells ``keys`` are done: a queue also holds the cells of earlier grids
    of the same study (another seed or [run] value), which are not this grid's."""
    return sum(
        cell.state == "done" and cell.key in keys for cell in workqueue.cell_states(cell_queue)
    )


def launch(
    study: StudyConfig,
    workers: int,
    storage: str | None,
    tracking_uri: str | None,
    stop_after: float | None = None,
) -> int:
    """Queue what is left of ``study`` and run it with ``workers`` local worker processes; no
    cell starts after ``stop_after`` minutes (those running then finish).

    Returns the process exit status: 0 when every cell is done."""
    from pongexp.preflight import check_cell

    deadline = deadline_after(stop_after)
    for cell in study.cells():  # local workers run every cell on this machine
        check_cell(cell)
    cell_queue, queued, recovered = prepare(study, storage, tracking_uri)
    _, count = status_table(cell_queue)
    own = {cell.cell_key for cell in study.cells()}
    total = len(own)
    if recovered:
        print(f"re-queued {len(recovered)} cell(s) of dead workers: {', '.join(recovered)}")
    done = done_of(cell_queue, own)
    if done == total:
        print(f"{study.name}: all {total} cells are done; nothing to do")
        return 0
    # no more workers than cells to take: a worker with none would still take its share of
    # the cores' threads from those that train
    asked, workers = workers, max(1, min(workers, count["waiting"]))
    fewer = f" ({count['waiting']} cell(s) waiting; {asked} asked for)" if workers < asked else ""
    threads, _ = worker_threads(workers)
    print(
        f"{study.name}: {done} of {total} cells done, {queued} queued now; "
        f"starting {workers} worker(s) of {threads} torch thread(s){fewer}",
        flush=True,
    )
    args = ["--study", study.name, "--storage", resolve_storage(storage)]
    args += ["--tracking-uri", resolve_uri(tracking_uri), *minutes_left(deadline)]
    procs = spawn(workers, args)
    try:
        watch(procs, lambda: status_table(cell_queue)[0])
    except KeyboardInterrupt as e:
        print("grid interrupted: run the same command again to finish what is left")
        return interrupted_status(e)
    print(status_table(cell_queue)[0])
    done = done_of(cell_queue, own)
    if done == total:
        print(f"{study.name}: all {total} cells are done")
        return 0
    print(f"{study.name}: {total - done} cell(s) not done; run the command again")
    return 1
