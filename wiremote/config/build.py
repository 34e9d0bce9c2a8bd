"""Build the nodes, the world and the links of a run from a validated Config.

Shared by the simulator and the real-time services, so that both run exactly
the same configuration of the same classes.
"""

from __future__ import annotations

import math

import numpy as np

from netem import LinkModel, parse_profile
from wiremote.config.schema import Config
from wiremote.model.control import ControlGains
from wiremote.model.kinematics import RobotParams
from wiremote.model.slip import SlipTable, WorldSlip
from wiremote.model.trajectory import ReferencePath, TrajectorySpec
from wiremote.model.world import World
from wiremote.nodes.camera import CameraNode
from wiremote.nodes.clock import ClockSpec
from wiremote.nodes.controller import ControllerNode
from wiremote.nodes.cuts import Placement
from wiremote.nodes.node import CameraParams, DelayPredictor, LearnerParams, SyncParams
from wiremote.nodes.robot import RobotNode
from wiremote.nodes.strategies import make_strategy
from wiremote.topology import LINKS

# Independent random streams per purpose, all from the run's seed.
STREAMS = ("world", "camera", *LINKS)


def rngs(seed: int) -> dict[str, np.random.Generator]:
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children, strict=True)}


def robot_params(c: Config) -> RobotParams:
    return RobotParams(
        wheel_base_mm=c["robot.wheel_base_mm"],
        alpha_mm_s=c["robot.alpha_mm_s"],
        tick_ms=c["robot.tick_ms"],
        max_wheel_speed_mm_s=c["robot.max_wheel_speed_mm_s"],
        command_timeout_ms=c["robot.command_timeout_ms"],
    )


def path(c: Config) -> ReferencePath:
    return TrajectorySpec(
        kind=c["trajectory.kind"],
        size_mm=c["trajectory.size_mm"],
        waypoints_mm=tuple(tuple(p) for p in c["trajectory.waypoints_mm"]),
        file=c["trajectory.file"],
        closed=c["trajectory.closed"],
    ).build()


def _table(c: Config, which: str) -> SlipTable:
    return SlipTable(
        edges_mm_s=tuple(c["slip.edges_mm_s"]),
        mean_mm_s=tuple(c[f"slip.{which}_mean_mm_s"]),
        sd_mm_s=tuple(c[f"slip.{which}_sd_mm_s"]),
    )


def clock_spec(c: Config, node: str) -> ClockSpec:
    return ClockSpec(c[f"clocks.{node}.offset_s"], c[f"clocks.{node}.drift_ppm"])


def _common(c: Config) -> dict:
    return dict(
        placement=Placement.parse(c["placement.architecture"]),
        robot=robot_params(c),
        gains=ControlGains(
            theta_threshold_rad=math.radians(c["control.theta_threshold_deg"]),
            lookahead_mm=c["control.lookahead_mm"],
        ),
        path=path(c),
        prior=_table(c, "prior"),
        learner=LearnerParams(c["learner.interval_s"], c["learner.forgetting"], c["learner.prior_weight"]),
        sync=SyncParams(c["sync.fast_interval_ms"], 8, c["sync.interval_ms"]),
    )


def camera_node(c: Config, start_ns: int, rng: np.random.Generator) -> CameraNode:
    params = CameraParams(
        c["camera.fps"], c["camera.position_noise_mm"], math.radians(c["camera.heading_noise_deg"])
    )
    return CameraNode(params, rng, SyncParams(c["sync.fast_interval_ms"], 8, c["sync.interval_ms"]), start_ns)


def controller_node(c: Config, start_ns: int) -> ControllerNode:
    return ControllerNode(
        **_common(c),
        delay_predictor=DelayPredictor(
            c["controller.delay_predictor"],
            c["controller.predicted_delay_ms"],
            c["controller.delay_gain"],
            c["controller.applied_feedback"],
        ),
        strategy=make_strategy(
            c["sender.strategy"],
            c["sender.period_ms"],
            min_period_ms=c["sender.min_period_ms"],
            max_period_ms=c["sender.max_period_ms"],
            watchdog_ms=c["robot.command_timeout_ms"],
            optimal=dict(
                step_ratio=c["sender.optimal.step_ratio"],
                precision=c["sender.optimal.precision"],
                max_probe_ms=c["sender.optimal.max_probe_ms"],
                probe_fraction=c["sender.optimal.probe_fraction"],
            ),
            acp=dict(
                step_backlog=c["sender.acp.step_backlog"],
                objective=c["sender.acp.objective"],
                min_epoch_ms=c["sender.acp.min_epoch_ms"],
            ),
        ),
        start_ns=start_ns,
    )


def robot_node(c: Config, start_ns: int) -> RobotNode:
    return RobotNode(**_common(c), start_ns=start_ns)


def world(c: Config, rng: np.random.Generator, start_ns: int = 0) -> World:
    slip = WorldSlip(_table(c, "world"), c["slip.interval_s"], rng)
    return World(robot_params(c), path(c).start_pose(), slip, start_ns)


def link_models(c: Config, streams: dict[str, np.random.Generator]) -> dict[str, LinkModel]:
    return {name: LinkModel(parse_profile(c.link(name)), streams[name]) for name in LINKS}
