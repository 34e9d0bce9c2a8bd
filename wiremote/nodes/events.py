"""What the nodes report for the run log: small immutable records, one CSV per type.

Times are the reporting node's clock, integer nanoseconds.
"""

from __future__ import annotations

from typing import NamedTuple, TypeAlias

__all__ = [
    "ClockSample",
    "CommandApplied",
    "Event",
    "ObservationUsed",
    "PeerRestarted",
    "Rejected",
    "SensingWatchdog",
    "SlipLearned",
    "StagePlayed",
    "StageSent",
    "StreamDelay",
    "Tick",
    "Watchdog",
]


class Tick(NamedTuple):
    """Robot: one integration/control tick."""

    t_ns: int
    lateness_ns: int
    left_mm_s: float  # commanded v' in force from this tick on
    right_mm_s: float


class CommandApplied(NamedTuple):
    """Robot: the wheel command changed."""

    t_ns: int
    source_seq: int
    left_mm_s: float
    right_mm_s: float


class Watchdog(NamedTuple):
    """Robot: wheels stopped for lack of fresh input (stopped=1), or control resumed (0)."""

    t_ns: int
    stopped: int
    silence_ns: int


class SensingWatchdog(NamedTuple):
    """The node that decides the wheel speeds stopped commanding motion because its newest
    observation was older than control.max_observation_age_ms (stopped=1), or resumed on a
    fresh one (0); age: now − capture, own clock."""

    t_ns: int
    stopped: int
    age_ns: int


class StageSent(NamedTuple):
    """Sender of the wireless stream: a stage message left."""

    t_ns: int
    seq: int
    cut: int


class StagePlayed(NamedTuple):
    """Robot, control.act_at = planned: a held stage message left the playout buffer at this
    tick (acted on, or superseded by a newer one due at the same tick). held: now − its
    arrival; late: now − the time it was planned for, the robot's clock (within half a tick of
    0 if it came in time; late > held: it came after that time; before the controller's clock
    is known, or when the plan was beyond the command timeout, the time is its arrival)."""

    t_ns: int
    seq: int
    held_ns: int
    late_ns: int


class StreamDelay(NamedTuple):
    """Controller: measured send→act delay of a stage message (clock-synchronised)."""

    t_ns: int
    seq: int
    delay_ns: int
    predicted_ns: int


class ObservationUsed(NamedTuple):
    """A node took a new observation as its latest: the controller at every cut, the robot
    when the stage message carries one (age: now − capture, own clock)."""

    t_ns: int
    obs_seq: int
    age_ns: int


class SlipLearned(NamedTuple):
    """The node that runs step 2 closed a window: one (wheel, bin) error estimate."""

    t_ns: int
    wheel: int  # 0 left, 1 right
    bin: int
    error_mm_s: float  # this window's least-squares estimate
    model_mean_mm_s: float


class ClockSample(NamedTuple):
    """A clock-synchronisation exchange with `peer` completed."""

    t_ns: int
    peer: str
    offset_ns: int  # estimated peer − own, after this sample
    delay_ns: int  # this exchange's round-trip delay


class Rejected(NamedTuple):
    """An input was refused, by the node or by its shell's codec (services log those too)."""

    t_ns: int
    reason: str  # malformed | auth | replay | stale | unexpected | implausible
    detail: str


class PeerRestarted(NamedTuple):
    """A peer came back as a new process: its sequence numbers and clock start again."""

    t_ns: int
    peer: str


class PeerMoved(NamedTuple):
    """A peer's datagrams now come from another address (its endpoint sends there from now on):
    a fresh, authentic datagram of a stream that peer sends this node alone came from it."""

    t_ns: int
    peer: str
    address: str  # the new one, HOST:PORT (a name in the simulator)
    was: str  # the one before


# Any record a node reports.
Event: TypeAlias = (
    Tick
    | CommandApplied
    | Watchdog
    | SensingWatchdog
    | StageSent
    | StagePlayed
    | StreamDelay
    | ObservationUsed
    | SlipLearned
    | ClockSample
    | Rejected
    | PeerRestarted
    | PeerMoved
)
