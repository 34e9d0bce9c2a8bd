"""Everything that crosses a link, as small frozen dataclasses.

Every message carries `seq` (per sender and stream) and `sent_ns`, the
sender's clock at sending, integer nanoseconds. A stream is the message's type.
Times inside a message are in its sender's clock unless a field says otherwise;
the receiver converts them into its own at the boundary (wiremote.nodes.clock).

The six stage payloads are what crosses the wireless link at each placement cut:
the controller runs steps 1..k and sends what step k produced (which parts
each carries, and in which field order, is the table in wiremote.nodes.cuts).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Observation:
    """Camera → controller: the pose seen at `capture_ns` (camera clock)."""

    seq: int
    sent_ns: int
    capture_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float


# --- stage payloads, controller → robot --------------------------------------------


@dataclass(frozen=True, slots=True)
class RelayedObservation:
    """Cut 0 (architecture `robot`): the observation, capture time re-stamped into the controller's clock."""

    seq: int
    sent_ns: int
    obs_seq: int
    capture_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """Cut 1: the output of step 1, the pose estimated at capture time."""

    seq: int
    sent_ns: int
    obs_seq: int
    capture_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float


@dataclass(frozen=True, slots=True)
class ModelledPose:
    """Cut 2: the estimate plus the slip model of step 2 (per-bin mean error, mm/s)."""

    seq: int
    sent_ns: int
    obs_seq: int
    capture_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float
    slip_left_mm_s: tuple[float, ...]
    slip_right_mm_s: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class PredictedPose:
    """Cut 3: step 3's pose predicted for `act_ns`, when the robot will act on it."""

    seq: int
    sent_ns: int
    act_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float
    slip_left_mm_s: tuple[float, ...]
    slip_right_mm_s: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class TargetedPose:
    """Cut 4: the predicted pose and step 4's target point."""

    seq: int
    sent_ns: int
    act_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float
    target_x_mm: float
    target_y_mm: float
    slip_left_mm_s: tuple[float, ...]
    slip_right_mm_s: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """Cut 5 (architecture `controller`): commanded wheel speeds v'."""

    seq: int
    sent_ns: int
    left_mm_s: float
    right_mm_s: float


STAGE_MESSAGES = (
    RelayedObservation,
    PoseEstimate,
    ModelledPose,
    PredictedPose,
    TargetedPose,
    WheelCommand,
)


# --- robot → controller -----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AppliedCommand:
    """A change of the robot's wheel command, from `applied_ns` (robot clock) on."""

    source_seq: int  # seq of the stage message it came from (-1: watchdog stop)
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


# --- clock synchronisation, any pair ------------------------------------------------


@dataclass(frozen=True, slots=True)
class SyncRequest:
    seq: int
    sent_ns: int  # t1, requester's clock


@dataclass(frozen=True, slots=True)
class SyncReply:
    seq: int
    sent_ns: int  # t3, replier's clock
    request_seq: int
    request_sent_ns: int  # t1, echoed
    request_received_ns: int  # t2, replier's clock

