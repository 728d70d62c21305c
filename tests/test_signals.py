"""Ctrl-C and SIGTERM during a store write: the write finishes, then the run stops KILLED.

An interrupt raised inside SQLAlchemy's session code can leave its SQLite connection holding the
write lock; the run could then not be ended KILLED ("database is locked" after 20 s) and stayed
RUNNING. CI met it once in the CLI's SIGTERM test (tests/test_pong_runs.py); these tests send the
signal inside the write itself, every time."""

from __future__ import annotations

import os
import signal

import pytest
import sqlalchemy
from envs import CueEnv
from mlflow.tracking import MlflowClient

from pongexp.config import make_config
from pongexp.runtime import Terminated, stop_signals, uninterrupted
from pongexp.tracking import RunTracker
from pongexp.train import Trainer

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


@pytest.mark.parametrize(("sig", "exc"), SIGNALS, ids=IDS)
def test_signal_inside_a_metrics_write_ends_the_run_killed(sig, exc, store):
    cfg = make_config(
        dict(
            study="signals",
            num_envs=2,
            episodes=50,
            total_steps=0,
            batch_size=16,
            replay_size=400,
            learning_starts=10**6,
            checkpoint_every=2,
            log_every=10**9,
            register_model=False,
        )
    )
    sent = []

    def signal_inside_the_write(conn, cursor, statement, *args):
        if not sent and statement.lstrip().upper().startswith("INSERT INTO METRICS"):
            sent.append(statement)
            os.kill(os.getpid(), sig)  # delivered inside SQLAlchemy, mid-transaction

    sqlalchemy.event.listen(sqlalchemy.Engine, "after_cursor_execute", signal_inside_the_write)
    try:
        tracker = RunTracker(cfg, store)
        with pytest.raises(exc):
            Trainer(cfg, env=CueEnv(2), tracker=tracker, progress=False).run()
    finally:
        sqlalchemy.event.remove(sqlalchemy.Engine, "after_cursor_execute", signal_inside_the_write)
    assert sent
    run = MlflowClient(store, store).get_run(tracker.run_id)
    assert run.info.status == "KILLED"
    reason = "interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)"
    assert run.data.tags["pongexp.stopped"] == reason
    steps = sorted(
        m.step
        for m in MlflowClient(store, store).get_metric_history(run.info.run_id, "episode_reward")
    )
    assert steps == list(range(len(steps))) and steps  # the interrupted write was done whole
