"""The one reader of run directories — simulated (`wiremote sim --out`), real-time (`wiremote run`,
`collect`, `soak`) — and of sweep directories.

Everything here reads the files a run leaves behind (wiremote.runs.layout), nothing else, so a
run made on another machine or killed half-way reads the same. CSV columns are found by their
header name. A torn last line (no newline: the writer was killed mid-line) is left out; a missing
file is an empty table; anything else that is not what the writer writes — a short row in the
middle, a cell that is not a number — raises one RunDirectoryError naming the file, the line and
the column.

Times in a RunData are true times from the run's start: the simulator's virtual time, or for a
real-time run the host's monotonic clock from the start (`go_ns` in run.json). Each datagram sent
in the measured window is matched with its first arrival by (stream, seq) — and the sender's
timestamp, which tells a restarted sender's incarnations apart — and every node's clock is turned
into true time with the offset and drift the run injected into it (`build.clock_spec`). Whether a
datagram was delivered, lost or still in flight at the end is decided here, once (LinkSeries),
for the summary, run.mcap and the figures.
"""

from __future__ import annotations

import csv
import io
import json
import math
import stat
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from netem.traces import InputFileError, one_line, read_bounded_bytes
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.config.schema import Config, ConfigError
from wiremote.nodes import events as ev
from wiremote.runs import layout
from wiremote.sim.simulator import SimResult
from wiremote.topology import LINK_OF, LINKS, NODES, WIRELESS_LINK

__all__ = [
    "IN_FLIGHT_MARGIN_NS",
    "IN_FLIGHT_NS",
    "LinkSeries",
    "RunData",
    "RunDirectoryError",
    "StreamEstimate",
    "SweepData",
    "Table",
    "check_sweep_meta",
    "closed_loop_window",
    "from_sim",
    "is_sweep",
    "read_run",
    "read_sweep",
    "read_table",
    "to_true_ns",
]

# A real-time run stops with datagrams still in flight, whose arrival after the stop was never
# logged. One that has not arrived is "in flight", neither delivered nor lost, if it was sent
# within the link's horizon before the end (LinkSeries.in_flight): the link's longest delay in the
# run plus IN_FLIGHT_MARGIN_NS (a delay a little longer than any seen), or IN_FLIGHT_NS when no
# datagram of the link arrived at all (no delay to go by). The horizon is kept tight because a
# datagram lost within it cannot be told from one in flight: a wider one would hide more losses
# (a 1 s horizon hid a sixth of a 6 s run's).
IN_FLIGHT_MARGIN_NS = 100_000_000
IN_FLIGHT_NS = 1_000_000_000
# The largest file read from a run directory, and the largest JSON file (run.json, result.json,
# <node>.stats.json). A table is held as Python text cells, about ten times its size in memory
# (a 200 MB CSV took 2.1 GB), so a table is at most 128 MiB: about 2.5 hours of a simulated
# run's ground truth (14 kB/s at 100 Hz ticks), far beyond a soak's default 10 minutes.
MAX_RUN_FILE_BYTES = 128 << 20
MAX_JSON_BYTES = 64 << 20
# No ground-truth value of a run comes near this (mm, mm/s, rad, s): a day at the fastest wheel
# speed is 1e8 mm. Beyond it (1e308, inf) the metrics' squares overflow.
MAX_TRUTH_VALUE = 1e12
INT64_LIMIT = 2**63  # run.json's times are int64 ns


class RunDirectoryError(ValueError):
    """Not a run directory, or one whose files are not what a run writes; one line, for the user."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


# --- tables ---------------------------------------------------------------------------------------


class Table:
    """One CSV file: its header and its rows of text cells; columns are taken by name."""

    def __init__(self, path: Path, columns: tuple[str, ...], rows: list[list[str]], first_line: int = 2):
        self.path = path
        self.columns = columns
        self.rows = rows
        self._first_line = first_line  # the file line of rows[0], for error messages

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def dicts(self) -> list[dict[str, str]]:
        """Each row as {column: text}."""
        return [dict(zip(self.columns, r, strict=True)) for r in self.rows]

    def cells(self, name: str) -> list[str]:
        """The text of one column."""
        try:
            i = self.columns.index(name)
        except ValueError:
            raise RunDirectoryError(
                f"{self.path}: no column {name!r} (has {', '.join(self.columns)})"
            ) from None
        return [r[i] for r in self.rows]

    def column(self, name: str, kind: type = str) -> np.ndarray:
        """One column as an array of `kind` (int → int64, float → float64, str → text)."""
        cells = self.cells(name)
        if kind is str:
            return np.array(cells, dtype=str)
        try:
            joined = "".join(cells)  # int() and float() also read `١٢`, full-width digits and `1_0`
            if not joined.isascii() or "_" in joined:
                raise ValueError(name)
            values = [kind(c) for c in cells]
            return np.array(values, dtype=np.int64 if kind is int else np.float64)
        except OverflowError:  # an integer beyond int64
            line, bad = next((n, c) for n, c in enumerate(cells) if not -INT64_LIMIT <= int(c) < INT64_LIMIT)
            raise RunDirectoryError(
                f"{self.path}: line {line + self._first_line}, column {name}: beyond 64 bits: {bad[:40]!r}"
            ) from None
        except ValueError:
            line, bad = next((n, c) for n, c in enumerate(cells) if not _parses(kind, c))
            raise RunDirectoryError(
                f"{self.path}: line {line + self._first_line}, column {name}: "
                f"not {'an integer' if kind is int else 'a number'}: {bad[:40]!r}"
            ) from None

    def extend(self, other: Table) -> None:
        """Append another file's rows (a restarted node's earlier incarnation); same header."""
        if other.columns != self.columns and other.rows:
            raise RunDirectoryError(f"{other.path}: header differs from {self.path}'s")
        self.rows += other.rows


def _parses(kind: type, cell: str) -> bool:
    if not cell.isascii() or "_" in cell:
        return False
    try:
        kind(cell)
    except ValueError:
        return False
    return True


def read_table(path: str | Path, columns: tuple[str, ...] = ()) -> Table:
    """The table in a CSV file. Missing: empty, with `columns`. Those `columns` must all be there."""
    path = Path(path)
    if not path.exists() or _is_empty_file(path):
        return Table(path, tuple(columns), [])
    text = read_text(path)
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # a torn last line: the writer died mid-line
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise RunDirectoryError(f"{path}: not CSV ({e})") from None
    if not rows:
        return Table(path, tuple(columns), [])
    header = tuple(rows[0])
    missing = [c for c in columns if c not in header]
    if missing:
        raise RunDirectoryError(f"{path}: no column {missing[0]!r} (has {', '.join(header)})")
    for n, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise RunDirectoryError(f"{path}: line {n + 2}: {len(row)} cells, the header has {len(header)}")
    return Table(path, header, rows[1:])


def _is_empty_file(path: Path) -> bool:
    try:
        st = path.stat()
    except OSError:
        return False  # read_text says why
    return stat.S_ISREG(st.st_mode) and st.st_size == 0


def read_text(path: str | Path, max_bytes: int = MAX_RUN_FILE_BYTES) -> str:
    """A file of a run or sweep directory as text: a regular file only, read bounded and without
    blocking, UTF-8 with no NUL byte; RunDirectoryError with one line naming the file."""
    try:
        data = read_bounded_bytes(str(path), max_bytes)
    except InputFileError as e:
        raise RunDirectoryError(str(e)) from None
    if b"\0" in data:
        raise RunDirectoryError(f"{path}: binary content, not what a run writes")
    try:
        return data.decode()
    except UnicodeDecodeError as e:
        raise RunDirectoryError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def read_json(path: str | Path, max_bytes: int = MAX_RUN_FILE_BYTES) -> dict | None:
    """The JSON object in a run or sweep directory's file; None for a torn one (not JSON: killed
    while it was written). RunDirectoryError for a file that is no JSON object at all."""
    text = read_text(path, max_bytes)
    try:
        value = json.loads(text)
    except ValueError:  # JSONDecodeError, or a number too long to convert
        return None
    except RecursionError:  # not torn: no writer nests a thousand levels deep
        raise RunDirectoryError(f"{path}: JSON nested too deeply, not what a run writes") from None
    if not isinstance(value, dict):
        raise RunDirectoryError(f"{path}: not a JSON object")
    return value


def _events_of(table: Table, kind: type) -> list:
    """The rows of a node's event table as the node's own records (wiremote.nodes.events)."""
    if not table.rows:
        return []
    hints = typing.get_type_hints(kind)
    columns = [table.column(f, hints[f]).tolist() for f in kind._fields]  # type: ignore[attr-defined]  # a NamedTuple class
    return [kind(*values) for values in zip(*columns, strict=True)]


# --- what a run is, in memory -----------------------------------------------------------------------


@dataclass
class LinkSeries:
    """The datagrams offered to one directed link in the measured window, in the order sent.

    The one place a datagram's fate is decided, for result.json, run.mcap and the figures alike:
    each is `delivered` (it arrived), `in_flight` (not arrived, but sent within `horizon_ns`
    before the window's end, so it may still have been on its way when the run stopped) or
    `lost` (not arrived, and sent earlier than that). Without a window end (simulated) the link
    model decided every datagram's fate when it was offered: none is in flight."""

    kind: np.ndarray  # message type of each datagram
    sent_ns: np.ndarray  # true send time, ns from the run's start (int64)
    released_ns: np.ndarray  # true arrival (release) time, ns from the run's start; −1: not arrived
    dropped: dict[str, int] = field(default_factory=dict)  # the link's drops by reason (simulated)
    end_ns: int | None = None  # the measured window's end from the start (real time); None: simulated

    @property
    def sent_s(self) -> np.ndarray:
        """True send time, s from the run's start."""
        return self.sent_ns * 1e-9

    @property
    def delay_ms(self) -> np.ndarray:
        """True one-way delay of each datagram; NaN: not delivered (lost or in flight)."""
        return np.where(self.released_ns >= 0, (self.released_ns - self.sent_ns) * 1e-6, np.nan)

    @property
    def delivered(self) -> np.ndarray:
        """Which datagrams arrived."""
        return self.released_ns >= 0

    @property
    def horizon_ns(self) -> int:
        """How long before the end a datagram that has not arrived counts as in flight: the link's
        longest delay in the run plus IN_FLIGHT_MARGIN_NS; IN_FLIGHT_NS if none arrived."""
        ok = self.delivered
        if not ok.any():
            return IN_FLIGHT_NS
        return int((self.released_ns[ok] - self.sent_ns[ok]).max()) + IN_FLIGHT_MARGIN_NS

    @property
    def in_flight(self) -> np.ndarray:
        """Which datagrams were still on their way at the window's end: not arrived, sent within
        horizon_ns before it. Neither delivered nor lost."""
        if self.end_ns is None:
            return np.zeros(len(self.sent_ns), dtype=bool)
        return ~self.delivered & (self.sent_ns > self.end_ns - self.horizon_ns)

    @property
    def lost(self) -> np.ndarray:
        """Which datagrams were lost: not arrived, and not in flight."""
        return ~self.delivered & ~self.in_flight

    def counts(self, keep: np.ndarray | None = None) -> dict[str, int]:
        """{datagrams, delivered, lost, in_flight} (of those `keep` selects): delivered + lost +
        in_flight = datagrams."""
        delivered, lost, in_flight = self.delivered, self.lost, self.in_flight
        if keep is not None:
            delivered, lost, in_flight = delivered[keep], lost[keep], in_flight[keep]
        return {
            "datagrams": len(delivered),
            "delivered": int(delivered.sum()),
            "lost": int(lost.sum()),
            "in_flight": int(in_flight.sum()),
        }


@dataclass
class StreamEstimate:
    """The wireless stream as its sender measured it, per datagram of the wireless link's LinkSeries:
    the send time in the sender's own clock, and the one-way delay through the sender's
    clock-synchronised estimate of the receiver's clock (NaN: lost, or no clock sample yet)."""

    sent_ns: np.ndarray  # the sender's clock
    delay_ms: np.ndarray


@dataclass(eq=False)
class RunData:
    """One run, read from its directory or converted from a SimResult: what the summary and the
    figures need, in true time from the run's start."""

    directory: Path | None
    mode: str  # sim | realtime | soak
    config: Config
    truth: dict[str, np.ndarray]  # per robot tick: t_s, x_mm, y_mm, theta_rad, cmd_*/actual wheel speeds
    links: dict[str, LinkSeries]
    facts: dict = field(default_factory=dict)  # run.json: wall_s, go_ns, end_ns, interrupted, …
    sender_estimate: StreamEstimate | None = None  # None: the true delays are the sender's (simulated)
    end_ns: int | None = None  # the measured window's end from the start; None: everything (simulated)
    event_lists: dict[str, list] | None = None  # in memory: node → its events, in its clock
    event_reader: Callable[[str, type], list] | None = None  # else read from the directory on demand
    summary: dict | None = None  # result.json or recomputed (set by wiremote.analysis)
    summary_source: str = ""
    label: str = ""
    _event_cache: dict = field(default_factory=dict, repr=False)

    @property
    def wall_s(self) -> float | None:
        """How long the run took on the wall clock, if it was recorded."""
        return self.facts.get("wall_s")

    def events(self, node: str, kind: type) -> list:
        """A node's events of one type (wiremote.nodes.events), in order, times in its clock."""
        if self.event_lists is not None:
            return [e for e in self.event_lists.get(node, ()) if type(e) is kind]
        key = (node, kind)
        if key not in self._event_cache:
            self._event_cache[key] = self.event_reader(node, kind) if self.event_reader else []
        return self._event_cache[key]

    def true_ns(self, node: str, local_ns) -> np.ndarray:
        """A node's clock readings as true times, ns from the run's start."""
        return to_true_ns(self.config, node, local_ns) - int(self.facts.get("go_ns", 0))

    def in_window(self, node: str, local_ns) -> np.ndarray:
        """Which of a node's clock readings fall inside the measured window (all, when simulated)."""
        local = np.asarray(local_ns, dtype=np.int64)
        if self.end_ns is None:
            return np.ones(len(local), dtype=bool)
        t = self.true_ns(node, local)
        return (t >= 0) & (t <= self.end_ns)

    @cached_property
    def slip(self) -> dict[str, np.ndarray] | None:
        """The learned slip model (SlipLearned events of the node that learns it), times in true s."""
        return self._slip[0]

    @cached_property
    def slip_node(self) -> str | None:
        """Which node learned the slip model."""
        return self._slip[1]

    @cached_property
    def _slip(self) -> tuple[dict | None, str | None]:
        for node in ("controller", "robot"):
            learned = self.events(node, ev.SlipLearned)
            if learned:
                cols = {f: np.array([getattr(e, f) for e in learned]) for f in ev.SlipLearned._fields}
                cols["t_s"] = self.true_ns(node, cols.pop("t_ns")) * 1e-9
                return cols, node
        return None, None


def to_true_ns(config: Config, node: str, local_ns) -> np.ndarray:
    """A node's clock readings as true times (int64 ns): the inverse of the clock the run injected."""
    spec = build.clock_spec(config, node)
    local = np.asarray(local_ns, dtype=np.float64)
    return ((local - spec.offset_s * 1e9) / (1.0 + spec.drift_ppm * 1e-6)).astype(np.int64)


def from_sim(result: SimResult) -> RunData:
    """A simulated run as the reader would return it from its directory, without the files."""
    links = {
        name: LinkSeries(
            np.asarray(r.kind),
            np.asarray(r.sent_ns, np.int64),
            np.asarray(r.released_ns, np.int64),
            r.dropped,
        )
        for name, r in result.links.items()
    }
    return RunData(
        None,
        "sim",
        result.config,
        result.truth,
        links,
        facts={"mode": "sim", "wall_s": result.wall_s},
        event_lists=result.events,
    )


# --- reading a run directory ------------------------------------------------------------------------


def read_run(directory: str | Path, config: Config | None = None) -> RunData:
    """The run in a directory; `config` replaces its config.toml (to recompute with other settings)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise RunDirectoryError(f"{directory}: not a directory")
    if config is None:
        path = directory / layout.CONFIG
        if not path.exists():
            raise RunDirectoryError(f"{directory}: no {layout.CONFIG} (not a run directory)")
        try:
            config = resolve(path, [])
        except ConfigError as e:
            raise RunDirectoryError(f"{path}: {e}") from None
    truth_path = next(
        (directory / n for n in (layout.GROUND_TRUTH, layout.OLD_GROUND_TRUTH) if (directory / n).exists()),
        None,
    )
    if truth_path is None:
        raise RunDirectoryError(f"{directory}: no {layout.GROUND_TRUTH} (not a run directory)")
    facts = read_facts(directory)
    truth = read_table(truth_path)
    if "t_ns" in truth:
        return _read_realtime(directory, config, facts, truth)
    return _read_sim(directory, config, facts, truth)


def read_facts(directory: Path) -> dict:
    """run.json; a missing one, or one torn by a kill while it was written, has no facts."""
    path = Path(directory) / layout.RUN_FACTS
    if not path.exists():
        return {}
    facts = read_json(path, MAX_JSON_BYTES)
    if facts is None:
        return {}
    _check_facts(path, facts)
    return facts


def _check_facts(path: Path, facts: dict) -> None:
    """The facts the reader and the summary use have the types the writers give them; one
    RunDirectoryError naming the key otherwise (a go_ns of 1e30 overflowed int64, a text one raised)."""

    def bad(key: str, expected: str) -> RunDirectoryError:
        shown = repr(facts[key])
        shown = shown if len(shown) <= 40 else shown[:40] + "…"
        return RunDirectoryError(f"{path}: {key}: expected {expected}, got {shown}")

    for key in ("go_ns", "end_ns"):
        value = facts.get(key)
        if value is not None and not (type(value) is int and 0 <= value < INT64_LIMIT):
            raise bad(key, "an integer of ns in [0, 2^63)")
    go_ns, end_ns = facts.get("go_ns"), facts.get("end_ns")
    if isinstance(go_ns, int) and isinstance(end_ns, int) and end_ns < go_ns:
        raise bad("end_ns", f"a time after go_ns ({go_ns})")
    for key in ("wall_s", "measured_s"):
        value = facts.get(key)
        if value is not None and not (
            type(value) in (int, float) and math.isfinite(value) and 0 <= value <= MAX_TRUTH_VALUE
        ):
            raise bad(key, "a non-negative number of seconds")
    for key, kind, expected in (("mode", str, "a text"), ("interrupted", bool, "true or false")):
        if facts.get(key) is not None and type(facts[key]) is not kind:
            raise bad(key, expected)
    if facts.get("failure") is not None and not isinstance(facts["failure"], dict):
        raise bad("failure", "an object")


def unlogged_rejections(directory: Path) -> dict[str, int]:
    """Rejections the services counted but did not write to Rejected.csv (its rate limit and cap),
    by reason, from every `<node>.stats.json` (earlier incarnations' too); a missing or torn one
    counts none, one that is not a regular file, over MAX_JSON_BYTES or not JSON text is a
    RunDirectoryError."""
    total: dict[str, int] = {}
    directory = Path(directory)
    paths = [directory / layout.stats_file(n) for n in NODES]
    paths += sorted((directory / layout.INCARNATIONS).glob("*/*.stats.json"))
    for path in paths:
        if not path.exists():
            continue
        # Read bounded, a regular file only: a FIFO hung here, /dev/zero read 2.7 GB.
        stats = read_json(path, MAX_JSON_BYTES)
        unlogged = stats.get("rejected_unlogged") if isinstance(stats, dict) else None
        if isinstance(unlogged, dict):
            for reason, count in unlogged.items():
                if isinstance(reason, str) and type(count) is int and count > 0:
                    total[reason] = total.get(reason, 0) + count
    return total


def node_table(directory: Path, node: str, table: str, columns: tuple[str, ...] = ()) -> Table:
    """A node's table across all its incarnations (a restarted service's earlier files), oldest first."""
    dirs = sorted((directory / layout.INCARNATIONS).glob(f"{node}.*"), key=lambda p: _incarnation_number(p))
    merged = read_table(directory / layout.node_file(node, table), columns)
    earlier = [read_table(d / layout.node_file(node, table), merged.columns) for d in dirs]
    if not earlier:
        return merged
    out = Table(merged.path, merged.columns, [])
    for t in [*earlier, merged]:
        out.extend(t)
    return out


def _incarnation_number(path: Path) -> int:
    try:
        return int(path.name.rsplit(".", 1)[1])
    except (IndexError, ValueError):
        raise RunDirectoryError(f"{path}: not an incarnation directory (<node>.<n>)") from None


def _event_reader(directory: Path) -> Callable[[str, type], list]:
    def read(node: str, kind: type) -> list:
        fields: tuple[str, ...] = kind._fields  # type: ignore[attr-defined]  # a NamedTuple class
        return _events_of(node_table(directory, node, kind.__name__, fields), kind)

    return read


def _check_truth(table: Table, values: dict[str, np.ndarray], time_column: str) -> None:
    """Every ground-truth value finite and within MAX_TRUTH_VALUE, and time strictly increasing
    (a time-reversed file reported a progress of -806 mm); one RunDirectoryError naming the line."""
    for name, column in values.items():
        if column.dtype.kind == "i":
            continue  # t_ns, an int64 already: a host's monotonic clock, beyond any value bound
        bad = ~(np.abs(column) <= MAX_TRUTH_VALUE)  # NaN too
        if bad.any():
            i = int(np.argmax(bad))
            raise RunDirectoryError(
                f"{table.path}: line {i + 2}, column {name}: {table.cells(name)[i]!r} is not a value a run "
                f"records (finite, within ±{MAX_TRUTH_VALUE:g})"
            )
    t = values[time_column]
    backwards = np.diff(t) <= 0
    if backwards.any():
        i = int(np.argmax(backwards)) + 1
        raise RunDirectoryError(
            f"{table.path}: line {i + 2}, column {time_column}: time {table.cells(time_column)[i]} does not "
            f"follow {table.cells(time_column)[i - 1]}: the ground truth's times must increase"
        )


def _read_sim(directory: Path, config: Config, facts: dict, truth_table: Table) -> RunData:
    truth = {c: truth_table.column(c, float) for c in truth_table.columns}
    if "t_s" not in truth:
        raise RunDirectoryError(f"{truth_table.path}: no column 't_s' or 't_ns'")
    _check_truth(truth_table, truth, "t_s")
    table = read_table(directory / layout.LINKS, layout.LINKS_COLUMNS)
    names, kinds = table.column("link"), table.column("kind")
    sent, released = table.column("sent_ns", int), table.column("released_ns", int)
    drops_path = directory / layout.LINK_DROPS
    drops = read_table(drops_path, layout.LINK_DROPS_COLUMNS)
    counts = drops.column("count", int).tolist()
    dropped: dict[str, dict[str, int]] = {}
    for link, reason, count in zip(drops.cells("link"), drops.cells("reason"), counts, strict=True):
        dropped.setdefault(link, {})[reason] = count
    links = {}
    for link in LINKS:
        sel = names == link
        series = LinkSeries(kinds[sel], sent[sel], released[sel], dropped.get(link, {}))
        if not drops_path.exists():  # written before drop reasons were: only that they were lost
            lost = int((series.released_ns < 0).sum())
            series.dropped = {"lost": lost} if lost else {}
        links[link] = series
    return RunData(
        directory,
        facts.get("mode", "sim"),
        config,
        truth,
        links,
        facts=facts,
        event_reader=_event_reader(directory),
    )


def closed_loop_window(directory: Path, config: Config) -> tuple[int, int]:
    """(go_ns, end_ns) in true time while every node was sending (the latest first datagram to the
    earliest last), at most duration_s long: the measured window of services run separately."""
    firsts, lasts = [], []
    for node in NODES:
        sent = node_table(directory, node, layout.TX, layout.TX_COLUMNS).column("sent_ns", int)
        if not len(sent):
            raise RunDirectoryError(f"{node} sent nothing: see its log")
        true = to_true_ns(config, node, sent[[0, -1]])
        firsts.append(int(true[0]))
        lasts.append(int(true[1]))
    go, end = max(firsts), min(lasts)
    if end <= go:
        raise RunDirectoryError("the three nodes never ran at the same time")
    return go, min(end, go + int(config["duration_s"] * 1e9))


def _window(directory: Path, config: Config, facts: dict, t_ns: np.ndarray) -> tuple[int, int]:
    if "go_ns" in facts and "end_ns" in facts:
        return int(facts["go_ns"]), int(facts["end_ns"])
    try:
        return closed_loop_window(directory, config)
    except RunDirectoryError:
        if not len(t_ns):
            raise RunDirectoryError(f"{directory}: no ground truth and no datagrams: nothing ran") from None
        return int(facts.get("go_ns", t_ns[0])), int(t_ns[-1])


def _require_logs(directory: Path) -> None:
    """Every node's datagram logs are there (in the directory or an earlier incarnation's), unless
    its stats say it sent (received) nothing: a service creates a log at its first row, so a
    missing one is empty only then. Otherwise it is missing, and said so: read as empty, its
    link's datagrams were all counted lost (robot.rx.csv missing: "100% loss")."""
    dirs = list((directory / layout.INCARNATIONS).glob("*.*"))
    for node in NODES:
        stats: dict | None = None
        for table, what in ((layout.TX, "sent"), (layout.RX, "received")):
            name = layout.node_file(node, table)
            if (directory / name).exists() or any((d / name).exists() for d in dirs):
                continue
            stats_path = directory / layout.stats_file(node)
            if stats is None and stats_path.exists():
                stats = read_json(stats_path, MAX_JSON_BYTES) or {}
            counts = (stats or {}).get("counts")
            count = (stats or {}).get("accepted") if table == layout.RX else None
            if table == layout.TX and isinstance(counts, dict):
                count = counts.get("sent", 0)
            if type(count) is int and count == 0:
                continue  # it never sent (received) one: the empty log it never created
            said = (
                f"its stats count {count}"
                if type(count) is int
                else f"no {stats_path.name} says it {what} none"
            )
            raise RunDirectoryError(
                f"{directory / name}: missing, the log of the datagrams the {node} {what} ({said}): "
                "their fate is unknown, not lost"
            )


def _read_realtime(directory: Path, config: Config, facts: dict, truth_table: Table) -> RunData:
    _require_logs(directory)
    t_ns = truth_table.column("t_ns", int)
    poses = {c: truth_table.column(c, float) for c in layout.POSE_COLUMNS}
    _check_truth(truth_table, {**poses, "t_ns": t_ns}, "t_ns")
    go, end = _window(directory, config, facts, t_ns)
    facts = {**facts, "go_ns": go, "end_ns": end}
    keep = (t_ns >= go) & (t_ns <= end)
    truth = {c: poses[c][keep] for c in layout.POSE_COLUMNS}
    truth["t_s"] = (t_ns[keep] - go) * 1e-9
    for c in ("local_ns", "lateness_ns"):
        if c in truth_table:
            truth[c] = truth_table.column(c, int)[keep]

    tx = {n: node_table(directory, n, layout.TX, layout.TX_COLUMNS) for n in NODES}
    rx = {n: node_table(directory, n, layout.RX, layout.RX_COLUMNS) for n in NODES}
    links: dict[str, LinkSeries] = {}
    estimate = None
    for (sender, receiver), link in LINK_OF.items():
        sel = tx[sender].column("peer") == receiver
        kind = tx[sender].column("stream")[sel]
        sent_local = tx[sender].column("sent_ns", int)[sel]
        keys = zip(
            kind.tolist(), tx[sender].column("seq", int)[sel].tolist(), sent_local.tolist(), strict=True
        )
        got = rx[receiver]
        from_sender = got.column("sender") == sender
        arrived: dict[tuple, int] = {}
        for key, t in zip(
            zip(
                got.column("stream")[from_sender].tolist(),
                got.column("seq", int)[from_sender].tolist(),
                got.column("sent_ns", int)[from_sender].tolist(),
                strict=True,
            ),
            got.column("t_ns", int)[from_sender].tolist(),
            strict=True,
        ):
            arrived.setdefault(key, t)  # a duplicate's later copy does not count
        rx_local = np.array([arrived.get(k, -1) for k in keys], dtype=np.int64)
        sent = to_true_ns(config, sender, sent_local) - go
        released = np.where(rx_local >= 0, to_true_ns(config, receiver, rx_local) - go, -1)
        inside = (sent >= 0) & (sent <= end - go)
        links[link] = LinkSeries(kind[inside], sent[inside], released[inside], end_ns=end - go)
        if link == WIRELESS_LINK:
            estimate = _estimate(directory, sender, receiver, sent_local[inside], rx_local[inside])
    mode = facts.get("mode") or ("soak" if (directory / layout.SOAK_REPORT).exists() else "realtime")
    return RunData(
        directory,
        mode,
        config,
        truth,
        links,
        facts=facts,
        sender_estimate=estimate,
        end_ns=end - go,
        event_reader=_event_reader(directory),
    )


def _estimate(directory: Path, sender: str, receiver: str, sent_local, rx_local) -> StreamEstimate:
    """Each arrival put into the sender's clock with the sender's latest sample of the receiver's
    clock at the send (its ClockSample log): the delay a deployment on separate hosts measures."""
    samples = node_table(directory, sender, ev.ClockSample.__name__, ev.ClockSample._fields)
    of_peer = samples.column("peer") == receiver
    sample_t = samples.column("t_ns", int)[of_peer]
    sample_offset = samples.column("offset_ns", int)[of_peer]
    delay_ms = np.full(len(sent_local), np.nan)
    ok = rx_local >= 0
    if len(sample_t) and ok.any():
        i = np.clip(np.searchsorted(sample_t, sent_local[ok], side="right") - 1, 0, len(sample_t) - 1)
        delay_ms[ok] = ((rx_local[ok] - sample_offset[i]) - sent_local[ok]) * 1e-6
    return StreamEstimate(sent_local, delay_ms)


# --- sweep directories ------------------------------------------------------------------------------


@dataclass
class SweepData:
    """A sweep directory: its metadata (sweep.json) and one row of text cells per run (results.csv)."""

    directory: Path
    meta: dict
    columns: list[str]
    rows: list[dict[str, str]] = field(default_factory=list)

    @property
    def grid_keys(self) -> list[str]:
        """The swept config keys, in the order of the grid."""
        return list(self.meta.get("grid", {})) or [c[5:] for c in self.columns if c.startswith("grid.")]


def check_sweep_meta(path: Path, meta: dict, require_base: bool = False) -> None:
    """A sweep.json's fields have the types a sweep writes: `grid` an object of lists of value
    texts, `base` an object of config values (required to resume: it is compared), `repeats` a
    count, `paired` true or false. One RunDirectoryError naming the field otherwise."""
    grid = meta.get("grid", {})
    if not isinstance(grid, dict) or not all(
        isinstance(v, list) and all(isinstance(x, str) for x in v) for v in grid.values()
    ):
        raise RunDirectoryError(f"{path}: 'grid' is not an object of lists of value texts")
    if "base" not in meta and require_base:
        raise RunDirectoryError(f"{path}: no 'base' (the configuration the runs were made with)")
    if not isinstance(meta.get("base", {}), dict):
        raise RunDirectoryError(f"{path}: 'base' is not an object of config values")
    repeats = meta.get("repeats", 0)
    if type(repeats) is not int or not 0 <= repeats < INT64_LIMIT:
        raise RunDirectoryError(f"{path}: 'repeats' is not a count of runs")
    if type(meta.get("paired", False)) is not bool:
        raise RunDirectoryError(f"{path}: 'paired' is not true or false")


def is_sweep(directory: str | Path) -> bool:
    """Whether a directory is a sweep's (it has results.csv)."""
    return (Path(directory) / layout.SWEEP_RESULTS).exists()


def read_sweep(directory: str | Path) -> SweepData:
    """The sweep in a directory."""
    directory = Path(directory)
    meta_path = directory / layout.SWEEP_META
    meta = read_json(meta_path) if meta_path.exists() else {}
    if meta is None:
        raise RunDirectoryError(f"{meta_path}: not JSON")
    check_sweep_meta(meta_path, meta)
    table = read_table(directory / layout.SWEEP_RESULTS)
    if not table.columns:
        raise RunDirectoryError(f"{directory / layout.SWEEP_RESULTS}: empty, no sweep results")
    rows = [dict(zip(table.columns, r, strict=True)) for r in table.rows]
    return SweepData(directory, meta, list(table.columns), rows)
