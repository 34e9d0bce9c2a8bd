# PYTHON_ARGCOMPLETE_OK
"""The `wiremote` command line: one console script, a subcommand per job; the one layer that ties
the services in.
"""

import os
import sys

# Before numpy is imported: the command line's linear algebra is small (the slip fit's least
# squares, a few unknowns), which BLAS runs on one thread anyway; its idle worker threads only
# spin after each call, CPU taken from the simulation on a shared machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """The console script: wiremote.cli.main.main, except that `wiremote --version` is answered
    before the command line's modules are imported (numpy, the config schema, netem: ~0.4 s)."""
    args = sys.argv[1:] if argv is None else argv
    if args == ["--version"] and "_ARGCOMPLETE" not in os.environ:
        from wiremote.cli.version import version

        print(f"wiremote {version()}")
        return 0
    from wiremote.cli.main import main as run

    return run(argv)
