"""Ctrl-C and SIGTERM during a store write: the write finishes, then the run stops KILLED.

An interrupt raised inside SQLAlchemy's session code can leave its SQLite connection holding the
write lock; the run could then not be ended KILLED ("database is locked" after 20 s) and stayed
RUNNING. CI met it once in the CLI's SIGTERM test (tests/test_pong_runs.py); these tests send the
signal inside the write itself, every time."""

from __future__ import annotations

import contextlib
import os
import signal

import pytest
import sqlalchemy
from envs import CueEnv, bookkeeping_config
from mlflow.tracking import MlflowClient

from pongexp.runner import Runner
from pongexp.runtime import Terminated, stop_signals, uninterrupted
from pongexp.tracking.run import RunTracker

SIGNALS = [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)]
IDS = ["SIGINT", "SIGTERM"]


@pytest.fixture(autouse=True)
def _ctrl_c_raises():
    """A suite started in the background inherits SIGINT ignored; a terminal's is not."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize(("sig", "exc"), SIGNALS, ids=IDS)
def test_an_uninterrupted_block_finishes_before_the_interrupt(sig, exc):
    done = []
    with pytest.raises(exc), stop_signals():
        with uninterrupted():
            os.kill(os.getpid(), sig)
            done.append("write")  # still runs: the interrupt waits for the block's end
        done.append("after")  # never runs: the interrupt came at the block's end
    assert done == ["write"]
    with pytest.raises(exc), stop_signals():  # outside a block it interrupts at once
        os.kill(os.getpid(), sig)
        done.append("never")
    assert done == ["write"]


def test_sigterm_is_restored_and_nothing_is_left_pending():
    before = signal.getsignal(signal.SIGTERM)
    with stop_signals():
        with uninterrupted():
            pass
    assert signal.getsignal(signal.SIGTERM) is before
    with uninterrupted():  # outside stop_signals: a plain block
        pass


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize(("sig", "exc"), SIGNALS, ids=IDS)
def test_a_signal_that_python_drops_in_a_gc_callback_still_stops_the_loop(sig, exc):
    # an interrupt raised inside a garbage-collector callback (SQLAlchemy's, in a store
    # write) is printed as "Exception ignored" and dropped; the run must stop all the same
    import gc

    from pongexp.agent.callbacks import Hooks
    from pongexp.agent.trainer import Trainer

    def signal_inside_gc(phase, info):
        if phase == "start":
            gc.callbacks.remove(signal_inside_gc)
            os.kill(os.getpid(), sig)
            for _ in range(1000):  # the handler runs here, and its exception is dropped
                pass

    episodes = []

    def collect_at_the_third(index, rewards):
        episodes.append(index)
        if index == 2:
            gc.callbacks.append(signal_inside_gc)
            gc.collect()

    hooks = Hooks(on_episode=collect_at_the_third)
    trainer = Trainer(_cfg(40), env=CueEnv(2), progress=False, callbacks=[hooks])
    try:
        with pytest.raises(exc), stop_signals():
            trainer.run()
    finally:
        if signal_inside_gc in gc.callbacks:
            gc.callbacks.remove(signal_inside_gc)
    assert episodes[-1] <= 3  # stopped at the next step, not after 40 episodes


def _cfg(episodes: int):
    return bookkeeping_config("signals", episodes, checkpoint_every=2)


@contextlib.contextmanager
def signal_inside(statement_start: str, sig: int):
    """Send ``sig`` to this process once, inside the first SQL statement that starts so:
    delivered inside SQLAlchemy, mid-transaction."""
    sent = []

    def send(conn, cursor, statement, *args):
        if not sent and statement.lstrip().upper().startswith(statement_start):
            sent.append(statement)
            os.kill(os.getpid(), sig)

    sqlalchemy.event.listen(sqlalchemy.Engine, "after_cursor_execute", send)
    try:
        yield
    finally:
        sqlalchemy.event.remove(sqlalchemy.Engine, "after_cursor_execute", send)
    assert sent, f"no {statement_start} statement ran"


def _ended_killed(store, run_id: str, sig: int):
    run = MlflowClient(store, store).get_run(run_id)
    assert run.info.status == "KILLED"
    reason = "interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)"
    assert run.data.tags["pongexp.stopped"] == reason
    return run


@pytest.mark.parametrize(("sig", "exc"), SIGNALS, ids=IDS)
def test_signal_inside_a_metrics_write_ends_the_run_killed(sig, exc, store):
    cfg = _cfg(episodes=50)
    tracker = RunTracker(cfg, store)
    with signal_inside("INSERT INTO METRICS", sig), pytest.raises(exc):
        Runner(cfg, tracker, env=CueEnv(2), progress=False).run()
    _ended_killed(store, tracker.run_id, sig)
    history = MlflowClient(store, store).get_metric_history(tracker.run_id, "episode_reward")
    steps = sorted(m.step for m in history)
    assert steps == list(range(len(steps))) and steps  # the interrupted write was done whole


def test_signal_while_a_run_is_created_or_resumed_ends_it_killed(store):
    """Once as the run is created, once as it is marked RUNNING again: never left RUNNING."""
    cfg = _cfg(episodes=4)
    first = RunTracker(cfg, store)
    with signal_inside("INSERT INTO RUNS", signal.SIGTERM), pytest.raises(Terminated):
        Runner(cfg, first, env=CueEnv(2), progress=False).run()
    _ended_killed(store, first.run_id, signal.SIGTERM)
    again = RunTracker(cfg, store)
    with signal_inside("UPDATE RUNS", signal.SIGINT), pytest.raises(KeyboardInterrupt):
        Runner(cfg, again, env=CueEnv(2), progress=False).run()
    assert again.run_id == first.run_id
    _ended_killed(store, first.run_id, signal.SIGINT)
    res = Runner(cfg, RunTracker(cfg, store), env=CueEnv(2), progress=False).run()
    assert res.run_id == first.run_id and res.episodes == 4
    assert MlflowClient(store, store).get_run(res.run_id).info.status == "FINISHED"
