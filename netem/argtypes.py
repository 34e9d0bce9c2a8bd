"""The command line's argument types, without the proxy: bounded numbers and one-line errors.

Kept apart from `netem.cli` so that a command that needs only these (`wiremote sim`) does not
import asyncio and the proxy at start.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

__all__ = ["EXIT_USAGE", "bounded_float", "bounded_int", "one_line_errors"]

EXIT_USAGE = 2


def bounded_int(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: a decimal integer in [low, high]."""

    def parse(text: str) -> int:
        stripped = text.strip()
        digits = stripped.removeprefix("-")
        if not (digits.isascii() and digits.isdigit()) or len(digits) > 30:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
        value = int(stripped)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected an integer in [{low}, {high}], got {text!r}")
        return value

    return parse


def bounded_float(low: float, high: float, low_open: bool = True) -> Callable[[str], float]:
    """An argparse type: a finite number in (low, high] (or [low, high]), ASCII decimal; never NaN or inf."""

    def parse(text: str) -> float:
        try:
            if not text.isascii() or "_" in text:  # float() also takes ١٢, full-width digits and 1_0
                raise ValueError(text)
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        above = value > low if low_open else value >= low
        if not (math.isfinite(value) and above and value <= high):
            bounds = f"{'(' if low_open else '['}{low:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"expected a number in {bounds}, got {text!r}")
        return value

    return parse


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make `parser` report bad arguments on one stderr line (exit 2), not usage + error."""

    def error(message: str) -> NoReturn:
        parser.exit(EXIT_USAGE, f"{parser.prog}: {message} (see --help)\n")

    parser.error = error  # type: ignore[method-assign]  # argparse offers no hook but overriding error
    return parser
