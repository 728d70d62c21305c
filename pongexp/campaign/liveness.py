"""Whether the worker of a running trial is alive.

A worker records who it is on the trial it takes (``claim``: host, pid and process start
time), so that on a journal a worker that died on this host is told from a live one
(``is_alive_here``) and its cell re-queued (``workqueue.recover_dead_local``). On an RDB
storage Optuna's heartbeat does the same across hosts: a worker writes one every
``HEARTBEAT_S``, and a trial silent for ``GRACE_S`` is failed and re-queued
(``storage.open_storage`` sets both).
"""

from __future__ import annotations

import os
import socket

from pongexp.tracking.cell_lock import process_start

HEARTBEAT_S = 20
GRACE_S = 60


def worker_identity() -> dict[str, str]:
    """Host, pid and process start time: enough to tell later whether this worker is alive."""
    pid = os.getpid()
    # written in this order, one attribute at a time: "pid" last, so a reader that sees it
    # also sees the start time it is checked against
    return {"host": socket.gethostname(), "pid_start": process_start(pid), "pid": str(pid)}


def claim(trial) -> None:
    """Record on ``trial`` who runs it (host, pid, start time), so a dead worker is found."""
    for key, value in worker_identity().items():
        trial.set_user_attr(key, value)


def is_alive_here(attrs: dict) -> bool | None:
    """Whether the worker recorded in ``attrs`` is alive; None if it ran on another host."""
    if attrs.get("host") != socket.gethostname() or not attrs.get("pid"):
        return None
    if "pid_start" not in attrs:  # its worker is still writing who it is
        return None
    if not str(attrs["pid"]).isdigit():  # not written by a worker of ours
        return None
    pid = int(attrs["pid"])
    return process_start(pid) != "" and process_start(pid) == attrs.get("pid_start", "")
