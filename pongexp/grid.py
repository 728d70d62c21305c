"""Grids: every cell of a study, run by crash-safe workers over the Optuna queue (queue.py)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from collections import Counter

from pongexp import workqueue as queue
from pongexp.config import StudyConfig, make_config
from pongexp.tracking import experiment_id, init_store, resolve_uri

PROGRESS_EVERY_S = 5.0


def queue_name(study: str) -> str:
    """The Optuna study that holds a grid's cells."""
    return f"{study}:grid"


def open_queue(storage: str | None, study: str):
    import optuna

    return optuna.create_study(
        study_name=queue_name(study),
        storage=queue.open_storage(storage),
        load_if_exists=True,
        direction="maximize",
    )


def load_queue(storage: str | None, study: str):
    """The grid queue of ``study``, read-only: a StorageError (one line) if no grid of that
    name was ever queued in ``storage`` (``pongexp grid STUDY`` queues it)."""
    import optuna

    backend = queue.open_storage(storage, read_only=True)
    try:
        return optuna.load_study(study_name=queue_name(study), storage=backend)
    except KeyError:
        raise queue.StorageError(
            f"no grid named {study!r} in storage {queue.resolve_storage(storage)!r} "
            "(queue it first with `pongexp grid STUDY_FILE`)"
        ) from None


def prepare(study: StudyConfig, storage: str | None, tracking_uri: str | None):
    """Check both stores, create the MLflow store and experiment once, queue missing cells.

    Returns (optuna study, number newly queued, cells recovered from dead workers)."""
    from pongexp.tracking import client

    queue.open_storage(storage)  # fails first if unreachable: nothing written anywhere
    uri = init_store(tracking_uri)
    experiment_id(client(uri), study.name, uri)
    q = open_queue(storage, study.name)
    recovered = queue.recover_dead_local(q)
    cells = [(c.cell_key, c.run_name, dataclasses.asdict(c)) for c in study.cells()]
    return q, queue.enqueue_missing(q, cells), recovered


def run_worker(
    storage: str | None, study: str, tracking_uri: str | None, threads: int = 0
) -> tuple[int, list[str]]:
    """Take cells until none is waiting; returns (how many cells this worker ran, the failed
    ones as ``name: reason``). A failure is recorded on its trial (``grid --status``), not
    logged: the caller reports it in one line."""
    import optuna

    from pongexp.tracking import RunTracker
    from pongexp.train import Trainer

    q = open_queue(storage, study)
    uri = resolve_uri(tracking_uri)
    done, failed = 0, []
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # no traceback per failed trial

    def objective(trial: optuna.Trial) -> float:
        attrs = trial.user_attrs
        if "cell" not in attrs:  # the queue emptied between our check and our ask
            trial.set_user_attr("empty", True)
            raise optuna.TrialPruned()
        for k, v in queue.worker_identity().items():
            trial.set_user_attr(k, v)
        last = [0.0]

        def on_episode(i: int, rewards: list[float]) -> None:
            if time.monotonic() - last[0] > PROGRESS_EVERY_S:
                last[0] = time.monotonic()
                trial.set_user_attr("progress", {"episode": i + 1, "ewma": _ewma(rewards)})

        try:  # any failure, its config or store included, is the reason --status shows
            cfg = make_config(json.loads(attrs["config"]))
            if threads:
                cfg = cfg.replace(torch_threads=threads)
            tracker = RunTracker(cfg, uri, extra_tags={"pongexp.trial": trial.number})
            res = Trainer(cfg, tracker=tracker, progress=False, on_episode=on_episode).run()
        except Exception as e:
            reason = f"{type(e).__name__}: {e}"[:500]
            failed.append(f"{attrs.get('name', attrs['cell'])}: {reason}")
            trial.set_user_attr("error", reason)
            raise
        trial.set_user_attr("run_id", res.run_id)
        trial.set_user_attr(
            "progress", {"episode": res.episodes or cfg.episodes, "ewma": _ewma(res.rewards)}
        )
        tail = res.rewards[-20:]
        return float(sum(tail) / len(tail)) if tail else 0.0

    while queue.has_waiting(q):
        q.optimize(objective, n_trials=1, catch=(Exception,))
        done += 1
    return done, failed


def _ewma(x: list[float], alpha: float = 0.1) -> float:
    from pongexp.train import _ewma as ewma

    v = ewma(x, alpha)
    return round(v, 2) if v == v else 0.0


def status_table(q) -> tuple[str, Counter]:
    """A text table of the cells and the count per state."""
    cells = queue.cell_states(q)
    count = Counter(c.state for c in cells)
    lines = [
        f"cells: {count['done']} done, {count['running']} running, {count['waiting']} waiting, "
        f"{count['failed']} failed (of {len(cells)})"
    ]
    for c in cells:
        if c.state == "running":
            p = c.progress
            ewma = f"{p['ewma']:+6.2f}" if "ewma" in p else "     -"  # no episode ended yet
            lines.append(
                f"  running  {c.name:<18} episode {p.get('episode', 0):>4}  reward(ewma) {ewma}"
            )
        elif c.state == "failed":
            lines.append(f"  failed   {c.name:<18} {c.error[:80]}")
    return "\n".join(lines), count


def launch(
    study: StudyConfig,
    workers: int,
    storage: str | None,
    tracking_uri: str | None,
) -> int:
    """Queue what is left of ``study`` and run it with ``workers`` local worker processes.

    Returns the process exit status: 0 when every cell is done."""
    from pongexp.preflight import check_cell

    for cell in study.cells():  # local workers run every cell on this machine
        check_cell(cell)
    q, queued, recovered = prepare(study, storage, tracking_uri)
    _, count = status_table(q)
    total = len(study.cells())
    if recovered:
        print(f"re-queued {len(recovered)} cell(s) of dead workers: {', '.join(recovered)}")
    if count["done"] == total:
        print(f"{study.name}: all {total} cells are done; nothing to do")
        return 0
    print(
        f"{study.name}: {count['done']} of {total} cells done, {queued} queued now; "
        f"starting {workers} worker(s)",
        flush=True,
    )
    threads, env = queue.worker_threads(workers)
    args = [
        sys.executable,
        "-m",
        "pongexp.cli",
        "worker",
        "--study",
        study.name,
        "--storage",
        queue.resolve_storage(storage),
        "--tracking-uri",
        resolve_uri(tracking_uri),
        "--threads",
        str(threads),
    ]
    procs = [subprocess.Popen(args, env=env) for _ in range(workers)]
    try:
        _watch(q, procs)
    except KeyboardInterrupt:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait()
        print("grid interrupted: run the same command again to finish what is left")
        return 130
    text, count = status_table(q)
    print(text)
    if count["done"] == total:
        print(f"{study.name}: all {total} cells are done")
        return 0
    print(f"{study.name}: {total - count['done']} cell(s) not done; run the command again")
    return 1


def _watch(q, procs: list[subprocess.Popen]) -> None:
    tty = sys.stdout.isatty()
    last = 0.0
    if tty:
        from rich.live import Live

        with Live(refresh_per_second=1) as live:
            while any(p.poll() is None for p in procs):
                live.update(status_table(q)[0])
                time.sleep(2)
        return
    while any(p.poll() is None for p in procs):
        if time.monotonic() - last > 30:
            last = time.monotonic()
            print(status_table(q)[0], flush=True)
        time.sleep(1)
