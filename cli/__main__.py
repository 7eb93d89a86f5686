"""``python -m agentvln.cli``: the same as the ``agentvln`` command."""

from agentvln.cli.main import app

app()
