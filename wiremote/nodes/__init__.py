"""The sans-IO nodes: the five-step pipeline and its cuts, camera, controller and robot, clocks,
messages, events and send strategies. Inputs carry `now`; outputs are datagrams, events, a deadline.

Pure: no clock, socket or unseeded randomness. The package re-exports each module's `__all__`,
lazily (PEP 562): the codec reads `messages` alone, which should not load numpy with the nodes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from wiremote._reexport import lazy_reexports

if TYPE_CHECKING:
    from wiremote.nodes.camera import (
        CameraNode,
    )
    from wiremote.nodes.clock import (
        ClockSpec,
        PeerClock,
        next_slot_ns,
    )
    from wiremote.nodes.controller import (
        ControllerNode,
    )
    from wiremote.nodes.cuts import (
        ARCHITECTURES,
        CUTS,
        STAGE_PARTS,
        STEPS,
        Cut,
        Placement,
    )
    from wiremote.nodes.events import (
        ClockSample,
        CommandApplied,
        Event,
        ObservationUsed,
        PeerRestarted,
        Rejected,
        SlipLearned,
        StageSent,
        StreamDelay,
        Tick,
        Watchdog,
    )
    from wiremote.nodes.messages import (
        STAGE_MESSAGES,
        AppliedCommand,
        CarriesObservation,
        CarriesPrediction,
        CarriesSlip,
        CarriesTarget,
        CarriesWheels,
        Message,
        ModelledPose,
        Observation,
        PoseEstimate,
        PredictedPose,
        RelayedObservation,
        RobotStatus,
        StageMessage,
        Stamped,
        SyncReply,
        SyncRequest,
        TargetedPose,
        WheelCommand,
    )
    from wiremote.nodes.node import (
        MAX_ECHOES_PER_STATUS,
        STOP,
        CameraParams,
        DelayPredictor,
        LearnerParams,
        Node,
        SyncParams,
    )
    from wiremote.nodes.pipeline import (
        CommandHistory,
        Entry,
        PoseEstimator,
        Predictor,
        Segment,
        SlipLearner,
        expected_segments,
        predict_pose,
    )
    from wiremote.nodes.robot import (
        RobotNode,
    )
    from wiremote.nodes.strategies import (
        AcpParams,
        AgeControl,
        FixedPeriod,
        OptimalParams,
        PeriodDelayOptimiser,
        SendStrategy,
        make_strategy,
    )

# Per module, the names the package re-exports (its `__all__`; a name two modules export,
# from the one that defines it). tests/test_docstrings.py checks this against `__all__`.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "camera": ("CameraNode",),
    "clock": (
        "ClockSpec",
        "PeerClock",
        "next_slot_ns",
    ),
    "controller": ("ControllerNode",),
    "cuts": (
        "ARCHITECTURES",
        "CUTS",
        "STAGE_PARTS",
        "STEPS",
        "Cut",
        "Placement",
    ),
    "events": (
        "ClockSample",
        "CommandApplied",
        "Event",
        "ObservationUsed",
        "PeerRestarted",
        "Rejected",
        "SlipLearned",
        "StageSent",
        "StreamDelay",
        "Tick",
        "Watchdog",
    ),
    "messages": (
        "STAGE_MESSAGES",
        "AppliedCommand",
        "CarriesObservation",
        "CarriesPrediction",
        "CarriesSlip",
        "CarriesTarget",
        "CarriesWheels",
        "Message",
        "ModelledPose",
        "Observation",
        "PoseEstimate",
        "PredictedPose",
        "RelayedObservation",
        "RobotStatus",
        "StageMessage",
        "Stamped",
        "SyncReply",
        "SyncRequest",
        "TargetedPose",
        "WheelCommand",
    ),
    "node": (
        "MAX_ECHOES_PER_STATUS",
        "STOP",
        "CameraParams",
        "DelayPredictor",
        "LearnerParams",
        "Node",
        "SyncParams",
    ),
    "pipeline": (
        "CommandHistory",
        "Entry",
        "PoseEstimator",
        "Predictor",
        "Segment",
        "SlipLearner",
        "expected_segments",
        "predict_pose",
    ),
    "robot": ("RobotNode",),
    "strategies": (
        "AcpParams",
        "AgeControl",
        "FixedPeriod",
        "OptimalParams",
        "PeriodDelayOptimiser",
        "SendStrategy",
        "make_strategy",
    ),
}

__all__ = [
    # camera
    "CameraNode",
    # clock
    "ClockSpec",
    "PeerClock",
    "next_slot_ns",
    # controller
    "ControllerNode",
    # cuts
    "ARCHITECTURES",
    "CUTS",
    "STAGE_PARTS",
    "STEPS",
    "Cut",
    "Placement",
    # events
    "ClockSample",
    "CommandApplied",
    "Event",
    "ObservationUsed",
    "PeerRestarted",
    "Rejected",
    "SlipLearned",
    "StageSent",
    "StreamDelay",
    "Tick",
    "Watchdog",
    # messages
    "STAGE_MESSAGES",
    "AppliedCommand",
    "CarriesObservation",
    "CarriesPrediction",
    "CarriesSlip",
    "CarriesTarget",
    "CarriesWheels",
    "Message",
    "ModelledPose",
    "Observation",
    "PoseEstimate",
    "PredictedPose",
    "RelayedObservation",
    "RobotStatus",
    "StageMessage",
    "Stamped",
    "SyncReply",
    "SyncRequest",
    "TargetedPose",
    "WheelCommand",
    # node
    "MAX_ECHOES_PER_STATUS",
    "STOP",
    "CameraParams",
    "DelayPredictor",
    "LearnerParams",
    "Node",
    "SyncParams",
    # pipeline
    "CommandHistory",
    "Entry",
    "PoseEstimator",
    "Predictor",
    "Segment",
    "SlipLearner",
    "expected_segments",
    "predict_pose",
    # robot
    "RobotNode",
    # strategies
    "AcpParams",
    "AgeControl",
    "FixedPeriod",
    "OptimalParams",
    "PeriodDelayOptimiser",
    "SendStrategy",
    "make_strategy",
]

__getattr__, __dir__ = lazy_reexports(__name__, _EXPORTS, globals())
