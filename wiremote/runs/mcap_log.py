"""A run as an MCAP file (`run.mcap`), on channels that Foxglove renders, and the same channels'
messages one row at a time for the live view (wiremote.services.live).

The channels, JSON-encoded, on one time axis with the live view (wiremote.services.live): the run's true
time in ns from its start, the simulator's virtual time or, in a real-time run, the host's
monotonic clock less `go_ns` (run.json). A message's log time and publish time are the time in
its `timestamp`, when what it reports happened:

- `/robot/pose` (foxglove.PoseInFrame, frame `world`, metres): the true pose at each robot tick;
- `/robot/status` (wiremote.RobotStatus): the commanded and actual wheel speeds at each tick,
  and the tick's lateness in real time;
- `/robot/commands` (wiremote.CommandApplied): each change of the robot's wheel command;
- `/observations` (wiremote.ObservationUsed): each observation the node running step 1 used;
- `/links/<link>/delay` (wiremote.LinkDelay): each datagram's true one-way delay, at its send:
  the datagrams result.json's `links` count, each delivered (a delay), lost (`lost` true, no
  delay) or still on its way at a real-time run's end (`in_flight` true, no delay; not lost), as
  the reader decided (wiremote.runs.reader.LinkSeries);
- `/robot/watchdog` (foxglove.Log): the watchdog stopping the wheels (WARNING) and control
  resuming (INFO);
- `/path` (foxglove.SceneUpdate with one LinePrimitive): the reference path, once at time 0.

Foxglove picks a panel's rendering by the schema name and reads JSON fields by name, so the
well-known schemas below hold just the fields written here, as Foxglove documents them
(foxglove-sdk ships these schemas as protobuf only, so they are written out here).
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from wiremote.config import build
from wiremote.config.schema import Config
from wiremote.nodes import events as ev
from wiremote.runs.reader import RunData

__all__ = [
    "FRAME",
    "command_message",
    "delay_message",
    "link_topic",
    "observation_message",
    "path_message",
    "pose_message",
    "records",
    "schema_of",
    "stamp",
    "status_message",
    "watchdog_message",
    "write_mcap",
]

FRAME = "world"

POSE, STATUS, COMMANDS, OBSERVATIONS, WATCHDOG, PATH = (
    "/robot/pose",
    "/robot/status",
    "/robot/commands",
    "/observations",
    "/robot/watchdog",
    "/path",
)


def link_topic(link: str) -> str:
    """The channel of one directed link's datagram delays."""
    return f"/links/{link}/delay"


# --- schemas --------------------------------------------------------------------------------------

_NUMBER = {"type": "number"}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_VECTOR3 = {"type": "object", "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER}}
_QUATERNION = {"type": "object", "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER}}
_POSE = {"type": "object", "properties": {"position": _VECTOR3, "orientation": _QUATERNION}}
_COLOR = {"type": "object", "properties": {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER}}
_LINE = {
    "type": "object",
    "properties": {
        "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
        "pose": _POSE,
        "thickness": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VECTOR3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}},
    },
}
_ARRAY = {"type": "array"}
# Every field of foxglove.SceneEntity is required, its primitives' arrays too, when empty.
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
_ENTITY = {
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "metadata": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
            },
        },
        **{p: _ARRAY for p in _PRIMITIVES},
        "lines": {"type": "array", "items": _LINE},
    },
}


def _record(title: str, **properties: dict) -> dict:
    return {"title": title, "type": "object", "properties": {"timestamp": _TIME, **properties}}


SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": _record("foxglove.PoseInFrame", frame_id={"type": "string"}, pose=_POSE),
    "foxglove.Log": _record(
        "foxglove.Log",
        level={"type": "integer", "description": "1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
        message={"type": "string"},
        name={"type": "string"},
        file={"type": "string"},
        line={"type": "integer"},
    ),
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate",
        "type": "object",
        "properties": {"deletions": {"type": "array"}, "entities": {"type": "array", "items": _ENTITY}},
    },
    "wiremote.RobotStatus": _record(
        "wiremote.RobotStatus",
        cmd_left_mm_s=_NUMBER,
        cmd_right_mm_s=_NUMBER,
        left_mm_s=_NUMBER,
        right_mm_s=_NUMBER,
        lateness_ms=_NUMBER,
    ),
    "wiremote.CommandApplied": _record(
        "wiremote.CommandApplied", source_seq={"type": "integer"}, left_mm_s=_NUMBER, right_mm_s=_NUMBER
    ),
    "wiremote.ObservationUsed": _record(
        "wiremote.ObservationUsed", node={"type": "string"}, obs_seq={"type": "integer"}, age_ms=_NUMBER
    ),
    "wiremote.LinkDelay": _record(
        "wiremote.LinkDelay",
        kind={"type": "string"},
        delay_ms={"type": ["number", "null"]},
        lost={"type": "boolean"},
        in_flight={"type": "boolean", "description": "not arrived when the run stopped: not lost"},
    ),
}


def schema_of(topic: str) -> str:
    """The schema name of a channel."""
    if topic.startswith("/links/"):
        return "wiremote.LinkDelay"
    return {
        POSE: "foxglove.PoseInFrame",
        STATUS: "wiremote.RobotStatus",
        COMMANDS: "wiremote.CommandApplied",
        OBSERVATIONS: "wiremote.ObservationUsed",
        WATCHDOG: "foxglove.Log",
        PATH: "foxglove.SceneUpdate",
    }[topic]


# --- messages, one row at a time --------------------------------------------------------------------


def stamp(t_ns: int) -> dict:
    """A Foxglove time: {sec, nsec}."""
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def pose_message(t_ns: int, x_mm: float, y_mm: float, theta_rad: float) -> dict:
    """The robot's pose in metres, heading as a quaternion about z."""
    half = 0.5 * float(theta_rad)
    return {
        "timestamp": stamp(t_ns),
        "frame_id": FRAME,
        "pose": {
            "position": {"x": float(x_mm) * 1e-3, "y": float(y_mm) * 1e-3, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
        },
    }


def status_message(t_ns: int, row: dict) -> dict:
    """The wheel speeds of one ground-truth row (and its lateness, when the row has one)."""
    msg: dict[str, Any] = {"timestamp": stamp(t_ns)}
    for c in ("cmd_left_mm_s", "cmd_right_mm_s", "left_mm_s", "right_mm_s"):
        msg[c] = float(row[c])
    if "lateness_ns" in row:
        msg["lateness_ms"] = int(row["lateness_ns"]) * 1e-6
    return msg


def command_message(t_ns: int, e: ev.CommandApplied) -> dict:
    """A change of the robot's wheel command."""
    return {
        "timestamp": stamp(t_ns),
        "source_seq": int(e.source_seq),
        "left_mm_s": float(e.left_mm_s),
        "right_mm_s": float(e.right_mm_s),
    }


def observation_message(t_ns: int, node: str, e: ev.ObservationUsed) -> dict:
    """An observation used by step 1, with its age on use."""
    return {"timestamp": stamp(t_ns), "node": node, "obs_seq": int(e.obs_seq), "age_ms": int(e.age_ns) * 1e-6}


def watchdog_message(t_ns: int, e: ev.Watchdog) -> dict:
    """The watchdog's event as a log line: WARNING when it stops the wheels, INFO when control resumes."""
    silence_ms = int(e.silence_ns) * 1e-6
    if int(e.stopped):
        level, text = 3, f"watchdog: wheels stopped after {silence_ms:.1f} ms without fresh input"
    else:
        level, text = 2, f"watchdog: control resumed ({silence_ms:.1f} ms since the last input)"
    return {"timestamp": stamp(t_ns), "level": level, "message": text, "name": "robot", "file": "", "line": 0}


def delay_message(t_ns: int, kind: str, delay_ms: float | None, in_flight: bool = False) -> dict:
    """One datagram's true one-way delay; None: not delivered, lost unless `in_flight` (still on
    its way when the run stopped)."""
    missing = delay_ms is None or math.isnan(delay_ms)
    flying = missing and bool(in_flight)
    return {
        "timestamp": stamp(t_ns),
        "kind": kind,
        "delay_ms": None if missing else delay_ms,
        "lost": missing and not flying,
        "in_flight": flying,
    }


def path_message(config: Config) -> dict:
    """The reference path as a scene entity: one line strip in the `world` frame, metres."""
    points = build.path(config).points_mm * 1e-3
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
    line = {
        "type": 0,
        "pose": identity,
        "thickness": 0.005,
        "scale_invariant": False,
        "points": [{"x": x, "y": y, "z": 0.0} for x, y in points.tolist()],
        "color": {"r": 0.2, "g": 0.6, "b": 1.0, "a": 1.0},
        "colors": [],
        "indices": [],
    }
    entity: dict[str, Any] = {
        "timestamp": stamp(0),
        "frame_id": FRAME,
        "id": "reference_path",
        "lifetime": stamp(0),  # 0: until replaced
        "frame_locked": False,
        "metadata": [],
        **{p: [] for p in _PRIMITIVES},
    }
    entity["lines"] = [line]
    return {"deletions": [], "entities": [entity]}


# --- a whole run ------------------------------------------------------------------------------------


def records(run: RunData) -> Iterator[tuple[str, int, dict]]:
    """Every message of a run as (topic, time ns from the start, message), channel by channel."""
    yield PATH, 0, path_message(run.config)
    truth = run.truth
    t_ns = np.rint(truth["t_s"] * 1e9).astype(np.int64).tolist()
    columns = ["x_mm", "y_mm", "theta_rad", "cmd_left_mm_s", "cmd_right_mm_s", "left_mm_s", "right_mm_s"]
    if "lateness_ns" in truth:
        columns.append("lateness_ns")
    values = [truth[c].tolist() for c in columns]
    for t, *row in zip(t_ns, *values, strict=True):
        yield POSE, t, pose_message(t, row[0], row[1], row[2])
        yield STATUS, t, status_message(t, dict(zip(columns, row, strict=True)))

    def timed(node: str, kind: type) -> Iterator[tuple[int, Any]]:
        found = run.events(node, kind)
        if not found:
            return
        local = np.array([e.t_ns for e in found], dtype=np.int64)
        keep = run.in_window(node, local)
        true = run.true_ns(node, local)
        for e, t, k in zip(found, true.tolist(), keep.tolist(), strict=True):
            if k:
                yield t, e

    for t, e in timed("robot", ev.CommandApplied):
        yield COMMANDS, t, command_message(t, e)
    for node in ("controller", "robot"):
        for t, e in timed(node, ev.ObservationUsed):
            yield OBSERVATIONS, t, observation_message(t, node, e)
    for t, e in timed("robot", ev.Watchdog):
        yield WATCHDOG, t, watchdog_message(t, e)
    for link, series in run.links.items():
        topic = link_topic(link)
        for kind, sent, delay, flying in zip(
            series.kind.tolist(),
            series.sent_ns.tolist(),
            series.delay_ms.tolist(),
            series.in_flight.tolist(),
            strict=True,
        ):
            yield topic, sent, delay_message(sent, kind, delay, flying)


def write_mcap(run: RunData, path: str | Path) -> Path:
    """The run as an MCAP file: every channel's messages in time order, zstd-compressed chunks.

    Written to a temporary name and renamed into place, so a kill leaves no half file; a write
    that fails (a full disk) removes the temporary file before the error goes on."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    ordered = sorted(records(run), key=lambda r: r[1])  # stable: channel order within a time
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="wiremote")
            schema_ids: dict[str, int] = {}
            channel_ids: dict[str, int] = {}
            topics = [PATH, POSE, STATUS, COMMANDS, OBSERVATIONS, WATCHDOG, *map(link_topic, run.links)]
            for topic in topics:  # every channel, even one without messages in this run
                name = schema_of(topic)
                if name not in schema_ids:
                    schema_ids[name] = writer.register_schema(
                        name=name, encoding="jsonschema", data=json.dumps(SCHEMAS[name]).encode()
                    )
                channel_ids[topic] = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_ids[name]
                )
            sequence: dict[str, int] = {}
            for topic, t, msg in ordered:
                n = sequence[topic] = sequence.get(topic, -1) + 1
                writer.add_message(
                    channel_id=channel_ids[topic],
                    log_time=max(t, 0),
                    publish_time=max(t, 0),
                    sequence=n,
                    data=json.dumps(msg, separators=(",", ":")).encode(),
                )
            writer.finish()
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path
