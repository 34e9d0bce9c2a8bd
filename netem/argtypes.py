"""The command line's argument types, without the proxy: bounded numbers and one-line errors.

Kept apart from `netem.cli` so that a command that needs only these (`wiremote sim`) does not
import asyncio and the proxy at start.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import NoReturn

__all__ = ["EXIT_USAGE", "MAX_HOST_CHARS", "bounded_float", "bounded_int", "check_address", "one_line_errors"]

EXIT_USAGE = 2
MAX_HOST_CHARS = 253  # the longest name DNS can carry


def bounded_int(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: a decimal integer in [low, high]."""

    def parse(text: str) -> int:
        stripped = text.strip()
        digits = stripped.removeprefix("-")
        if not (digits.isascii() and digits.isdigit()) or len(digits) > 30:
            raise argparse.ArgumentTypeError(f"expected an integer, got {_shown(text)}")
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
            raise argparse.ArgumentTypeError(f"expected a number, got {_shown(text)}") from None
        above = value > low if low_open else value >= low
        # A subnormal (1e-320) passes a bound of 0 but its inverse, a period, overflows to inf.
        subnormal = value != 0 and abs(value) < sys.float_info.min
        if not (math.isfinite(value) and above and value <= high) or subnormal:
            bounds = f"{'(' if low_open else '['}{low:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"expected a number in {bounds}, got {_shown(text)}")
        return value

    return parse


def _shown(text: str, limit: int = 60) -> str:
    """`text` quoted for an error message, cut short: a 5000-character argument is not echoed whole."""
    shown = repr(text)
    return shown if len(shown) <= limit else shown[:limit] + "…"


def check_address(text: str) -> None:
    """Refuse the HOST:PORT texts a socket cannot use though they look right; ValueError, one line.

    A port must be ASCII digits (`str.isdigit` also takes `٣٣`, which int() reads as 33), and a
    host a name the resolver can encode: at most MAX_HOST_CHARS, no label over 63 characters, no
    empty label, no control character (socket calls encode it with the `idna` codec, which raises
    UnicodeError, at bind or connect time, for anything else)."""
    host, sep, port = text.rpartition(":")
    if sep and not port.isascii():
        raise ValueError(f"expected HOST:PORT with a port of ASCII digits, got {_shown(text)}")
    host = host.strip("[]")
    if len(host) > MAX_HOST_CHARS:
        raise ValueError(f"a host name of {len(host)} characters, at most {MAX_HOST_CHARS}: {_shown(text)}")
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in host):
        raise ValueError(f"a control character in the host name: {_shown(text)}")
    try:
        host.encode("idna")
    except UnicodeError:
        raise ValueError(
            f"not a host name (an empty label or one over 63 characters): {_shown(text)}"
        ) from None


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make `parser` report bad arguments on one stderr line (exit 2), not usage + error."""

    def error(message: str) -> NoReturn:
        parser.exit(EXIT_USAGE, f"{parser.prog}: {message} (see --help)\n")

    parser.error = error  # type: ignore[method-assign]  # argparse offers no hook but overriding error
    return parser
