"""The ``agentvln`` command line (``cli/`` -> ``agentvln.cli``)."""
