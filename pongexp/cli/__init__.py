"""The ``pongexp`` command line: the app (``app``), its commands (``commands``: train, tune,
test; ``store_commands``: export, import, ui; ``tool_commands``: bench, config), their shared
options (``options``), user errors as one line (``errors``) and ``pongexp ui``'s server
(``serve``)."""

# registered in this order, the order of ``pongexp --help``
from pongexp.cli import commands, store_commands, tool_commands  # noqa: F401
from pongexp.cli.app import app

__all__ = ["app"]
