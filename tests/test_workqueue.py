"""Worker liveness on this host: how a dead worker's cell is told from a live one's."""

import os
import subprocess
import sys

from pongexp.campaign.liveness import is_alive_here, worker_identity


def test_a_live_worker_is_alive_and_a_finished_one_is_dead():
    assert is_alive_here(worker_identity()) is True
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            "from pongexp.campaign.liveness import worker_identity as w; print(w())",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert is_alive_here(eval(done.stdout)) is False  # its pid is gone (or reused later)


def test_a_worker_still_writing_its_identity_is_not_taken_for_dead():
    # attributes are written one at a time; a reader may see the pid before the start time
    me = worker_identity()
    assert list(me)[-1] == "pid"  # written last
    assert is_alive_here({"host": me["host"], "pid": str(os.getpid())}) is None
    assert is_alive_here({"host": "elsewhere", **{k: me[k] for k in ("pid", "pid_start")}}) is None


def test_no_trial_starts_after_the_deadline_and_the_running_one_finishes():
    import time

    import optuna

    from pongexp.campaign.workers import deadline_after, serve

    study = optuna.create_study()  # a real in-memory Optuna study
    deadline = deadline_after(0.5 / 60)  # half a second from now

    def objective(trial):
        time.sleep(0.8)  # the deadline passes while the first trial runs
        return 1.0

    assert serve(study, objective, more=lambda: True, deadline=deadline) == (1, True)
    assert [t.state.name for t in study.trials] == ["COMPLETE"] and study.trials[0].value == 1.0
    assert serve(study, objective, more=lambda: True, deadline=deadline_after(0)) == (0, True)
    left = iter([True, True, False])  # no deadline: more() alone decides
    assert serve(study, lambda t: 0.0, more=lambda: next(left)) == (2, False)
    # the queue empties just before the deadline: it says so, not "out of time"
    assert serve(study, objective, more=lambda: False, deadline=deadline_after(1)) == (0, False)


def test_a_negative_stop_after_is_a_config_error():
    import pytest

    from pongexp.campaign.workers import deadline_after
    from pongexp.config import ConfigError

    for bad in (-1.0, float("nan")):
        with pytest.raises(ConfigError, match="^--stop-after: must be"):
            deadline_after(bad)
    assert deadline_after(None) is None


def test_a_read_only_look_writes_nothing_into_a_schema_being_created(tmp_path):
    # `grid --status` (or a test's poller) between the grid's CREATE TABLEs and its schema
    # stamp: an RDBStorage, even with skip_table_creation, stamped the schema itself, and on
    # PostgreSQL the grid's own stamp then failed on a duplicate type. Now the look fails.
    import optuna
    import pytest
    import sqlalchemy as sa
    from optuna.storages._rdb import models

    from pongexp.campaign.storage import StorageError, open_storage

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    with pytest.raises(StorageError, match="does not exist"):
        open_storage(url, read_only=True)
    assert not (tmp_path / "optuna.db").exists()
    engine = sa.create_engine(url)
    models.BaseModel.metadata.create_all(engine)  # the grid, half way through
    with pytest.raises(StorageError, match="no Optuna tables yet"):
        open_storage(url, read_only=True)
    assert not sa.inspect(engine).has_table("alembic_version")  # nothing written
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM version_info")).scalar() == 0
    optuna.create_study(study_name="q", storage=open_storage(url))  # the grid, done
    assert optuna.load_study(study_name="q", storage=open_storage(url, read_only=True))


def test_started_cells_are_taken_before_the_cells_that_never_ran(tmp_path):
    # each stretch of work ends with two cells running: on the next one their runs resume
    # from their checkpoints before any new cell starts (else every stretch starts new runs),
    # whether their workers died with the stretch or were stopped by Ctrl-C
    import optuna
    from optuna.trial import TrialState

    from pongexp.campaign.storage import open_storage
    from pongexp.campaign.workqueue import (
        cell_states,
        enqueue_missing,
        recover_dead_local,
        requeued_first,
    )

    storage = open_storage(f"journal:{tmp_path / 'optuna.journal'}")
    study = optuna.create_study(study_name="g:grid", storage=storage)
    cells = [(f"c{i}", f"cell-{i}", {}) for i in range(6)]
    enqueue_missing(study, cells)
    gone = {"host": worker_identity()["host"], "pid": "999999999", "pid_start": "1"}
    order = lambda: [  # noqa: E731
        t.user_attrs["cell"] for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    ]

    def take(n: int) -> list[str]:  # workers take n cells, then die with the stretch
        trials = [study.ask() for _ in range(n)]
        for trial in trials:
            for key, value in gone.items():
                trial.set_user_attr(key, value)
        return [t.user_attrs["cell"] for t in trials]

    assert take(2) == ["c0", "c1"]
    assert sorted(recover_dead_local(study)) == ["c0", "c1"]
    assert order() == ["c2", "c3", "c4", "c5", "c0", "c1"]  # Optuna's order: by trial number
    assert requeued_first(study) == 6
    assert order() == ["c0", "c1", "c2", "c3", "c4", "c5"]
    assert requeued_first(study) == 0  # nothing left to move

    # the next stretch has one worker: it takes c0, which dies with it; c1 waits ahead of
    # the never-run cells and c0 behind them
    assert take(1) == ["c0"]
    recover_dead_local(study)
    assert order() == ["c1", "c2", "c3", "c4", "c5", "c0"]
    assert requeued_first(study) == 6
    assert order() == ["c1", "c0", "c2", "c3", "c4", "c5"]

    # Ctrl-C: the worker's trial ends FAIL, and the next grid queues its cell at the back
    stopped = study.ask()  # c1
    for key, value in worker_identity().items():
        stopped.set_user_attr(key, value)
    study.tell(stopped, state=TrialState.FAIL)
    assert enqueue_missing(study, cells) == 1
    assert order() == ["c0", "c2", "c3", "c4", "c5", "c1"]
    assert requeued_first(study) == 6
    assert order() == ["c0", "c1", "c2", "c3", "c4", "c5"]
    taken = [study.ask().user_attrs["cell"] for _ in range(6)]
    assert taken == ["c0", "c1", "c2", "c3", "c4", "c5"]
    assert {c.key: c.state for c in cell_states(study)} == {f"c{i}": "running" for i in range(6)}
