"""A server run in a process group of its own, stopped whole."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time

import typer

from pongexp.config import ConfigError
from pongexp.runtime import interrupted_status, stop_signals


def check_port_free(port: int, host: str = "127.0.0.1") -> None:
    """Raise ConfigError if a server already listens on ``host:port``. Bound as the server
    binds it (SO_REUSEADDR): a port left in TIME_WAIT is free."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            raise ConfigError(
                f"--port {port}: {host}:{port} is in use ({e.strerror}); give another --port"
            ) from None


def serve_until_stopped(
    cmd: list[str], grace_s: float = 15.0, env: dict[str, str] | None = None
) -> None:
    """Run the server ``cmd`` (in environment ``env``, default this one's) in a process group
    of its own until it exits or this process gets Ctrl-C or SIGTERM; then the whole group
    (the server's workers and any job runner too) is stopped, so nothing keeps holding its
    port."""
    sys.stdout.flush()
    proc = subprocess.Popen(cmd, start_new_session=True, env=env)
    code = 0
    try:
        with stop_signals():
            code = proc.wait()
    except KeyboardInterrupt as e:
        code = interrupted_status(e)
    finally:
        _stop_group(proc, grace_s)
    if code:
        raise typer.Exit(code if code > 0 else 128 - code)


def _stop_group(proc, grace_s: float) -> None:
    """SIGTERM to ``proc``'s process group, SIGKILL to what is left of it after ``grace_s``."""
    group = proc.pid
    with contextlib.suppress(ProcessLookupError):
        os.killpg(group, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        proc.poll()  # reap the server itself
        try:
            os.killpg(group, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(group, signal.SIGKILL)
    proc.wait()
