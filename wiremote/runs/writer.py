"""Run directories: resolved config, per-node event logs and ground truth, as CSV.

CSV so a researcher opens them without our code. Rows are written whole: a
writer flushes only complete lines, each flush in one os.write, so a killed process
leaves every completed record readable (at worst the last buffered rows are missing,
never half a row). A write that fails or falls short (a full disk) is cut back to the
last whole line and the log stops: it raises LogWriteError once, then drops rows.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from wiremote.runs import layout
from wiremote.sim.simulator import SimResult

__all__ = [
    "CsvLog",
    "write_events",
    "write_facts",
    "write_result",
    "write_sim_run",
]


def finite(value: Any) -> Any:
    """`value` with every non-finite float (NaN, ±inf: an overflowed metric) as None, numpy scalars
    and arrays as Python values: what JSON can carry."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    if isinstance(value, tuple):
        return tuple(finite(v) for v in value)
    if isinstance(value, np.ndarray):
        return finite(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_text(value: Any, indent: int | None = None) -> str:
    """The JSON of a summary or report, as printed (`--json`) and written (result.json, soak.json,
    sweep.json): non-finite numbers are null, so the text is always valid JSON (never NaN)."""
    return json.dumps(finite(value), indent=indent, allow_nan=False)


class LogWriteError(OSError):
    """A log could not be written (full disk, I/O error): it was cut back to whole lines and stopped."""


class CsvLog:
    """Append-only CSV with whole-line writes: each flush is one os.write of complete lines.

    On a failed or short write the file is truncated back to its last whole line, the log
    stops (`failed` holds the reason; later rows are dropped) and LogWriteError is raised once.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], flush_rows: int = 256):
        self.path = Path(path)
        self.columns = columns
        self.flush_rows = flush_rows
        self.failed: str | None = None
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._size = 0  # bytes of whole lines in the file
        self._pending: list[str] = [",".join(columns) + "\n"]
        self.flush()

    def write(self, row) -> None:
        if self.failed is not None:
            return
        self._pending.append(",".join(_cell(v) for v in row) + "\n")
        if len(self._pending) >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if not self._pending or self.failed is not None:
            return
        data = "".join(self._pending).encode()
        self._pending = []
        try:
            written = os.write(self._fd, data)
        except OSError as e:
            self._stop(e.strerror or str(e))
        else:
            if written == len(data):
                self._size += written
            else:  # what a full disk does: part of the data, then ENOSPC on the next write
                self._stop(f"short write ({written} of {len(data)} bytes){self._full(len(data) - written)}")

    def _full(self, missing_bytes: int) -> str:
        """': No space left on device' if the file system has no room for what a short write left
        out (the reason the next write would give), else ''."""
        try:
            fs = os.fstatvfs(self._fd)
        except OSError:
            return ""
        return f": {os.strerror(errno.ENOSPC)}" if fs.f_bavail * fs.f_frsize < missing_bytes else ""

    def _stop(self, reason: str) -> None:
        self.failed = reason
        # A short write may have left part of a line: cut back to the whole ones.
        with contextlib.suppress(OSError):
            os.ftruncate(self._fd, self._size)
        raise LogWriteError(f"{self.path}: {reason}; logging stopped")

    def close(self) -> None:
        try:
            self.flush()
        finally:
            os.close(self._fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cell(value) -> str:
    if isinstance(value, float):
        return repr(value)
    text = str(value)
    if any(c in text for c in ',"\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def write_events(directory: Path, node: str, events: list) -> None:
    """A node's events, one CSV per event type (`<node>.<Event>.csv`)."""
    by_type: dict[Any, list[Any]] = {}  # by event type, a NamedTuple class
    for event in events:
        by_type.setdefault(type(event), []).append(event)
    for kind, rows in by_type.items():
        with CsvLog(directory / layout.node_file(node, kind.__name__), kind._fields, flush_rows=4096) as log:
            for row in rows:
                log.write(row)


def write_facts(directory: str | Path, fresh: bool = False, **facts) -> dict:
    """Add facts about the run to its run.json (created if missing, or `fresh`: replaced, for a new
    run in a directory used before); the facts now recorded."""
    path = Path(directory) / layout.RUN_FACTS
    recorded = json.loads(path.read_text()) if path.exists() and not fresh else {}
    recorded.update(facts)
    # Whole file at once, renamed into place: a kill leaves the old facts or the new, never half.
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json_text(recorded, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return recorded


def write_result(directory: str | Path, summary: dict) -> None:
    """The run's summary, the `--json` object, as result.json (whole, renamed into place)."""
    path = Path(directory) / layout.RESULT
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json_text(summary, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_sim_run(out: str | Path, result: SimResult, summary: dict, mcap: bool = True) -> Path:
    """A simulated run's directory: config, ground truth, events, datagrams, facts, (unless not
    `mcap`) run.mcap, and the summary last, so that a result.json says the run is all there.

    On a write that fails (a full disk, a read-only directory: OSError) every file this call wrote
    is removed before the error goes on: the run is in memory and made again in seconds, and a
    half-written directory would pass for a run (and refuse the next `sim --out` without --force)."""
    directory = Path(out)
    directory.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def path(name: str) -> Path:
        written.append(directory / name)
        return directory / name

    try:
        path(layout.CONFIG).write_text(tomli_w.dumps(result.config.as_tree()))
        truth = result.truth
        columns = layout.SIM_TRUTH_COLUMNS
        with CsvLog(path(layout.GROUND_TRUTH), columns, flush_rows=4096) as log:
            for row in zip(*(truth[c].tolist() for c in columns), strict=True):
                log.write(row)
        for node, events in result.events.items():
            for event_type in {type(event) for event in events}:
                written.append(directory / layout.node_file(node, event_type.__name__))
            write_events(directory, node, events)
        with CsvLog(path(layout.LINKS), layout.LINKS_COLUMNS, flush_rows=4096) as log:
            for name, record in result.links.items():
                for kind, sent, released in zip(record.kind, record.sent_ns, record.released_ns, strict=True):
                    log.write((name, kind, sent, released))
        with CsvLog(path(layout.LINK_DROPS), layout.LINK_DROPS_COLUMNS) as log:
            for name, record in result.links.items():
                for reason, count in record.dropped.items():
                    log.write((name, reason, count))
        written.append(directory / layout.RUN_FACTS)
        write_facts(directory, fresh=True, mode="sim", wall_s=result.wall_s)
        if mcap:
            from wiremote.runs.mcap_log import write_mcap
            from wiremote.runs.reader import from_sim

            write_mcap(from_sim(result), path(layout.MCAP))
        written.append(directory / layout.RESULT)
        write_result(directory, summary)
    except BaseException:
        for made in written:
            with contextlib.suppress(OSError):
                made.unlink()
        raise
    return directory
