"""The user-fixable errors of the command line, each as one line ``error: ...`` and exit
status 2; an interrupt as one line and 128 + the signal's number."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import Any

import typer

from pongexp.config import ConfigError
from pongexp.runtime import interrupted_status
from pongexp.tracking.cell_lock import CellBusy
from pongexp.tracking.checkpoint import CheckpointError

USER_ERRORS: tuple[type[Exception], ...] = (ConfigError, CheckpointError, CellBusy)


# the other errors a user can fix, by module: only a module that was imported can have raised
# its error, so they are looked up, not imported (the registry alone would load torch, seconds
# before a one-line error about a config value)
LAZY_USER_ERRORS = {
    "pongexp.archive.read": "ArchiveError",
    "pongexp.tracking.policy_files": "ModelLoadError",
    "pongexp.report.models": "ReportError",
    "pongexp.tracking.store": "TrackingError",
    "pongexp.campaign.storage": "StorageError",
}


def _user_errors() -> tuple[type[Exception], ...]:
    loaded = [getattr(sys.modules[m], e) for m, e in LAZY_USER_ERRORS.items() if m in sys.modules]
    return (*USER_ERRORS, *loaded)


CHECKPOINT_KEPT = "progress up to the last checkpoint is kept"


def one_line_errors(fn: Callable | None = None, *, interrupted: str = CHECKPOINT_KEPT):
    """Turn the user-fixable errors into one line on stderr and exit status 2; an interrupt
    into ``interrupted: ...`` (what a training command keeps, unless the command says what
    it leaves: ``@one_line_errors(interrupted=...)``)."""
    if fn is None:
        return lambda f: one_line_errors(f, interrupted=interrupted)

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any):
        try:
            return fn(*args, **kwargs)
        except _user_errors() as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM in a training run (Terminated)
            typer.echo(f"interrupted: {interrupted}", err=True)
            raise typer.Exit(interrupted_status(e)) from None

    return wrapper
