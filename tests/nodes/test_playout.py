"""control.act_at = planned, the playout buffer: the robot holds a stage message until the time
the controller planned it to act, and the controller plans for a quantile of the link's delay.

Driven by hand, as tests/nodes/test_cuts.py: the robot's clock is ROBOT_OFF_NS ahead of the
controller's (= true time), the wireless link takes 2 ms each way, the robot ticks every 10 ms.
"""

from __future__ import annotations

import pytest

from wiremote.config.build import controller_node, robot_node
from wiremote.config.resolution import resolve
from wiremote.config.schema import ConfigError
from wiremote.nodes import events as ev
from wiremote.nodes.cuts import PLANNED_CUTS, Placement
from wiremote.nodes.messages import (
    PlannedWheelCommand,
    PredictedPose,
    RobotStatus,
    SyncReply,
    SyncRequest,
    WheelCommand,
)
from wiremote.nodes.node import STOP, DelayQuantile

MS = 1_000_000
ROBOT_OFF_NS = 7_000 * MS
POSE = (20.0, 0.0, 0.3)
COMMAND = (100.0, 120.0)  # mm/s, within the saturation


def planned(cut: int = 5, *extra: str):
    return resolve(overrides=[f"placement.architecture={cut}", "control.act_at=planned", *extra])


def robot_at(true_ns: int) -> int:
    return true_ns + ROBOT_OFF_NS


def synced_robot(config):
    """A robot at 4 ms that knows the controller's clock: its request at 0, the reply at 2 ms."""
    robot = robot_node(config, robot_at(0))
    robot.handle_timer(robot_at(0))
    [request] = [m for peer, m in robot.take_outgoing() if type(m) is SyncRequest]
    robot.handle_message(
        "controller", SyncReply(0, 2 * MS, request.seq, request.sent_ns, 2 * MS), robot_at(4 * MS)
    )
    assert robot.peer_clocks["controller"].to_local(33 * MS) == robot_at(33 * MS)
    robot.take_events()
    return robot


def ticks_until(robot, true_ms: int) -> list[tuple[int, tuple[float, float]]]:
    """The robot's ticks (10, 20, ... ms) up to `true_ms`: (true ms, the wheels after it)."""
    out = []
    while robot.next_timer_ns() <= robot_at(true_ms * MS):
        now = robot.next_timer_ns()
        robot.handle_timer(now)
        if now % (10 * MS) == 0:
            out.append(((now - ROBOT_OFF_NS) // MS, robot.wheels))
    return out


def command(seq: int, sent_ms: int, act_ms: int) -> PlannedWheelCommand:
    return PlannedWheelCommand(seq, sent_ms * MS, act_ms * MS, *POSE, *COMMAND)


def test_the_planned_rows_hold_at_cuts_3_to_5_and_cut_5_says_when():
    assert [row.holds_until_planned for row in PLANNED_CUTS] == [False] * 3 + [True] * 3
    assert all(row.robot_syncs_with == ("controller",) for row in PLANNED_CUTS)
    assert Placement.parse("controller", "planned").stage_message is PlannedWheelCommand
    assert Placement.parse("controller").stage_message is WheelCommand
    assert Placement.parse(3, "planned").stage_message is PredictedPose
    with pytest.raises(ValueError, match="act_at"):
        Placement.parse(3, "later")
    with pytest.raises(ConfigError, match="control.act_at"):
        resolve(overrides=["control.act_at=later"])
    with pytest.raises(ConfigError, match="control.plan_delay_quantile"):
        resolve(overrides=["control.plan_delay_quantile=1.5"])


def test_a_stage_is_held_until_the_tick_nearest_its_act_time():
    """Sent at 5 ms to act at 33 ms, in by 7 ms: the ticks at 10 and 20 ms hold the wheels, the
    one at 30 ms (nearest 33) applies it, and reports it applied then."""
    robot = synced_robot(planned())
    robot.handle_message("controller", command(0, 5, 33), robot_at(7 * MS))
    assert ticks_until(robot, 40) == [(10, STOP), (20, STOP), (30, COMMAND), (40, COMMAND)]
    applied = [e for e in robot.take_events() if type(e) is ev.CommandApplied]
    assert applied == [ev.CommandApplied(robot_at(30 * MS), 0, *COMMAND)]


def test_on_arrival_the_same_command_acts_at_the_first_tick():
    """The comparison: act_at = arrival (the default) applies cut 5's wheel_command at 10 ms."""
    robot = robot_node(resolve(overrides=["placement.architecture=5"]), robot_at(0))
    robot.handle_timer(robot_at(0))
    robot.handle_message("controller", WheelCommand(0, 5 * MS, *COMMAND), robot_at(7 * MS))
    assert ticks_until(robot, 20) == [(10, COMMAND), (20, COMMAND)]


def test_a_late_stage_acts_at_once_and_the_newest_due_one_wins():
    robot = synced_robot(planned())
    robot.handle_message("controller", command(0, 1, 3), robot_at(7 * MS))  # planned for 3 ms: late
    assert ticks_until(robot, 10) == [(10, COMMAND)]
    # Two held, both due by 30 ms: the newer acts, the older is superseded unapplied.
    robot.handle_message("controller", command(1, 12, 27), robot_at(14 * MS))
    robot.handle_message(
        "controller", PlannedWheelCommand(2, 15 * MS, 31 * MS, *POSE, 50.0, 60.0), robot_at(17 * MS)
    )
    assert ticks_until(robot, 30) == [(20, COMMAND), (30, (50.0, 60.0))]
    applied = [e for e in robot.take_events() if type(e) is ev.CommandApplied]
    assert [e.source_seq for e in applied] == [0, 2]


def test_before_the_controllers_clock_is_known_a_stage_acts_as_it_comes():
    robot = robot_node(planned(), robot_at(0))
    robot.handle_timer(robot_at(0))
    robot.handle_message("controller", command(0, 5, 33), robot_at(7 * MS))
    assert ticks_until(robot, 10) == [(10, COMMAND)]


def test_a_time_far_ahead_never_moves_the_wheels_and_the_watchdog_stops_them():
    """A stage planned an hour ahead is held at most the command timeout (200 ms) after it came;
    with nothing else coming the watchdog has stopped the wheels by then."""
    robot = synced_robot(planned())
    robot.handle_message("controller", command(0, 5, 3_600_000), robot_at(7 * MS))
    assert {wheels for _, wheels in ticks_until(robot, 400)} == {STOP}
    assert not robot._held  # released at 210 ms, onto a timed-out robot


def test_the_delay_quantile_is_of_the_newest_samples():
    q = DelayQuantile(0.95, samples=20)
    assert q.value_ns() is None
    for d in range(1, 21):  # 1..20
        q.add(d)
    assert q.value_ns() == 19  # 19 of 20 at or below it
    q.add(100)  # 1 leaves, 100 comes: 2..20, 100
    assert q.value_ns() == 20
    assert DelayQuantile(0.0, samples=4).value_ns() is None
    median = DelayQuantile(0.5, samples=4)
    for d in (40, 10, 30, 20):
        median.add(d)
    assert median.value_ns() == 20
    with pytest.raises(ValueError):
        DelayQuantile(1.5)


def test_the_controller_plans_for_the_quantile_of_the_echoed_delays():
    """Each echo of a stage message is a one-way delay (the robot's receive time, in the
    controller's clock, minus its sending); with act_at = planned the controller's predicted
    delay is their `control.plan_delay_quantile` (here the median)."""
    controller = controller_node(planned(5, "control.plan_delay_quantile=0.5"), 0)
    clock = controller.peer_clocks["robot"]
    clock.add_sample(0, robot_at(2 * MS), robot_at(2 * MS), 4 * MS)  # offset exactly ROBOT_OFF_NS
    sent = {seq: seq * 10 * MS for seq in range(4)}
    controller._sent_ns.update(sent)
    delays_ms = (7, 3, 9, 5)
    status = RobotStatus(
        0,
        robot_at(40 * MS),
        (),
        tuple(sent),
        tuple(robot_at(sent[seq] + d * MS) for seq, d in zip(sent, delays_ms, strict=True)),
    )
    controller.handle_message("robot", status, 42 * MS)
    assert (
        controller.predicted_delay_ns == 5 * MS
    )  # the median of 3, 5, 7, 9: the smallest with half at or below


def test_a_restarted_controllers_held_plans_are_dropped():
    """Held stages were planned in the clock of a controller process that is gone: a restart
    (a new epoch, which the endpoint reports) drops them, and the wheels hold meanwhile."""
    robot = synced_robot(planned())
    robot.handle_message("controller", command(0, 5, 33), robot_at(7 * MS))
    robot.peer_restarted("controller", robot_at(8 * MS))
    assert ticks_until(robot, 40) == [(10, STOP), (20, STOP), (30, STOP), (40, STOP)]


def test_each_release_is_recorded_with_how_long_it_was_held_and_how_far_from_its_plan():
    robot = synced_robot(planned())
    robot.handle_message("controller", command(0, 5, 33), robot_at(7 * MS))  # in time: held 23 ms
    ticks_until(robot, 30)
    robot.handle_message("controller", command(1, 30, 35), robot_at(38 * MS))  # after its time
    ticks_until(robot, 40)
    played = [e for e in robot.take_events() if type(e) is ev.StagePlayed]
    assert played == [
        ev.StagePlayed(robot_at(30 * MS), 0, 23 * MS, -3 * MS),
        ev.StagePlayed(robot_at(40 * MS), 1, 2 * MS, 5 * MS),
    ]
