"""The ``pongexp`` command line: the commands (``commands``), their shared options
(``options``), user errors as one line (``errors``) and ``pongexp ui``'s server (``serve``)."""

from pongexp.cli.commands import app

__all__ = ["app"]
