"""The live view: a run's channels (wiremote.runs.mcap_log) streamed to Foxglove over its WebSocket
protocol while the run goes, with foxglove-sdk's server (the `wiremote[foxglove]` extra).

Messages come from the rows the nodes log, one at a time and as they are written, so the live view
and run.mcap carry the same channels and the same values:

- `wiremote run --foxglove H:P` follows the run directory's CSVs as the services flush them (every
  100 ms), from this process, which serves the five processes' rows on one port;
- a service started alone (`wiremote robot --foxglove H:P`, …) serves its own node's rows as it
  logs them: the robot its pose, status, commands, watchdog and the delays of what it receives;
  the controller its observations and the delays of what it receives.

A link's delay is known live only on arrival (the receiver's log has the sender's timestamp), so
the live `/links/<link>/delay` channels carry the datagrams that arrived; run.mcap also has the
lost ones. Live messages are stamped with the wall clock at publication, as Foxglove expects of
a live source; run.mcap's times are from the run's start.
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path
from typing import Any

from netem.proxy import Address
from services.args import address
from wiremote.config.schema import Config
from wiremote.nodes import events as ev
from wiremote.runs import layout
from wiremote.runs import mcap_log as ch
from wiremote.runs.reader import read_facts, to_true_ns
from wiremote.topology import LINK_OF, LINKS, NODES

PATH_EVERY_S = 2.0  # the reference path again, for a client that connected after the start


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


class LiveViewUnavailable(RuntimeError):
    """The live view cannot start: the foxglove extra is missing, or the address cannot be served."""


def require() -> None:
    """Raise LiveViewUnavailable unless foxglove-sdk is installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise LiveViewUnavailable("--foxglove needs foxglove-sdk: pip install 'wiremote[foxglove]'") from None


class LiveView:
    """A Foxglove WebSocket server with every channel of a run; `row()` publishes a logged row."""

    def __init__(self, config: Config, listen: Address):
        require()
        import foxglove

        self.config = config
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="wiremote", host=listen.host, port=listen.port, context=self.context
            )
        except Exception as e:  # the SDK raises its own error types for a port in use, a bad host
            raise LiveViewUnavailable(f"--foxglove {listen.host}:{listen.port}: {e}") from None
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
        self._path_at = 0.0
        self.send_path()

    @property
    def port(self) -> int:
        """The port the server listens on (the one asked for, or the one chosen for port 0)."""
        return int(self.server.port)

    def publish(self, topic: str, message: dict) -> None:
        """One message on a channel, at the wall clock's now."""
        self.channels[topic].log(message, log_time=time.time_ns())

    def send_path(self) -> None:
        """The reference path (again, at most every PATH_EVERY_S)."""
        now = time.monotonic()
        if now - self._path_at >= PATH_EVERY_S:
            self._path_at = now
            self.publish(ch.PATH, self._path)

    def row(self, node: str, table: str, row: dict[str, Any]) -> None:
        """A row that `node` logged in `table` (cells as values or as CSV text), as its messages."""
        self.send_path()
        now = time.time_ns()
        if table == "ground_truth":
            self.publish(ch.POSE, ch.pose_message(now, float(row["x_mm"]), float(row["y_mm"]),
                                                  float(row["theta_rad"])))  # fmt: skip
            self.publish(ch.STATUS, ch.status_message(now, row))
        elif table == ev.CommandApplied.__name__:
            self.publish(ch.COMMANDS, ch.command_message(now, _event(ev.CommandApplied, row)))
        elif table == ev.ObservationUsed.__name__:
            self.publish(ch.OBSERVATIONS, ch.observation_message(now, node, _event(ev.ObservationUsed, row)))
        elif table == ev.Watchdog.__name__:
            self.publish(ch.WATCHDOG, ch.watchdog_message(now, _event(ev.Watchdog, row)))
        elif table == layout.RX:
            link = LINK_OF.get((str(row["sender"]), node))
            if link is None:
                return
            arrived = to_true_ns(self.config, node, int(row["t_ns"]))
            sent = to_true_ns(self.config, str(row["sender"]), int(row["sent_ns"]))
            delay_ms = float(arrived - sent) * 1e-6
            self.publish(ch.link_topic(link), ch.delay_message(now, str(row["stream"]), delay_ms))

    def close(self) -> None:
        """Stop the server."""
        self.server.stop()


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

    def poll(self) -> int:
        """Publish every row written since the last poll; how many."""
        if self.go_ns is None:  # what was logged before the run's start is not the run
            self.go_ns = read_facts(self.directory).get("go_ns")
            if self.go_ns is None:
                return 0
        self.view.send_path()
        count = 0
        for node, table, follow in self.files:
            for row in follow.rows():
                if table == "ground_truth" and int(row["t_ns"]) < self.go_ns:
                    continue
                self.view.row(node, table, row)
                count += 1
        return count
