"""A node (re)started mid-run, with the robot out on the path: the side that runs step 4 re-finds
the progress from its first observation (wiremote.model.trajectory.refind_progress) instead of
starting from the path's start, at every cut; the controller also re-finds it when the robot's
process (which hosts the world in the services) restarted."""

from __future__ import annotations

import math
from typing import cast

import pytest

from wiremote.config import build
from wiremote.config.build import controller_node, robot_node
from wiremote.config.resolution import resolve
from wiremote.model.kinematics import Pose
from wiremote.nodes.cuts import CUTS
from wiremote.nodes.messages import CarriesProgress, CarriesTarget, Observation, WheelCommand

MS = 1_000_000
START_NS = 20_000 * MS  # the new process starts 20 s into the run (all clocks agree here)
ROBOT_AT_MM = 1300.0  # on the figure-eight's left lobe, 530 mm along the path from its start


def config(cut: int):
    return resolve(overrides=[f"placement.architecture={cut}"])


def on_path(config, s_mm: float) -> Pose:
    """The pose on the configured path at arc length s_mm, heading along it."""
    path = build.path(config)
    (x0, y0), (x1, y1) = path.point_at(s_mm - 1.0), path.point_at(s_mm + 1.0)
    return Pose(*path.point_at(s_mm), math.atan2(y1 - y0, x1 - x0))


def fresh_controller(cut: int):
    """A controller just started, its clocks of the camera and the robot known (offset 0)."""
    c = controller_node(config(cut), START_NS)
    for peer in c.peer_clocks:
        c.peer_clocks[peer].add_sample(START_NS, START_NS, START_NS, START_NS)
    return c


def observe(c, seq: int, pose: Pose, now_ns: int):
    """The camera's observation of `pose`, captured 5 ms before now_ns; the stage message the
    controller then sends."""
    c.handle_message("camera", Observation(seq, now_ns - 5 * MS, now_ns - 5 * MS, *pose), now_ns)
    sent: list = []
    while not sent:  # sync requests may be due first
        c.handle_timer(max(now_ns, c.next_timer_ns()))
        sent = [m for _, m in c.take_outgoing() if type(m) is c.row.stage_message]
    c.take_events()
    (stage,) = sent
    return stage


@pytest.mark.parametrize("cut", [3, 4, 5])
def test_a_new_controller_selects_from_the_robots_pose(cut):
    """Cuts 3-5: the controller's step 4 starts where the robot is, its first message says so (cut 3
    its progress, cut 4 its target), and the robot is driven on along the path, not turned round
    to head for the path's start."""
    c = fresh_controller(cut)
    pose = on_path(config(cut), ROBOT_AT_MM)
    stage = observe(c, 0, pose, START_NS + 40 * MS)
    assert type(stage) is CUTS[cut].stage_message
    assert c.pipeline.selector.progress_mm == pytest.approx(ROBOT_AT_MM, abs=2.0)
    path = c.pipeline.selector.path
    if cut == 3:
        assert cast(CarriesProgress, stage).progress_mm == pytest.approx(ROBOT_AT_MM, abs=2.0)
    if cut == 4:
        target = cast(CarriesTarget, stage)
        assert (target.target_x_mm, target.target_y_mm) == pytest.approx(
            path.point_at(ROBOT_AT_MM + 40.0), abs=2.0
        )
    # The command the controller derives (cut 5: sends) goes forwards on both wheels.
    left, right = c._pending[-1][2:4]
    assert left > 0 and right > 0
    if cut == 5:
        wheels = cast(WheelCommand, stage)
        assert (wheels.left_mm_s, wheels.right_mm_s) == (left, right)


@pytest.mark.parametrize("cut", [0, 1, 2])
def test_a_new_robot_selects_from_its_observed_pose(cut):
    """Cuts 0-2: the robot runs step 4 on the observation the stage message carries; a robot
    process started mid-run finds its progress there on its first tick."""
    c = fresh_controller(cut)
    r = robot_node(config(cut), START_NS)
    r.peer_clocks["controller"].add_sample(START_NS, START_NS, START_NS, START_NS)
    stage = observe(c, 0, on_path(config(cut), ROBOT_AT_MM), START_NS + 40 * MS)
    r.handle_message("controller", stage, START_NS + 42 * MS)
    r.handle_timer(START_NS + 50 * MS)
    assert r.control_state == "acting"
    assert r.pipeline.selector.progress_mm == pytest.approx(ROBOT_AT_MM, abs=2.0)
    left, right = r.wheels
    assert left > 0 and right > 0


def test_the_controller_refinds_the_progress_when_the_robot_restarts():
    """The robot's process hosts the world in the services: started again, the robot is back at
    the path's start, so the controller's progress no longer holds. It is re-found from the first
    observation after the restart (not from the one before it, still in hand)."""
    c = fresh_controller(5)
    cfg = config(5)
    now = START_NS + 40 * MS
    for seq in range(3):  # the robot out on the left lobe, moving on
        observe(c, seq, on_path(cfg, ROBOT_AT_MM + 2.0 * seq), now)
        now += 10 * MS
    # (The prediction runs a few mm ahead: the commands in flight, the predicted delay.)
    assert c.pipeline.selector.progress_mm == pytest.approx(ROBOT_AT_MM + 4.0, abs=10.0)
    c.peer_restarted("robot", now)
    c.handle_timer(c.next_timer_ns())  # a stage message from the observation before the restart
    assert [m for _, m in c.take_outgoing() if type(m) is WheelCommand]
    assert c.pipeline.selector.progress_mm == pytest.approx(ROBOT_AT_MM + 4.0, abs=10.0)
    start = build.path(cfg).start_pose()
    observe(c, 3, start, now + 600 * MS)
    assert c.pipeline.selector.progress_mm < 10.0  # at the start (the prediction a little ahead)
