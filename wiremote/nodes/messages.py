"""Everything that crosses a link, as small frozen dataclasses.

Every message carries `seq` (per sender and stream) and `sent_ns`, the
sender's clock at sending, integer nanoseconds. A stream is the message's type.
Times inside a message are in its sender's clock unless a field says otherwise;
the receiver converts them into its own at the boundary (wiremote.nodes.clock).

The stage messages are what crosses the wireless link at each placement cut: the
controller runs steps 1..k and sends what step k produced (one per cut, and at cut 5
a second that says when to act, for control.act_at = planned). Each is built here
from the parts it carries (below); wiremote.nodes.cuts says which cut sends which.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Final, Protocol, TypeAlias

__all__ = [
    "AppliedCommand",
    "CarriesObservation",
    "CarriesPrediction",
    "CarriesProgress",
    "CarriesSlip",
    "CarriesTarget",
    "CarriesWheels",
    "Message",
    "ModelledPose",
    "PART_FIELDS",
    "PART_PROTOCOLS",
    "PlannedWheelCommand",
    "STAGE_MESSAGE_PARTS",
    "Observation",
    "PoseEstimate",
    "PredictedPose",
    "RelayedObservation",
    "RobotStatus",
    "StageMessage",
    "Stamped",
    "StatusEcho",
    "SyncReply",
    "SyncRequest",
    "TargetedPose",
    "WheelCommand",
]


@dataclass(frozen=True, slots=True)
class Observation:
    """Camera → controller: the pose seen at `capture_ns` (camera clock)."""

    seq: int
    sent_ns: int
    capture_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float


# --- stage messages, controller → robot --------------------------------------------
# A stage message is (seq, sent_ns, *parts): each part a run of typed fields. The parts are
# declared once, as the Protocols below (a part's fields are its read-only properties, in
# order, with their types); the stage messages are built from them, one line each, and the
# codec, PROTOCOL.md's table (tests/wire/test_vectors.py) and the cut table read them from there.


class Stamped(Protocol):
    """Any message: its sequence number and its sender's clock at sending (ns)."""

    @property
    def seq(self) -> int:
        """Sequence number, per sender and stream."""

    @property
    def sent_ns(self) -> int:
        """The sender's clock at sending, ns."""


class CarriesObservation(Stamped, Protocol):
    """A stage message with the camera's observation (part `observation`), its capture time in
    the controller's clock (estimated from cut 1 on)."""

    @property
    def obs_seq(self) -> int:
        """The camera's sequence number of the observation."""

    @property
    def capture_ns(self) -> int:
        """When the camera captured it, the controller's clock, ns."""

    @property
    def x_mm(self) -> float:
        """The observed (or estimated) position, mm."""

    @property
    def y_mm(self) -> float:
        """The observed (or estimated) position, mm."""

    @property
    def theta_rad(self) -> float:
        """The observed (or estimated) heading, rad."""


class CarriesPrediction(Stamped, Protocol):
    """A stage message with step 3's pose for `act_ns` (part `prediction`)."""

    @property
    def act_ns(self) -> int:
        """When the robot is predicted to act on it, the controller's clock, ns."""

    @property
    def x_mm(self) -> float:
        """The predicted position at act_ns, mm."""

    @property
    def y_mm(self) -> float:
        """The predicted position at act_ns, mm."""

    @property
    def theta_rad(self) -> float:
        """The predicted heading at act_ns, rad."""


class CarriesProgress(Stamped, Protocol):
    """A stage message with the controller's progress along the path before step 4 on its
    prediction (part `progress`): the robot's step 4 starts from it, so both sides select the
    same target from the same pose (wiremote.model.trajectory.select_target)."""

    @property
    def progress_mm(self) -> float:
        """The progress along the path, mm."""


class CarriesTarget(Stamped, Protocol):
    """A stage message with step 4's target point (part `target`)."""

    @property
    def target_x_mm(self) -> float:
        """The target point on the path, mm."""

    @property
    def target_y_mm(self) -> float:
        """The target point on the path, mm."""


class CarriesSlip(Stamped, Protocol):
    """A stage message with step 2's per-bin mean wheel errors, mm/s (part `slip`)."""

    @property
    def slip_left_mm_s(self) -> tuple[float, ...]:
        """The left wheel's mean speed error per speed bin, mm/s."""

    @property
    def slip_right_mm_s(self) -> tuple[float, ...]:
        """The right wheel's mean speed error per speed bin, mm/s."""


class CarriesWheels(Stamped, Protocol):
    """A stage message with step 5's commanded wheel speeds, mm/s (part `wheels`)."""

    @property
    def left_mm_s(self) -> float:
        """The commanded left wheel speed, mm/s."""

    @property
    def right_mm_s(self) -> float:
        """The commanded right wheel speed, mm/s."""


# Each part by name: its Protocol.
PART_PROTOCOLS: Final[dict[str, type]] = {
    "observation": CarriesObservation,
    "prediction": CarriesPrediction,
    "progress": CarriesProgress,
    "target": CarriesTarget,
    "slip": CarriesSlip,
    "wheels": CarriesWheels,
}


def _part_fields(protocol: type) -> tuple[tuple[str, str], ...]:
    """A part's (field, annotation) pairs: its Protocol's own properties, in declaration order.
    The annotations are the source's text (postponed annotations), as the codec reads them."""
    fields = []
    for name, member in vars(protocol).items():
        if isinstance(member, property):
            annotation = member.fget.__annotations__["return"] if member.fget else "object"
            fields.append((name, annotation if isinstance(annotation, str) else annotation.__name__))
    return tuple(fields)


# The fields of each part of a stage message, after (seq, sent_ns), with their annotations.
PART_FIELDS: Final[dict[str, tuple[tuple[str, str], ...]]] = {
    part: _part_fields(protocol) for part, protocol in PART_PROTOCOLS.items()
}


# Each stage message: the parts it carries, in field order.
STAGE_MESSAGE_PARTS: Final[dict[type, tuple[str, ...]]] = {}


def _stage_message(name: str, parts: tuple[str, ...], doc: str) -> type[Any]:
    """The frozen dataclass (seq, sent_ns, *the parts' fields, in order) of one cut. Typed as
    Any to mypy: the nodes read a stage message through its parts' Protocols."""
    fields = [("seq", "int"), ("sent_ns", "int")] + [f for part in parts for f in PART_FIELDS[part]]
    cls = dataclasses.make_dataclass(name, fields, frozen=True, slots=True, namespace={"__doc__": doc})
    cls.__module__ = __name__  # pickled and printed as this module's, like a written class
    STAGE_MESSAGE_PARTS[cls] = parts
    return cls


# The stage message of each cut: its name, the parts it carries and what it is.
RelayedObservation = _stage_message(
    "RelayedObservation",
    ("observation",),
    "Cut 0 (architecture `robot`): the observation, capture time re-stamped into the controller's clock.",
)
PoseEstimate = _stage_message(
    "PoseEstimate", ("observation",), "Cut 1: step 1's pose, estimated at capture time."
)
ModelledPose = _stage_message(
    "ModelledPose",
    ("observation", "slip"),
    "Cut 2: the estimate plus step 2's slip model (per-bin mean error, mm/s).",
)
PredictedPose = _stage_message(
    "PredictedPose",
    ("prediction", "progress", "slip"),
    "Cut 3: step 3's pose predicted for `act_ns` (when the robot will act on it), and the progress"
    " along the path that the robot's step 4 starts from.",
)
TargetedPose = _stage_message(
    "TargetedPose", ("prediction", "target", "slip"), "Cut 4: the predicted pose and step 4's target point."
)
WheelCommand = _stage_message(
    "WheelCommand", ("wheels",), "Cut 5 (architecture `controller`): commanded wheel speeds v'."
)
PlannedWheelCommand = _stage_message(
    "PlannedWheelCommand",
    ("prediction", "wheels"),
    "Cut 5 with control.act_at = planned: the wheel speeds, and the pose step 3 predicted for"
    " `act_ns`, the time they were planned to act (the robot holds them until then).",
)

# Any stage message: what the controller sends the robot at some cut (one of those above).
StageMessage: TypeAlias = Stamped


# --- robot → controller -----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AppliedCommand:
    """A change of the robot's wheel command, from `applied_ns` (robot clock) on."""

    source_seq: int  # seq of the stage message it came from (-1: a watchdog's stop)
    applied_ns: int
    left_mm_s: float
    right_mm_s: float


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """Robot → controller, every tick: the recent command changes and echoes of the stream.

    `applied` repeats the last few changes so that a lost status loses nothing;
    `echo_seqs`/`echo_received_ns` name every stage message that arrived since the
    previous status and when (robot clock), so the sender measures the delay of each
    one, not only of the newest (which would bias the delay low at short periods).
    """

    seq: int
    sent_ns: int
    applied: tuple[AppliedCommand, ...]
    echo_seqs: tuple[int, ...]
    echo_received_ns: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class StatusEcho:
    """Controller → robot, only when the robot's status stream has an adaptive strategy:
    which statuses arrived and their one-way delay (the controller's clock-synchronised
    estimate, at least 0), so the robot's strategy sees what the controller saw."""

    seq: int
    sent_ns: int
    echo_seqs: tuple[int, ...]
    echo_delay_ns: tuple[int, ...]


# --- clock synchronisation, any pair ------------------------------------------------

# How long a sync exchange stays useful (ns): the wire refuses an older sync message as stale
# (wiremote.wire.codec.LIFESPAN_NS), and a node waits that long for a reply.
SYNC_LIFESPAN_NS: Final = 2_000_000_000


@dataclass(frozen=True, slots=True)
class SyncRequest:
    """Any node → a peer: asks for the peer's clock (t1 = `sent_ns`, the requester's clock)."""

    seq: int
    sent_ns: int  # t1, requester's clock


@dataclass(frozen=True, slots=True)
class SyncReply:
    """The peer's answer: t2 (received) and t3 (`sent_ns`) in its clock, t1 echoed."""

    seq: int
    sent_ns: int  # t3, replier's clock
    request_seq: int
    request_sent_ns: int  # t1, echoed
    request_received_ns: int  # t2, replier's clock


# Any message that crosses a link (the codec's streams).
Message: TypeAlias = Observation | StageMessage | RobotStatus | StatusEcho | SyncRequest | SyncReply
