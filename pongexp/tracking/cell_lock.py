"""One process trains a cell at a time, on every store.

On one host a lock file per (store, study, cell) is held with ``flock`` from before the cell's
run is looked up until it ends: taking it is atomic, and the kernel frees it when its process
dies, however it dies. Across hosts the run carries its holder (``pongexp.holder``: host, pid
and process start time) and the time of its holder's last write (``pongexp.heartbeat``): a
RUNNING run held elsewhere is taken over only once its holder has been silent for
``STALE_S``; on this host a holder whose process is gone is seen at once.
"""

from __future__ import annotations

import fcntl
import hashlib
import math
import os
import socket
import tempfile
import time
from pathlib import Path

HOLDER_TAG = "pongexp.holder"
HEARTBEAT_TAG = "pongexp.heartbeat"
# a run writes its metrics at least every checkpoint_minutes (10 by default): a holder on
# another host silent for three times that (and at least this long) is gone
STALE_S = 1800.0
_held: dict[Path, int] = {}  # lock files this process holds -> their descriptors


class CellBusy(RuntimeError):
    """Another process trains this cell now; the message is one line naming it."""


def process_start(pid: int) -> str:
    """The start time of process ``pid`` (clock ticks since boot; "" if there is none): with
    the pid it names one process, even after the pid is reused."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def holder() -> str:
    """This process as a run's holder: ``host pid start``."""
    pid = os.getpid()
    return f"{socket.gethostname()} {pid} {process_start(pid)}"


def lock_path(store: str, study: str, cell: str) -> Path:
    """The lock file of a cell: one per user and host, in the temporary folder."""
    key = hashlib.sha256(f"{store}\n{study}\n{cell}".encode()).hexdigest()[:32]
    return Path(tempfile.gettempdir()) / f"pongexp-cells-{os.getuid()}" / f"{key}.lock"


def acquire(path: Path, what: str) -> None:
    """Hold the lock file ``path`` (re-entrant within this process); raise CellBusy naming
    the process that holds it."""
    if path in _held:
        return
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        other = os.pread(fd, 200, 0).decode(errors="replace").split()
        os.close(fd)
        pid = other[1] if len(other) > 1 else "?"
        raise CellBusy(f"{what} is being trained by process {pid} on this host") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, holder().encode(), 0)
    _held[path] = fd


def release(path: Path) -> None:
    """Let go of the lock file ``path`` if this process holds it."""
    fd = _held.pop(path, None)
    if fd is not None:
        os.close(fd)  # closing the descriptor frees the flock


def check_holder(
    tags: dict[str, str], what: str, stale_s: float = STALE_S, now: float | None = None
) -> None:
    """Raise CellBusy if the RUNNING run with ``tags`` is held by a live process elsewhere:
    on this host one whose pid and start time still match, on another host one whose last
    write is less than ``stale_s`` old."""
    parts = tags.get(HOLDER_TAG, "").split()
    if len(parts) != 3 or " ".join(parts) == holder():
        return
    host, pid, start = parts
    if host == socket.gethostname():
        if pid.isdigit() and process_start(int(pid)) == start:
            raise CellBusy(f"{what} is being trained by process {pid} on this host")
        return
    try:
        beat = float(tags.get(HEARTBEAT_TAG, "0"))
    except ValueError:
        return
    if not math.isfinite(beat):  # damaged, as a tag that is not a number at all
        return
    silent = (now or time.time()) - beat
    if silent < stale_s:
        # a heartbeat ahead of this host's clock (clock skew between hosts) is waited for
        # until it is stale_s in the past, as any other
        last = (
            f"last write {silent / 60:.0f} min ago"
            if silent >= 0
            else f"last write dated {-silent / 60:.0f} min ahead of this host's clock"
        )
        raise CellBusy(
            f"{what} is being trained by process {pid} on host {host} ({last}; taken over "
            f"after {stale_s / 60:.0f} min of silence)"
        )
