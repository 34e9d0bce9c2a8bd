"""Run directories: resolved config, per-node event logs and ground truth, as CSV.

CSV so a researcher opens them without our code. Rows are written whole: a
writer flushes only complete lines, so a killed process leaves every completed
record readable (at worst the last buffered rows are missing, never half a row).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import tomli_w

from wiremote.sim.simulator import SimResult


class CsvLog:
    """Append-only CSV with whole-line writes (os.write of complete lines)."""

    def __init__(self, path: str | Path, columns: tuple[str, ...], flush_rows: int = 256):
        self.path = Path(path)
        self.columns = columns
        self.flush_rows = flush_rows
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._pending: list[str] = [",".join(columns) + "\n"]
        self.flush()

    def write(self, row) -> None:
        self._pending.append(",".join(_cell(v) for v in row) + "\n")
        if len(self._pending) >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            data = "".join(self._pending).encode()
            self._pending = []
            while data:
                written = os.write(self._fd, data)
                data = data[written:]

    def close(self) -> None:
        self.flush()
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
    by_type: dict[Any, list[Any]] = {}  # by event type, a NamedTuple class
    for event in events:
        by_type.setdefault(type(event), []).append(event)
    for kind, rows in by_type.items():
        with CsvLog(directory / f"{node}.{kind.__name__}.csv", kind._fields, flush_rows=4096) as log:
            for row in rows:
                log.write(row)


def write_sim_run(out: str | Path, result: SimResult, summary: dict) -> Path:
    directory = Path(out)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "config.toml").write_text(tomli_w.dumps(result.config.as_tree()))
    truth = result.truth
    columns = tuple(truth)
    with CsvLog(directory / "ground_truth.csv", columns, flush_rows=4096) as log:
        for row in zip(*(truth[c].tolist() for c in columns), strict=True):
            log.write(row)
    for node, events in result.events.items():
        write_events(directory, node, events)
    with CsvLog(directory / "links.csv", ("link", "kind", "sent_ns", "released_ns"), flush_rows=4096) as log:
        for name, record in result.links.items():
            for kind, sent, released in zip(record.kind, record.sent_ns, record.released_ns, strict=True):
                log.write((name, kind, sent, released))
    (directory / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    return directory
