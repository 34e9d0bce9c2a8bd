"""The live view: a run's channels (wiremote.runs.mcap_log) streamed to Foxglove over its WebSocket
protocol while the run goes, with foxglove-sdk's server (the `wiremote[foxglove]` extra) behind a
front that accepts both names of the protocol, `foxglove.websocket.v1` and `foxglove.sdk.v1`
(wiremote.services.live_front).

Messages come from the rows the nodes log, one at a time and as they are written, so the live view
and run.mcap carry the same channels and the same values:

- `wiremote run --foxglove H:P` follows the run directory's CSVs as the services flush them (every
  100 ms), from this process, which serves the five processes' rows on one port;
- a service started alone (`wiremote robot --foxglove H:P`, …) serves its own node's rows as it
  logs them: the robot its pose, status, commands, watchdog and the delays of what it receives;
  the controller its observations and the delays of what it receives.

A link's delay is known live only on arrival (the receiver's log has the sender's timestamp), so
the live `/links/<link>/delay` channels carry the datagrams that arrived; run.mcap also has the
lost ones.

Times: one axis with run.mcap, the run's true time in ns from its start (`go_ns`). Each message is
stamped, in its `timestamp` and as its log time, with the true time of what it reports (the tick,
the command's application, the datagram's send), as run.mcap stamps the same message; the path,
sent again every PATH_EVERY_S for a client that connected late, keeps run.mcap's time 0 in its
`timestamp`. The server also publishes its clock on that axis (the protocol's `time` capability),
which Foxglove and Lichtblick then use as the time of what they receive instead of their own wall
clock. A service started alone does not know the run's start (`collect` finds it afterwards from
the datagrams): its axis is the true clock itself, the host's monotonic clock, run.mcap's plus
run.json's `go_ns`.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from netem.proxy import Address, RateLimitedLog
from netem.traces import one_line
from wiremote.config.schema import Config
from wiremote.nodes import events as ev
from wiremote.runs import layout
from wiremote.runs import mcap_log as ch
from wiremote.runs.reader import read_facts, to_true_ns
from wiremote.services.args import address
from wiremote.services.live_front import SubprotocolFront
from wiremote.topology import LINK_OF, LINKS, NODES

PATH_EVERY_S = 2.0  # the reference path again, for a client that connected after the start
TIME_EVERY_S = 0.02  # the server's clock is published at most this often
# foxglove-sdk logs each bad message of a client (an invalid frame, an unknown channel) through
# Python's logging under this name: a hostile client wrote 7,317 stderr lines in 12 s. They go
# through CLIENT_LOG instead, rate-limited (netem's RateLimitedLog) and counted.
SDK_LOGGER = "foxglove"
CLIENT_LOG_KIND = "live view (foxglove-sdk)"


def add_foxglove_option(parser) -> None:
    """--foxglove H:P, the live view of `run` and of each service; needs the foxglove extra."""
    parser.add_argument(
        "--foxglove",
        type=address,
        default=None,
        metavar="H:P",
        help="stream the run live to Foxglove over its WebSocket protocol, served at H:P "
        "(in Foxglove: Open connection, Foxglove WebSocket, ws://H:P); needs wiremote[foxglove]",
    )


class _ClientLogLimit(logging.Handler):
    """The SDK's log records, as at most RateLimitedLog's few (the first 5, then one in 1000),
    each one line and cut short, on the `wiremote.live` logger; every one counted in `count`."""

    def __init__(self) -> None:
        super().__init__()
        self.limited = RateLimitedLog(logging.getLogger("wiremote.live"))

    @property
    def count(self) -> int:
        """How many records the SDK logged, shown or not."""
        return self.limited.counts[CLIENT_LOG_KIND]

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = one_line(record.getMessage())
        except Exception:  # a record whose arguments do not format is still counted
            text = one_line(str(record.msg))
        self.limited.warning(CLIENT_LOG_KIND, "%s", text[:200])


_client_log: _ClientLogLimit | None = None


def client_log() -> _ClientLogLimit:
    """The one handler of the SDK's logger in this process, installed on first use: records stop
    there (not propagated to the root logger, whose last-resort handler printed every one)."""
    global _client_log
    if _client_log is None:
        _client_log = _ClientLogLimit()
        sdk = logging.getLogger(SDK_LOGGER)
        sdk.addHandler(_client_log)
        sdk.propagate = False
    return _client_log


class LiveViewUnavailable(RuntimeError):
    """The live view cannot start: the foxglove extra is missing, or the address cannot be served."""


def require() -> None:
    """Raise LiveViewUnavailable unless foxglove-sdk is installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise LiveViewUnavailable("--foxglove needs foxglove-sdk: pip install 'wiremote[foxglove]'") from None


class LiveView:
    """A Foxglove WebSocket server with every channel of a run; `row()` publishes a logged row.

    `origin_ns`: the true time of the axis' zero (module doc): 0, the true clock itself, for a
    service started alone; None until known (DirectoryFeed sets the run's `go_ns`), and until
    then no row is published and no clock."""

    def __init__(self, config: Config, listen: Address, origin_ns: int | None = 0):
        require()
        import foxglove
        from foxglove.websocket import Capability

        self.config = config
        self.origin_ns = origin_ns
        self.client_log = client_log()  # before the server starts: none of its records escapes
        self._logged_before = self.client_log.count  # the process's earlier views' records
        self.context = foxglove.Context()
        try:  # the SDK's own server on loopback; clients connect to the front, at `listen`
            self.server = foxglove.start_server(
                name="wiremote",
                host="127.0.0.1",
                port=0,
                context=self.context,
                capabilities=[Capability.Time],
            )
        except Exception as e:  # the SDK raises its own error types
            raise LiveViewUnavailable(f"--foxglove {listen.host}:{listen.port}: {e}") from None
        try:
            self.front = SubprotocolFront(listen, int(self.server.port))
        except OSError as e:  # a port in use, a host that is not this machine's
            self.server.stop()
            raise LiveViewUnavailable(f"--foxglove {listen.host}:{listen.port}: {e.strerror or e}") from None
        topics = [ch.PATH, ch.POSE, ch.STATUS, ch.COMMANDS, ch.OBSERVATIONS, ch.WATCHDOG]
        topics += [ch.link_topic(link) for link in LINKS]
        self.channels = {}
        for topic in topics:
            name = ch.schema_of(topic)
            schema = foxglove.Schema(
                name=name, encoding="jsonschema", data=json.dumps(ch.SCHEMAS[name]).encode()
            )
            self.channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self.context
            )
        self._path = ch.path_message(config)
        self._path_at: float | None = None
        self._time_at: float | None = None
        self._clock = threading.Lock()  # rows come from two threads (a robot's ticks and its loop)
        self.send_path()

    @property
    def port(self) -> int:
        """The port clients connect to (the one asked for, or the one chosen for port 0)."""
        return self.front.port

    def now_ns(self) -> int | None:
        """Now on the axis (ns), or None while its origin is unknown."""
        if self.origin_ns is None:
            return None
        return time.monotonic_ns() - self.origin_ns

    def publish(self, topic: str, message: dict, t_ns: int) -> None:
        """One message on a channel, at `t_ns` on the axis."""
        self.channels[topic].log(message, log_time=max(int(t_ns), 0))

    def send_path(self) -> None:
        """The reference path (again, at most every PATH_EVERY_S), and the clock (at most every
        TIME_EVERY_S)."""
        now = time.monotonic()
        if self._path_at is None or now - self._path_at >= PATH_EVERY_S:
            self._path_at = now
            self.publish(ch.PATH, self._path, self.now_ns() or 0)
        if self._time_at is None or now - self._time_at >= TIME_EVERY_S:
            with self._clock:  # read and published under one lock: the clock never goes back
                t_ns = self.now_ns()
                if t_ns is not None and t_ns >= 0:
                    self._time_at = now
                    self.server.broadcast_time(t_ns)

    def _true(self, node: str, local_ns: int) -> int:
        """A node's clock reading on the axis."""
        assert self.origin_ns is not None
        return int(to_true_ns(self.config, node, local_ns)) - self.origin_ns

    def row(self, node: str, table: str, row: dict[str, Any]) -> None:
        """A row that `node` logged in `table` (cells as values or as CSV text), as its messages,
        stamped as run.mcap stamps them; nothing before the axis' zero."""
        self.send_path()
        if self.origin_ns is None:
            return
        if table == "ground_truth":
            t = int(row["t_ns"]) - self.origin_ns  # the ground truth's t_ns is true time already
            if t >= 0:
                self.publish(ch.POSE, ch.pose_message(t, float(row["x_mm"]), float(row["y_mm"]),
                                                      float(row["theta_rad"])), t)  # fmt: skip
                self.publish(ch.STATUS, ch.status_message(t, row), t)
        elif table == ev.CommandApplied.__name__:
            t = self._true(node, int(row["t_ns"]))
            if t >= 0:
                self.publish(ch.COMMANDS, ch.command_message(t, _event(ev.CommandApplied, row)), t)
        elif table == ev.ObservationUsed.__name__:
            t = self._true(node, int(row["t_ns"]))
            if t >= 0:
                self.publish(
                    ch.OBSERVATIONS, ch.observation_message(t, node, _event(ev.ObservationUsed, row)), t
                )
        elif table == ev.Watchdog.__name__:
            t = self._true(node, int(row["t_ns"]))
            if t >= 0:
                self.publish(ch.WATCHDOG, ch.watchdog_message(t, _event(ev.Watchdog, row)), t)
        elif table == layout.RX:
            link = LINK_OF.get((str(row["sender"]), node))
            if link is None:
                return
            arrived = self._true(node, int(row["t_ns"]))
            sent = self._true(str(row["sender"]), int(row["sent_ns"]))
            if sent >= 0:  # run.mcap puts a datagram's delay at its send
                delay_ms = float(arrived - sent) * 1e-6
                self.publish(ch.link_topic(link), ch.delay_message(sent, str(row["stream"]), delay_ms), sent)

    def close(self) -> None:
        """Stop the front and the server; say how many records the SDK logged, if the rate limit
        left some unshown."""
        self.front.close()
        self.server.stop()
        log, logged = self.client_log, self.client_log.count - self._logged_before
        if log.count > log.limited.first and logged:
            logging.getLogger("wiremote.live").warning(
                "live view: foxglove-sdk logged %d messages in all (the first %d shown, then one in %d)",
                logged,
                log.limited.first,
                log.limited.every,
            )


def _event(kind: type, row: dict[str, Any]) -> Any:
    return kind(*(row[f] for f in kind._fields))  # type: ignore[attr-defined]  # a NamedTuple class


# --- following a run directory ----------------------------------------------------------------------


class _Follow:
    """New whole lines of a CSV that a writer appends to, as {column: text}."""

    def __init__(self, path: Path):
        self.path = path
        self.offset = 0
        self.header: list[str] | None = None

    def rows(self) -> list[dict[str, str]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1  # whole lines only: the writer may be mid-flush
        if not end:
            return []
        self.offset += end
        lines = list(csv.reader(io.StringIO(data[:end].decode(errors="replace"), newline="")))
        if self.header is None:
            self.header, lines = lines[0], lines[1:]
        width = len(self.header)
        return [dict(zip(self.header, cells, strict=True)) for cells in lines if len(cells) == width]


class DirectoryFeed:
    """Feeds a LiveView with the rows the services append to a run directory's CSVs."""

    def __init__(self, view: LiveView, directory: Path):
        self.view = view
        self.directory = Path(directory)
        files = [("robot", "ground_truth", layout.GROUND_TRUTH)]
        files += [("robot", t, layout.node_file("robot", t)) for t in ("CommandApplied", "Watchdog")]
        used = ev.ObservationUsed.__name__
        files += [(n, used, layout.node_file(n, used)) for n in ("controller", "robot")]
        files += [(n, layout.RX, layout.node_file(n, layout.RX)) for n in NODES]
        self.files = [(node, table, _Follow(self.directory / name)) for node, table, name in files]
        self.go_ns: int | None = None
        view.origin_ns = None  # the run's start, once run.json has it

    def poll(self) -> int:
        """Publish every row written since the last poll; how many."""
        if self.go_ns is None:  # what was logged before the run's start is not the run
            self.go_ns = read_facts(self.directory).get("go_ns")
            if self.go_ns is None:
                return 0
            self.view.origin_ns = int(self.go_ns)
        self.view.send_path()
        count = 0
        for node, table, follow in self.files:
            for row in follow.rows():
                if table == "ground_truth" and int(row["t_ns"]) < self.go_ns:
                    continue
                self.view.row(node, table, row)
                count += 1
        return count
