"""One cell, one run, one process: a second process on a cell is refused in one line naming
the first, a holder that died (here, or silent on another host) is taken over, and a cell
with a finished run is done."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO, pongexp_cmd
from envs import bookkeeping_config
from mlflow.tracking import MlflowClient

from pongexp.tracking import cell_lock
from pongexp.tracking.cell_lock import CellBusy
from pongexp.tracking.run import RunTracker
from pongexp.tracking.store import log_tags

HOLD = """
import sys, time
sys.path.insert(0, {tests!r})
from envs import bookkeeping_config
from pongexp.tracking.run import RunTracker
tracker = RunTracker(bookkeeping_config("lock", 1), {uri!r})
tracker.open()
print(tracker.run_id, flush=True)
time.sleep(600)
"""


def _hold_in_another_process(uri: str) -> tuple[subprocess.Popen, str]:
    code = HOLD.format(tests=str(REPO / "tests"), uri=uri)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    run_id = proc.stdout.readline().strip()
    assert run_id, "the holding process did not start its run"
    return proc, run_id


def test_a_cell_held_by_a_live_process_is_refused_and_taken_over_once_it_died(store):
    proc, run_id = _hold_in_another_process(store)
    try:
        with pytest.raises(CellBusy, match=rf"being trained by process {proc.pid} on this host"):
            RunTracker(bookkeeping_config("lock", 1), store).find()
    finally:
        proc.kill()
        proc.wait()
    tracker = RunTracker(bookkeeping_config("lock", 1), store)  # the kernel freed its lock
    assert tracker.find() == "resume" and tracker.run_id == run_id
    tracker.start()
    tags = MlflowClient(store, store).get_run(run_id).data.tags
    assert tags[cell_lock.HOLDER_TAG] == cell_lock.holder()
    tracker.stop("test")


def test_a_holder_on_another_host_is_waited_for_until_it_is_silent(store):
    cfg = bookkeeping_config("lock", 1)
    tracker = RunTracker(cfg, store)
    tracker.open()
    tracker.release()  # as if this process were gone, its run still RUNNING
    client = MlflowClient(store, store)
    fresh = {cell_lock.HOLDER_TAG: "elsewhere 4242 99", cell_lock.HEARTBEAT_TAG: str(time.time())}
    log_tags(client, tracker.run_id, fresh)
    with pytest.raises(CellBusy, match=r"process 4242 on host elsewhere \(last write 0 min ago"):
        RunTracker(cfg, store).find()
    stale = time.time() - cell_lock.STALE_S - 1
    log_tags(client, tracker.run_id, {cell_lock.HEARTBEAT_TAG: str(stale)})
    again = RunTracker(cfg, store)
    assert again.find() == "resume" and again.run_id == tracker.run_id
    again.release()


@pytest.mark.parametrize(
    ("beat", "held"),
    [
        ("1000600", True),
        ("1000000", True),
        ("998201", True),
        ("998199", False),
        ("abc", False),
        ("inf", False),
        ("-inf", False),
        ("nan", False),
    ],
)
def test_a_heartbeat_from_another_host_is_judged_by_its_age(beat, held):
    """At now = 1,000,000: a heartbeat less than STALE_S old, or ahead of this host's clock
    (clock skew), holds the cell; an older one, or one that is not a finite number (a
    damaged tag), does not."""
    tags = {cell_lock.HOLDER_TAG: "elsewhere 4242 99", cell_lock.HEARTBEAT_TAG: beat}
    if not held:
        cell_lock.check_holder(tags, "cell x", now=1_000_000.0)
        return
    with pytest.raises(CellBusy) as err:
        cell_lock.check_holder(tags, "cell x", now=1_000_000.0)
    message = str(err.value)
    assert "\n" not in message and "process 4242 on host elsewhere" in message
    if beat == "1000600":
        assert "(last write dated 10 min ahead of this host's clock;" in message
    else:
        assert re.search(r"\(last write \d+ min ago;", message)


@pytest.mark.slow
def test_two_train_commands_on_one_cell_one_is_refused(cli_env, store, tmp_path):
    args = [
        *pongexp_cmd(),
        "train",
        "--study",
        str(REPO / "studies" / "demo.toml"),
        *("--set", "episodes=3", "--set", "num_envs=1", "--set", "precision=fp32"),
    ]
    first = subprocess.Popen(args, cwd=tmp_path, env=cli_env, stderr=subprocess.PIPE, text=True)
    client = MlflowClient(store, store)
    t0 = time.time()
    while time.time() - t0 < 120:  # until its run exists
        exp = client.get_experiment_by_name("demo")
        if exp and client.search_runs([exp.experiment_id]):
            break
        assert first.poll() is None, first.stderr.read()
        time.sleep(0.2)
    second = subprocess.run(
        args, cwd=tmp_path, env=cli_env, capture_output=True, text=True, timeout=120
    )
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=120)
    lines = second.stderr.strip().splitlines()
    assert second.returncode == 2 and len(lines) == 1, second.stderr
    assert f"being trained by process {first.pid} on this host" in lines[0]
    (run,) = client.search_runs([client.get_experiment_by_name("demo").experiment_id])
    assert run.info.status == "KILLED"  # the first one's, ended by its own SIGTERM


def test_a_cell_with_a_finished_run_beside_an_interrupted_one_is_done(store):
    # an archive imported into a store where the same cell was interrupted brings a
    # FINISHED run beside a newer KILLED one: the cell is done, nothing trains it again
    cfg = bookkeeping_config("lock", 1)
    client = MlflowClient(store, store)
    tracker = RunTracker(cfg, store)
    tracker.open()
    tracker.finish({})
    finished = tracker.run_id
    time.sleep(0.01)  # the interrupted run starts later
    later = RunTracker(cfg, store)
    later.find()
    later.status = "new"
    later.start()
    later.stop("interrupted")
    assert client.get_run(later.run_id).info.start_time > client.get_run(finished).info.start_time
    again = RunTracker(cfg, store)
    assert again.find() == "finished" and again.run_id == finished
