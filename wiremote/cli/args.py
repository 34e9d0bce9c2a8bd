"""The values of the `wiremote` command line itself, bounded where argparse parses them.

Every number is an ASCII decimal within its range (never NaN, inf, `١٢` or a full-width digit),
every run directory given with --out is a directory or nothing yet, and every parse error is one
stderr line and exit status 2 (netem's `one_line_errors`, on every subcommand).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from typing import Any

from netem.argtypes import bounded_float, bounded_int, one_line_errors
from wiremote.config.schema import DAY_S, INT64_MAX
from wiremote.runs.lock import shown

__all__ = [
    "BOUNDED",
    "DURATION_S",
    "JOBS",
    "REPEATS",
    "SEED",
    "bound_numbers",
    "one_line_errors",
    "out_dir",
]

# Parallel worker processes of a sweep or map: four per CPU at most. Each is a whole interpreter,
# so more than the cores can run costs memory and gains nothing (--jobs 1024 forked 1024).
MAX_JOBS_PER_CPU = 4
MAX_JOBS = MAX_JOBS_PER_CPU * (os.cpu_count() or 1)
MAX_SPIN_US = 1_000_000  # a robot tick's busy-wait: at most its longest period (robot.tick_ms ≤ 1 s)

SEED = bounded_int(0, INT64_MAX)  # as the `seed` key
DURATION_S = bounded_float(0.0, DAY_S)  # as the `duration_s` key: (0, a day]


def REPEATS(text: str) -> int:  # noqa: N802  # an argparse type, named as the others
    """An argparse type: runs per cell, 1 to the sweep's MAX_REPEATS (looked up on use: the sweep's
    module is imported only by the commands that sweep, not by every start of the command line)."""
    from wiremote.analysis.sweep import MAX_REPEATS

    return bounded_int(1, MAX_REPEATS)(text)


JOBS = bounded_int(1, MAX_JOBS)
WAIT_S = bounded_float(0.0, DAY_S)  # collect --timeout: (0, a day]
AGE_S = bounded_float(0.0, DAY_S, low_open=False)  # collect --since-s: [0, a day]

# Every number option of a `wiremote` subcommand, by its argparse dest: the type that bounds it.
# The services declare theirs with a plain int or float; the command line replaces those here,
# and a test checks that no subcommand is left with an unbounded one.
BOUNDED: dict[str, Callable[[str], Any]] = {
    "seed": SEED,
    "duration": DURATION_S,
    "repeats": REPEATS,
    "jobs": JOBS,
    "timeout": WAIT_S,
    "since_s": AGE_S,
    "epoch": bounded_int(0, INT64_MAX),
    "spin_us": bounded_int(0, MAX_SPIN_US),
}


def out_dir(text: str) -> str:
    """An argparse type: a run or sweep directory, which may not exist yet but is no file, and a
    path the system can name (not empty, no NUL, no name beyond the file system's limits)."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path: give the directory to write")
    if "\0" in text:
        raise argparse.ArgumentTypeError(f"{text!r}: not a path (a NUL in the name)")
    try:
        os.lstat(text)
    except (FileNotFoundError, NotADirectoryError):
        pass  # not there yet (or under a file: said below)
    except OSError as e:  # a name too long, a loop of links: known now, not after the whole run
        raise argparse.ArgumentTypeError(f"{shown(text)}: {e.strerror or e}") from None
    if os.path.lexists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} exists and is not a directory")
    ancestor = os.path.dirname(os.path.abspath(text))
    while not os.path.lexists(ancestor):
        ancestor = os.path.dirname(ancestor)
    if not os.path.isdir(ancestor):
        raise argparse.ArgumentTypeError(f"{text}: {ancestor} is not a directory")
    return text


def bound_numbers(parser: argparse.ArgumentParser) -> None:
    """Give each number option of `parser` its bounded type (BOUNDED), and one-line errors."""
    for action in parser._actions:
        if action.type in (int, float) and action.dest in BOUNDED:
            action.type = BOUNDED[action.dest]
    one_line_errors(parser)
