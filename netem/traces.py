"""Read measured delay series for `trace FILE`, `service trace FILE` and
`distribution empirical FILE`.

Formats, detected from the content:

- CSV (or whitespace/semicolon separated) `t_s,delay_ms`, with optional header
  lines and `#` comments; what `wiremote measure --out` writes.
- one column of delays in ms: samples taken back to back, so sample i was sent at
  the running sum of the delays before it (or at i * interval when given).
- the text output of `ping`: `time=4.92 ms`; the time axis is ping -D's
  `[epoch]` prefix when present, else icmp_seq * interval (default 1 s, ping's).
- JSON lines with `timestamp` (receive, ns) and `payload.src_timestamp_ns` (send,
  ns), as the shipyard Wi-Fi logs: one-way delay = timestamp - src_timestamp_ns.
  Negative delays (imperfect clock sync) are kept here; the link model clips
  every delay at 0, as netem sends a packet with a delay in the past at once.

Loading reads a file, so results are cached by path (the last `CACHED_FILES` files, each
read again when its size or mtime changes); the rest of `netem` stays free of I/O.
Every file `netem` reads goes through
`read_bounded_bytes`: regular files only (a FIFO would block the proxy's event
loop, `/dev/zero` would never end), checked with `os.stat` before opening and
opened with O_NONBLOCK, at most `MAX_INPUT_BYTES`, not empty; a failure is one
line naming the file.
"""

from __future__ import annotations

import json
import os
import re
import stat
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# The largest file netem reads (a trace of a day at 1 kHz is about 20 MiB).
MAX_INPUT_BYTES = 64 << 20
# The largest delay of a series is a profile's largest time (netem.profile.MAX_TIME_MS, an hour,
# not imported: profile imports this module; a 1e300 ms delay overflowed the nanosecond clock),
# and the longest series a year of samples.
MAX_DELAY_MS = 3_600_000.0
MAX_SPAN_S = 366 * 86_400.0


# Every character str.splitlines() breaks a line at (and NUL): a message holding a user's text
# (a file name, a config key) shows them escaped, so it stays the one line it is meant to be.
_LINE_BREAKS = str.maketrans({c: repr(c)[1:-1] for c in "\0\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})


def one_line(text: str) -> str:
    """`text` with every line break (and NUL) escaped, as `repr` would: one line, whatever it holds."""
    return text.translate(_LINE_BREAKS)


class TraceError(ValueError):
    """A delay series that cannot be read."""


class InputFileError(TraceError):
    """A file that is not a readable, bounded, non-empty regular file; its message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def read_bounded_bytes(path: str, max_bytes: int | None = None) -> bytes:
    """The content of the regular file `path`; raises InputFileError with one line.

    Never blocks and never reads more than `max_bytes` (default MAX_INPUT_BYTES)
    plus one byte to tell it is over."""
    if max_bytes is None:
        max_bytes = MAX_INPUT_BYTES
    try:
        st = os.stat(path)
    except (OSError, ValueError) as err:  # ValueError: a NUL in the name
        raise InputFileError(f"cannot read {path}: {getattr(err, 'strerror', None) or err}") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(f"cannot read {path}: {_kind(st.st_mode)}, expected a regular file")
    if st.st_size > max_bytes:
        raise InputFileError(f"cannot read {path}: {st.st_size} bytes, over the {max_bytes}-byte limit")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise InputFileError(f"cannot read {path}: {err.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # replaced between stat and open
            raise InputFileError(f"cannot read {path}: not a regular file")
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as err:
        raise InputFileError(f"cannot read {path}: {err.strerror}") from None
    finally:
        os.close(fd)
    if total > max_bytes:
        raise InputFileError(f"cannot read {path}: over the {max_bytes}-byte limit")
    if total == 0:
        raise InputFileError(f"cannot read {path}: the file is empty")
    return b"".join(chunks)


def read_bounded_text(path: str, max_bytes: int | None = None) -> str:
    """`read_bounded_bytes` as text; binary content (a NUL byte) is refused."""
    data = read_bounded_bytes(path, max_bytes)
    if b"\0" in data:
        raise InputFileError(f"cannot read {path}: binary content, expected text")
    return data.decode("utf-8", errors="replace")


@dataclass(frozen=True, eq=False)
class DelaySeries:
    """Delays (ms) at send times (s, from 0), sorted by time."""

    t_s: NDArray[np.float64]
    delay_ms: NDArray[np.float64]
    duration_s: float  # length of one replay period
    source: str

    def __len__(self) -> int:
        return int(self.delay_ms.size)


_PING_TIME = re.compile(r"time[=<]\s*([0-9.]+)\s*ms")
_PING_STAMP = re.compile(r"^\[([0-9.]+)\]")
_PING_SEQ = re.compile(r"icmp_seq=(\d+)", re.ASCII)  # ASCII digits only: int() also reads ٣
_SPLIT = re.compile(r"[,;\s]+")

# By (absolute path, interval), the version read (size, mtime) beside it: a file changed on disk
# is read again and replaces its old series, so rewriting one file does not pile up its versions.
# The least recently used beyond CACHED_FILES is dropped (a series can be over 100 MB; a model
# using it keeps its own reference).
CACHED_FILES = 8
_CACHE: OrderedDict[tuple[str, float | None], tuple[int, int, DelaySeries]] = OrderedDict()
_CACHE_LOCK = threading.Lock()  # loads run on the event loop and on the control API's worker


def load_delay_series(path: str, interval_ms: float | None = None) -> DelaySeries:
    """The delay series in file `path` (cached); raises TraceError with one line."""
    try:
        st = os.stat(path)
    except (OSError, ValueError) as err:
        raise TraceError(f"cannot read {path}: {getattr(err, 'strerror', None) or err}") from None
    key = (os.path.abspath(path), interval_ms)
    with _CACHE_LOCK:
        cached = _CACHE.get(key)
        if cached is not None and cached[:2] == (st.st_size, st.st_mtime_ns):
            _CACHE.move_to_end(key)
            return cached[2]
    text = read_bounded_text(path)
    try:
        series = parse_delay_series(text, interval_ms=interval_ms, source=path)
    except TraceError:
        raise
    except (ValueError, ArithmeticError, RecursionError, TypeError, MemoryError) as err:
        raise TraceError(f"{path}: not a delay series ({type(err).__name__})") from None
    with _CACHE_LOCK:
        _CACHE[key] = (st.st_size, st.st_mtime_ns, series)
        _CACHE.move_to_end(key)
        while len(_CACHE) > CACHED_FILES:
            _CACHE.popitem(last=False)
    return series


def parse_delay_series(text: str, interval_ms: float | None = None, source: str = "<text>") -> DelaySeries:
    """The delay series in a text (ping output, CSV, JSON or bare delays in ms); raises TraceError."""
    lines = [line.strip() for line in text.splitlines()]
    lines = [line for line in lines if line and not line.startswith("#")]
    if not lines:
        raise TraceError(f"{source}: no samples")
    if lines[0].startswith("{"):
        t, d = _parse_json_lines(lines, source)
    elif any(_PING_TIME.search(line) for line in lines[:50]):
        t, d = _parse_ping(lines, interval_ms)
    else:
        t, d = _parse_columns(lines, interval_ms, source)
    if d.size == 0:
        raise TraceError(f"{source}: no samples")
    if not np.all(np.isfinite(d)) or not np.all(np.isfinite(t)):
        raise TraceError(f"{source}: non-finite values")
    worst = int(np.argmax(np.abs(d)))
    if abs(d[worst]) > MAX_DELAY_MS:
        raise TraceError(
            f"{source}: a delay of {d[worst]:g} ms, over the bound of {MAX_DELAY_MS:g} ms (an hour)"
        )
    order = np.argsort(t, kind="stable")
    t, d = t[order], d[order]
    t = t - t[0]
    if t[-1] > MAX_SPAN_S:
        raise TraceError(f"{source}: samples over {t[-1]:g} s, over the bound of {MAX_SPAN_S:g} s (a year)")
    if t.size > 1:
        step = float(np.median(np.diff(t)))
        duration = float(t[-1]) + (step if step > 0 else 1e-3)
    else:
        duration = max(float(d[0]) / 1e3, 1e-3)
    return DelaySeries(t_s=t, delay_ms=d, duration_s=duration, source=source)


def _parse_json_lines(lines: list[str], source: str) -> tuple[np.ndarray, np.ndarray]:
    sent, received = [], []
    for n, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
            sent.append(_ns(record["payload"]["src_timestamp_ns"]))
            received.append(_ns(record["timestamp"]))
        except (ValueError, KeyError, TypeError, RecursionError):
            raise TraceError(f"{source}:{n}: expected timestamp and payload.src_timestamp_ns") from None
    sent_ns = np.array(sent, dtype=np.int64)
    owd_ms = (np.array(received, dtype=np.int64) - sent_ns) / 1e6
    return (sent_ns - sent_ns.min()) / 1e9, owd_ms


def _ns(value: object) -> int:
    """A timestamp in ns: a JSON integer (or a string of ASCII digits) within int64."""
    if isinstance(value, str) and value.isascii() and value.strip().lstrip("-").isdigit():
        value = int(value)
    if type(value) is not int or not -(2**63) <= value < 2**63:
        raise ValueError(value)
    return value


def _parse_ping(lines: list[str], interval_ms: float | None) -> tuple[np.ndarray, np.ndarray]:
    step_s = (interval_ms if interval_ms is not None else 1000.0) / 1e3
    times, delays = [], []
    for line in lines:
        m = _PING_TIME.search(line)
        if not m:
            continue
        delays.append(float(m.group(1)))
        stamp = _PING_STAMP.match(line)
        seq = _PING_SEQ.search(line)
        if stamp and interval_ms is None:
            times.append(float(stamp.group(1)))
        elif seq:
            times.append(int(seq.group(1)) * step_s)
        else:
            times.append(len(delays) * step_s)
    return np.array(times, dtype=float), np.array(delays, dtype=float)


# A decimal number of ASCII digits: float() also reads `١٢`, full-width digits and `1_0`.
_DECIMAL = re.compile(
    r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)", re.ASCII | re.IGNORECASE
)


def _number(text: str) -> float:
    if not _DECIMAL.fullmatch(text):
        raise ValueError(text)
    return float(text)


def _parse_columns(lines: list[str], interval_ms: float | None, source: str) -> tuple[np.ndarray, np.ndarray]:
    rows: list[list[float]] = []
    for n, line in enumerate(lines, 1):
        if any(c.isdigit() and not c.isascii() for c in line):  # not a header: a number, misread
            raise TraceError(f"{source}:{n}: a digit that is not ASCII in {line[:80]!r}")
        fields = [f for f in _SPLIT.split(line) if f]
        try:
            values = [_number(f) for f in fields]
        except ValueError:
            if not rows:
                continue  # header
            raise TraceError(f"{source}:{n}: not a number in {line!r}") from None
        if rows and len(values) != len(rows[0]):
            raise TraceError(f"{source}:{n}: expected {len(rows[0])} columns")
        rows.append(values)
    if not rows:
        raise TraceError(f"{source}: no numeric rows")
    data = np.array(rows, dtype=float)
    if data.shape[1] == 1:
        d = data[:, 0]
        if interval_ms is not None:
            t = np.arange(d.size) * (interval_ms / 1e3)
        else:
            # back-to-back samples: each was sent when the previous one returned
            t = np.concatenate(([0.0], np.cumsum(d[:-1]))) / 1e3
        return t, d
    if interval_ms is not None:
        return np.arange(data.shape[0]) * (interval_ms / 1e3), data[:, 1]
    return data[:, 0], data[:, 1]
