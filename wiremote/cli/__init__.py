# PYTHON_ARGCOMPLETE_OK
"""The `wiremote` command line: one console script, a subcommand per job; the one layer that ties
the services in.
"""

from wiremote.cli.main import main

__all__ = ["main"]
