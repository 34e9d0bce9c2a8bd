"""Where the five control steps are cut, as one table the nodes read instead of branching.

Cut k: the controller runs steps 1..k, the robot k+1..5, and what step k
produced crosses the wireless link as the cut's stage message. Everything a
node does differently per cut follows from its row of `CUTS`:

    cut  controller              robot                     stage message        carries
    0    —                       estimate..control         RelayedObservation   observation
    1    estimate                error_model..control      PoseEstimate         observation
    2    estimate, error_model   predict..control          ModelledPose         observation, slip
    3    ..predict               target, control           PredictedPose        prediction, progress, slip
    4    ..target                control                   TargetedPose         prediction, target, slip
    5    ..control               (applies the wheels)      WheelCommand         wheels

A stage message is (seq, sent_ns, *parts): each part a run of its fields, in
order (`STAGE_PARTS`, declared once as the parts' Protocols in wiremote.nodes.messages,
whose stage messages name their parts), so a node builds and reads it from the row alone.

With control.act_at = planned (`PLANNED_CUTS`, a playout buffer), the robot at cuts 3-5
holds each stage message until the time the controller planned it to act (the
prediction's `act_ns`, in the controller's clock, which the robot then estimates: it
synchronises with the controller), and cut 5 sends PlannedWheelCommand, its wheels with
the prediction they were computed for.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Final

from wiremote.nodes.messages import (
    PART_FIELDS,
    STAGE_MESSAGE_PARTS,
    ModelledPose,
    PlannedWheelCommand,
    PoseEstimate,
    PredictedPose,
    RelayedObservation,
    StageMessage,
    TargetedPose,
    WheelCommand,
)

__all__ = [
    "ACT_AT",
    "ARCHITECTURES",
    "CUTS",
    "PLANNED_CUTS",
    "STAGE_MESSAGES",
    "STAGE_MESSAGE_TYPES",
    "STAGE_PARTS",
    "STEPS",
    "Cut",
    "Placement",
]

STEPS: Final = ("estimate", "error_model", "predict", "target", "control")
ARCHITECTURES: Final = {"robot": 0, "controller": 5}
# When the robot acts on a stage message (control.act_at): at its first tick after the message
# arrives, or at the tick nearest the time the controller planned it for (cuts 3-5).
ACT_AT: Final = ("arrival", "planned")

# The fields of each part of a stage message, after (seq, sent_ns), by part (their Protocols:
# CarriesObservation, ...): the camera's observation, step 3's pose for the time the robot will
# act on it, the progress along the path step 4 starts from, step 4's point on the path, step 2's
# per-bin mean errors, step 5's speeds v'.
STAGE_PARTS: Final[dict[str, tuple[str, ...]]] = {
    part: tuple(name for name, _ in fields) for part, fields in PART_FIELDS.items()
}


@dataclass(frozen=True)
class Cut:
    """One row of the table: what each side of cut `index` runs, sends and synchronises."""

    index: int
    controller_steps: tuple[str, ...]
    robot_steps: tuple[str, ...]
    stage_message: type[StageMessage]
    # Whose clock each node estimates: the controller converts the camera's capture
    # times and the robot's reports; the robot converts capture times only when the
    # stage message carries an observation.
    controller_syncs_with: tuple[str, ...]
    robot_syncs_with: tuple[str, ...]
    # The robot holds each stage message until its prediction's act_ns (PLANNED_CUTS).
    holds_until_planned: bool = False

    @property
    def stage_parts(self) -> tuple[str, ...]:
        """What the stage message carries, in field order (keys of STAGE_PARTS)."""
        return STAGE_MESSAGE_PARTS[self.stage_message]

    def controller_runs(self, step: str) -> bool:
        """Whether the controller runs `step` (one of STEPS)."""
        return step in self.controller_steps

    def robot_runs(self, step: str) -> bool:
        """Whether the robot runs `step` (one of STEPS)."""
        return step in self.robot_steps

    def carries(self, part: str) -> bool:
        """Whether the stage message carries `part` (a key of STAGE_PARTS)."""
        return part in self.stage_parts

    @property
    def robot_acts_every_tick(self) -> bool:
        """The robot predicts itself to each tick from the last observation; otherwise it acts
        once on each stage message and holds the wheels until the next."""
        return self.robot_runs("predict")

    @property
    def checks_observation_age(self) -> str:
        """Which node holds the wheels when its newest observation is too old to act on
        (control.max_observation_age_ms): the one that runs step 5 and knows the capture time.

        The robot at cuts 0-2, where the stage message carries the observation; the controller
        at cut 5, which then sends a stop command. At cuts 3 and 4 the robot runs step 5 on a
        prediction that carries no capture time, so the controller, which predicts from the
        observation, withholds the stage message and the robot's command watchdog
        (robot.command_timeout_ms) stops the wheels.
        """
        return "robot" if self.carries("observation") else "controller"

    @property
    def controller_commands(self) -> bool:
        """The controller decides the wheel speeds, so it can log what it sent (architecture 1)."""
        return self.controller_runs("control")


_CONTROLLER_PEERS = ("camera", "robot")

CUTS: Final = (
    Cut(0, (), STEPS, RelayedObservation, _CONTROLLER_PEERS, ("controller",)),
    Cut(1, STEPS[:1], STEPS[1:], PoseEstimate, _CONTROLLER_PEERS, ("controller",)),
    Cut(2, STEPS[:2], STEPS[2:], ModelledPose, _CONTROLLER_PEERS, ("controller",)),
    Cut(3, STEPS[:3], STEPS[3:], PredictedPose, _CONTROLLER_PEERS, ()),
    Cut(4, STEPS[:4], STEPS[4:], TargetedPose, _CONTROLLER_PEERS, ()),
    Cut(5, STEPS, (), WheelCommand, _CONTROLLER_PEERS, ()),
)


# control.act_at = planned: the rows of cuts 3-5 hold each stage message until its act time,
# which the robot reads in the controller's clock; cut 5's message carries it.
PLANNED_CUTS: Final = CUTS[:3] + tuple(
    dataclasses.replace(
        row,
        robot_syncs_with=("controller",),
        holds_until_planned=True,
        stage_message=PlannedWheelCommand if row.stage_message is WheelCommand else row.stage_message,
    )
    for row in CUTS[3:]
)

# The stage message of each cut, indexed by cut (CUTS' column, for its readers by type).
STAGE_MESSAGES: Final[tuple[type[StageMessage], ...]] = tuple(row.stage_message for row in CUTS)
# Every stage message, of either table.
STAGE_MESSAGE_TYPES: Final[tuple[type[StageMessage], ...]] = (*STAGE_MESSAGES, PlannedWheelCommand)


@dataclass(frozen=True)
class Placement:
    """Where the pipeline is cut: the controller runs steps 1..cut, the robot cut+1..5; and
    when the robot acts on a stage message (`act_at`, one of ACT_AT)."""

    cut: int
    act_at: str = "arrival"

    def __post_init__(self) -> None:
        if not 0 <= self.cut <= 5:
            raise ValueError(f"a cut index is 0..5, got {self.cut}")
        if self.act_at not in ACT_AT:
            raise ValueError(f"expected act_at to be one of {', '.join(ACT_AT)}, got {self.act_at!r}")

    @classmethod
    def parse(cls, value: str | int, act_at: str = "arrival") -> Placement:
        """'controller', 'robot' or a cut index 0..5 (an int or its digits)."""
        if isinstance(value, str) and value in ARCHITECTURES:
            return cls(ARCHITECTURES[value], act_at)
        try:
            cut = int(value)
        except (TypeError, ValueError):
            cut = -1
        if not 0 <= cut <= 5:
            raise ValueError(f"expected 'controller', 'robot' or a cut index 0..5, got {value!r}")
        return cls(cut, act_at)

    @property
    def name(self) -> str:
        """The architecture's name: 'robot', 'controller' or 'cutK'."""
        for name, cut in ARCHITECTURES.items():
            if cut == self.cut:
                return name
        return f"cut{self.cut}"

    @property
    def row(self) -> Cut:
        """This cut's row of CUTS (of PLANNED_CUTS with act_at = planned)."""
        return (PLANNED_CUTS if self.act_at == "planned" else CUTS)[self.cut]

    @property
    def stage_message(self) -> type[StageMessage]:
        """The message type that crosses the wireless link."""
        return self.row.stage_message
