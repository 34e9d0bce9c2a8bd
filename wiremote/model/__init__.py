"""The physical model: kinematics, wheel slip, reference paths, the control law and the world.

Pure numerics: no clock, socket, file or unseeded randomness (random draws take a Generator).
The package re-exports each module's `__all__`.
"""

from wiremote.model.control import ControlGains, ControlLaw
from wiremote.model.kinematics import Pose, RobotParams, integrate, step_pose, wrap_angle
from wiremote.model.slip import (
    PRIOR_SLIP,
    WORLD_SLIP,
    BinnedErrorModel,
    SlipTable,
    WorldSlip,
    apply_error,
    estimate_slip,
)
from wiremote.model.trajectory import (
    SAMPLE_SPACING_MM,
    ReferencePath,
    TargetSelector,
    TrajectorySpec,
    circle,
    figure_eight,
    line,
    polyline,
    waypoints_from_csv,
)
from wiremote.model.world import World

__all__ = [
    # control
    "ControlGains",
    "ControlLaw",
    # kinematics
    "Pose",
    "RobotParams",
    "integrate",
    "step_pose",
    "wrap_angle",
    # slip
    "PRIOR_SLIP",
    "WORLD_SLIP",
    "BinnedErrorModel",
    "SlipTable",
    "WorldSlip",
    "apply_error",
    "estimate_slip",
    # trajectory
    "SAMPLE_SPACING_MM",
    "ReferencePath",
    "TargetSelector",
    "TrajectorySpec",
    "circle",
    "figure_eight",
    "line",
    "polyline",
    "waypoints_from_csv",
    # world
    "World",
]
