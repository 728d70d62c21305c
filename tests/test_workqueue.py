"""Worker liveness on this host: how a dead worker's cell is told from a live one's."""

import os
import subprocess
import sys

from pongexp.workqueue import is_alive_here, worker_identity


def test_a_live_worker_is_alive_and_a_finished_one_is_dead():
    assert is_alive_here(worker_identity()) is True
    done = subprocess.run(
        [sys.executable, "-c", "from pongexp.workqueue import worker_identity as w; print(w())"],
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
