"""``python -m pongexp.cli``: the command line, as the local workers start it."""

from pongexp.cli import app

app()
