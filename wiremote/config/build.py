"""Build the nodes, the world and the links of a run from a validated Config.

Shared by the simulator and the real-time services, so that both run exactly
the same configuration of the same classes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from netem import LinkModel, SharedServer, parse_profile
from netem.traces import read_bounded_text
from wiremote.config.schema import Config, ConfigError
from wiremote.model.control import ControlGains
from wiremote.model.kinematics import RobotParams
from wiremote.model.slip import SlipTable, WorldSlip
from wiremote.model.trajectory import (
    MAX_WAYPOINT_FILE_BYTES,
    ReferencePath,
    TrajectorySpec,
    waypoints_from_csv,
)
from wiremote.model.world import World
from wiremote.nodes.camera import CameraNode
from wiremote.nodes.clock import ClockSpec
from wiremote.nodes.controller import ControllerNode
from wiremote.nodes.cuts import Placement
from wiremote.nodes.node import CameraParams, DelayPredictor, LearnerParams, SyncParams
from wiremote.nodes.robot import RobotNode
from wiremote.nodes.strategies import SendStrategy, make_strategy
from wiremote.topology import FORWARD_LINKS, LINKS, REVERSE_OF

__all__ = [
    "BUILD_ERRORS",
    "STREAMS",
    "camera_node",
    "check",
    "clock_spec",
    "control_gains",
    "controller_node",
    "link_model",
    "link_models",
    "path",
    "rngs",
    "robot_node",
    "robot_params",
    "sync_params",
    "status_strategy",
    "strategy",
    "world",
]

# Independent random streams per purpose, all from the run's seed.
# The seeded streams of a run, by name. New ones go at the end: a stream's seed depends on its
# index only (SeedSequence.spawn), so the others' draws stay as they were.
STREAMS = ("world", "camera", *LINKS, "sender")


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


def control_gains(c: Config) -> ControlGains:
    """Steps 4 and 5's tuning (control.*)."""
    return ControlGains(
        theta_threshold_rad=math.radians(c["control.theta_threshold_deg"]),
        lookahead_mm=c["control.lookahead_mm"],
    )


def sync_params(c: Config) -> SyncParams:
    """How often every node measures its peers' clocks (sync.*)."""
    return SyncParams(fast_interval_ms=c["sync.fast_interval_ms"], interval_ms=c["sync.interval_ms"])


def path(c: Config) -> ReferencePath:
    """The reference path; a `csv` path's file is read here (model/ reads no files)."""
    waypoints = tuple(tuple(p) for p in c["trajectory.waypoints_mm"])
    if c["trajectory.kind"] == "csv":
        # Bounded and non-blocking (a regular file only, never a FIFO or /dev/zero); InputFileError
        # (a ValueError) names the file in one line.
        text = read_bounded_text(c["trajectory.file"], MAX_WAYPOINT_FILE_BYTES)
        waypoints = tuple(tuple(p) for p in waypoints_from_csv(text, c["trajectory.file"]).tolist())
    return TrajectorySpec(
        kind=c["trajectory.kind"],
        size_mm=c["trajectory.size_mm"],
        waypoints_mm=waypoints,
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
        placement=Placement.parse(c["placement.architecture"], c["control.act_at"]),
        robot=robot_params(c),
        gains=control_gains(c),
        path=path(c),
        prior=_table(c, "prior"),
        learner=LearnerParams(c["learner.interval_s"], c["learner.forgetting"], c["learner.prior_weight"]),
        sync=sync_params(c),
        max_observation_age_ms=c["control.max_observation_age_ms"],
    )


def camera_node(c: Config, start_ns: int, rng: np.random.Generator) -> CameraNode:
    params = CameraParams(
        c["camera.fps"], c["camera.position_noise_mm"], math.radians(c["camera.heading_noise_deg"])
    )
    return CameraNode(params, rng, sync_params(c), start_ns)


def _strategy_tuning(c: Config) -> dict[str, dict[str, Any]]:
    """The optimiser's and ACP's tuning (sender.optimal.*, sender.acp.*), shared by both streams."""
    return {
        "optimal": dict(
            step_ratio=c["sender.optimal.step_ratio"],
            precision=c["sender.optimal.precision"],
            max_probe_ms=c["sender.optimal.max_probe_ms"],
            probe_fraction=c["sender.optimal.probe_fraction"],
        ),
        "acp": dict(
            step_backlog=c["sender.acp.step_backlog"],
            objective=c["sender.acp.objective"],
            min_epoch_ms=c["sender.acp.min_epoch_ms"],
        ),
    }


def strategy(c: Config) -> SendStrategy:
    """The send strategy of the wireless stream, from the sender.* keys."""
    return make_strategy(
        c["sender.strategy"],
        c["sender.period_ms"],
        min_period_ms=c["sender.min_period_ms"],
        max_period_ms=c["sender.max_period_ms"],
        watchdog_ms=c["robot.command_timeout_ms"],
        rng=rngs(c["seed"])["sender"],
        **_strategy_tuning(c),
    )


def status_strategy(c: Config) -> SendStrategy | None:
    """The send strategy of the robot's status stream, from the status_sender.* keys; None:
    a status with every robot tick (the default, `fixed` with period 0)."""
    name, period_ms = c["status_sender.strategy"], c["status_sender.period_ms"]
    if name == "fixed" and period_ms == 0:
        return None
    return make_strategy(
        name,
        period_ms or c["robot.tick_ms"],
        min_period_ms=c["status_sender.min_period_ms"],
        max_period_ms=c["status_sender.max_period_ms"],
        watchdog_ms=c["robot.command_timeout_ms"],
        **_strategy_tuning(c),
    )


def controller_node(c: Config, start_ns: int) -> ControllerNode:
    return ControllerNode(
        **_common(c),
        delay_predictor=DelayPredictor(
            c["controller.delay_predictor"],
            c["controller.predicted_delay_ms"],
            c["controller.delay_gain"],
            c["controller.applied_feedback"],
            c["control.plan_delay_quantile"],
        ),
        strategy=strategy(c),
        start_ns=start_ns,
        echo_status=c["status_sender.strategy"] != "fixed",
    )


def robot_node(c: Config, start_ns: int) -> RobotNode:
    return RobotNode(**_common(c), start_ns=start_ns, status_strategy=status_strategy(c))


def world(c: Config, rng: np.random.Generator, start_ns: int = 0) -> World:
    slip = WorldSlip(_table(c, "world"), c["slip.interval_s"], rng)
    return World(robot_params(c), path(c).start_pose(), slip, start_ns)


def servers(c: Config) -> dict[str, SharedServer | None]:
    """Per link direction, the server its `service` stage shares with its reverse
    (`links.<forward>_medium = "shared"`), or None for a server of its own."""
    out: dict[str, SharedServer | None] = dict.fromkeys(LINKS)
    for forward in FORWARD_LINKS:
        if c[f"links.{forward}_medium"] == "shared":
            out[forward] = out[REVERSE_OF[forward]] = SharedServer()
    return out


def link_models(c: Config, streams: dict[str, np.random.Generator]) -> dict[str, LinkModel]:
    shared = servers(c)
    return {name: link_model(c, name, streams[name], shared[name]) for name in LINKS}


def link_model(
    c: Config, name: str, rng: np.random.Generator, server: SharedServer | None = None
) -> LinkModel:
    """The model of one link direction, from `links.<name>`, its service at `server` if given."""
    return LinkModel(parse_profile(c.link(name)), rng, server)


# What a build step can raise on a value that passed the per-key checks: a parameter
# object refusing it, an int() of an overflowing float, a file that cannot be read.
BUILD_ERRORS = (ValueError, TypeError, OverflowError, ArithmeticError, OSError)


def check(c: Config) -> None:
    """Build, without running, everything a run builds from `c`; raise ConfigError on failure.

    Each step is tied to the key it mostly depends on, and the error names that key
    with the builder's own message, so a value that no per-key check catches still
    fails before anything runs, in one line, and never as a traceback.
    """
    streams = rngs(c["seed"])
    kind = c["trajectory.kind"]
    path_key = {"polyline": "trajectory.waypoints_mm", "csv": "trajectory.file"}.get(
        kind, "trajectory.size_mm"
    )
    start_ns: dict[str, int] = {}

    def clock_start(node: str) -> None:
        start_ns[node] = clock_spec(c, node).local_ns(0)

    steps: list[tuple[str, Callable[[], object]]] = [
        ("placement.architecture", lambda: Placement.parse(c["placement.architecture"])),
        (path_key, lambda: path(c)),
        ("slip.prior_mean_mm_s", lambda: _table(c, "prior")),
        ("slip.world_mean_mm_s", lambda: world(c, streams["world"])),
        ("sender.strategy", lambda: strategy(c)),
        ("status_sender.strategy", lambda: status_strategy(c)),
        *((f"clocks.{n}.offset_s", partial(clock_start, n)) for n in ("camera", "controller", "robot")),
        ("camera.fps", lambda: camera_node(c, start_ns["camera"], streams["camera"])),
        ("controller.delay_predictor", lambda: controller_node(c, start_ns["controller"])),
        ("robot.tick_ms", lambda: robot_node(c, start_ns["robot"])),
        *((f"links.{name}", partial(link_model, c, name, streams[name])) for name in LINKS),
    ]
    for key, step in steps:
        try:
            step()
        except BUILD_ERRORS as e:
            if isinstance(e, OSError):
                message = f"expected a readable file: {e.strerror or e}"
            else:
                message = f"expected a value the run can be built from ({e})"
            raise ConfigError(key, message) from None
