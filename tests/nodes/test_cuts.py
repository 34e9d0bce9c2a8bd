"""The cut table, and every cut's controller and robot driven step by step by hand
(plus ordering, a peer's restart and hostile fields, at the end).

As aioquic tests its connection: no simulator, a clock advanced by hand, an
in-test link, and each input's outputs (datagrams, events, next deadline)
asserted exactly. Expected values come from the design's formulas (DESIGN.md §1:
the kinematics, the control law, the slip compensation v' = v − e(v')),
written out here, never from re-running the code under test.

The script, in true time (= the controller's clock; the camera's clock is
CAMERA_OFF_NS ahead, the robot's ROBOT_OFF_NS ahead; the wireless link takes
2 ms each way, the camera's 5 ms):

     0 ms  both nodes start: clock-sync requests, the robot's first (stopped) tick
     4 ms  the sync replies are in; from then on the robot ticks every 10 ms
    20 ms  the camera captures the robot at (20, 0) heading 0.3 rad (+2π), on a line
           path along +x; it arrives at the controller at 35 ms
    35 ms  the controller's stream starts: stage message 0
    40 ms  the robot's tick acts on it: rotate in place (|heading error| ≥ 10°)
    42 ms  the controller learns when that command acted (delay 5 ms → EWMA 9.5 ms)
    45 ms  stage message 1: below cut 3 the same observation again; from cut 3 on a
           prediction over the rotation the robot reported, to act at 54.5 ms
    50 ms  the robot's tick: below cut 3 it predicts its own heading to now (aligned:
           straight ahead); from cut 3 on it acts on the controller's prediction
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from wiremote.config.build import controller_node, robot_node
from wiremote.config.resolution import resolve
from wiremote.nodes import events as ev
from wiremote.nodes.clock import next_slot_ns
from wiremote.nodes.cuts import CUTS, STAGE_MESSAGES, STAGE_PARTS, STEPS, Placement
from wiremote.nodes.messages import (
    AppliedCommand,
    CarriesObservation,
    CarriesPrediction,
    CarriesProgress,
    CarriesSlip,
    CarriesTarget,
    CarriesWheels,
    ModelledPose,
    Observation,
    PoseEstimate,
    PredictedPose,
    RelayedObservation,
    RobotStatus,
    SyncReply,
    SyncRequest,
    TargetedPose,
    WheelCommand,
)
from wiremote.nodes.strategies import FixedPeriod

MS = 1_000_000
CAMERA_OFF_NS = 3_000 * MS  # camera clock − controller clock
ROBOT_OFF_NS = 7_000 * MS  # robot clock − controller clock
LINK_NS = 2 * MS  # wireless, each way
CAMERA_LINK_NS = 5 * MS

# The configuration's figures the expected values below are derived from.
W_MM = 14.0  # robot.wheel_base_mm
ALPHA_MM_S = 271.0  # robot.alpha_mm_s
TICK_S = 0.010  # robot.tick_ms
THRESHOLD_RAD = math.radians(10.0)  # control.theta_threshold_deg, set below
PRIOR = (-40.2, -123.0)  # slip.prior_mean_mm_s per bin (edge 400 mm/s), both wheels
INITIAL_DELAY_NS = 10 * MS  # controller.predicted_delay_ms
DELAY_GAIN = 0.1  # controller.delay_gain

OBSERVED = (20.0, 0.0, 0.3 + math.tau)  # the camera's pose: on the path, heading not yet wrapped
TARGET = (60.0, 0.0)  # 40 mm (control.lookahead_mm) ahead of x = 20 on the line


def config(cut: int, *extra: str):
    return resolve(
        overrides=[
            f"placement.architecture={cut}",
            "trajectory.kind=line",
            "trajectory.size_mm=1000",
            "control.theta_threshold_deg=10",
            *extra,
        ]
    )


def fields(message) -> dict:
    """A message's fields by name (tuples kept as tuples), to compare with `==`."""
    return {f.name: getattr(message, f.name) for f in dataclasses.fields(message)}


def near(value: float):
    return pytest.approx(value, rel=1e-12, abs=1e-12)


def compensated(v_mm_s: float) -> float:
    """v' with v' + e(v') = v for the prior, below the 400 mm/s bin edge: v' = v − e (e < 0)."""
    assert abs(v_mm_s) - PRIOR[0] < 400.0
    return math.copysign(abs(v_mm_s) - PRIOR[0], v_mm_s)


def law(pose: tuple[float, float, float], target: tuple[float, float]) -> tuple[float, float]:
    """The design's control law (DESIGN.md §1, step 5), then slip compensation, per wheel."""
    x, y, theta = pose
    dx, dy = target[0] - x, target[1] - y
    ex = math.cos(theta) * dx + math.sin(theta) * dy
    ey = -math.sin(theta) * dx + math.cos(theta) * dy
    dif = math.atan2(dy, dx) - theta
    if abs(dif) >= THRESHOLD_RAD:
        v = math.copysign(min(W_MM * abs(dif) / (2 * TICK_S), ALPHA_MM_S), dif)
        left, right = -v, v
    else:
        a = math.copysign(1.0, ex) * ey / ex**2
        k = math.copysign(1.0, ex) * ALPHA_MM_S / (1 + abs(a))
        left, right = k - a * k * W_MM, k + a * k * W_MM
    return compensated(left), compensated(right)


def expected_speed(command_mm_s: float) -> float:
    """The real speed the prior expects for a command below the bin edge: v' + e."""
    return math.copysign(abs(command_mm_s) + PRIOR[0], command_mm_s)


def turned(theta: float, command: tuple[float, float], duration_s: float) -> float:
    """Heading after `duration_s` at a command (DESIGN.md §1: θ += (vr − vl)·dt/W), expected slip."""
    left, right = (expected_speed(v) for v in command)
    return theta + (right - left) * duration_s / W_MM


# Derived by hand from the formulas above, once for every cut.
HEADING = 0.3
ROTATE = law((20.0, 0.0, HEADING), TARGET)  # |0 − 0.3| ≥ 10°: rotate in place
# The robot's own prediction to 50 ms: 10 ms of ROTATE turns it by exactly its heading error.
ROBOT_PREDICTED_HEADING = turned(HEADING, ROTATE, 0.010)
# The controller's prediction for 45 ms + 9.5 ms: 14.5 ms of ROTATE (acting from 40 ms).
EWMA_NS = INITIAL_DELAY_NS + int(DELAY_GAIN * (5 * MS - INITIAL_DELAY_NS))
CONTROLLER_PREDICTED_HEADING = turned(HEADING, ROTATE, (45 * MS + EWMA_NS - 40 * MS) * 1e-9)


def test_the_scripts_figures_by_hand():
    # v = W·|Dif|/(2·dt) = 14·0.3/0.02 = 210 mm/s (< α), turning clockwise; v' = 210 + 40.2.
    assert pytest.approx((250.2, -250.2)) == ROTATE
    assert EWMA_NS == 9_500_000  # 10 ms + 0.1·(5 ms − 10 ms)
    # 14.5 ms at ∓210 mm/s real: θ = 0.3 − 420·0.0145/14 = −0.135 rad, inside the 10° band.
    assert pytest.approx(-0.135) == CONTROLLER_PREDICTED_HEADING
    assert abs(CONTROLLER_PREDICTED_HEADING) < THRESHOLD_RAD


class Pair:
    """A controller and a robot of one cut, on the script's clocks."""

    def __init__(self, cut: int, *extra: str):
        self.cut = cut
        self.controller = controller_node(config(cut, *extra), 0)
        self.robot = robot_node(config(cut, *extra), ROBOT_OFF_NS)

    def drain(self, node) -> tuple[list, list]:
        return list(node.take_outgoing()), list(node.take_events())

    def robot_at(self, true_ns: int) -> int:
        return true_ns + ROBOT_OFF_NS


def status(seq: int, sent_true_ns: int, applied=(), echoes=()) -> RobotStatus:
    """The robot's status as the robot's clock writes it."""
    return RobotStatus(
        seq,
        sent_true_ns + ROBOT_OFF_NS,
        tuple(applied),
        tuple(s for s, _ in echoes),
        tuple(t + ROBOT_OFF_NS for _, t in echoes),
    )


def start(cut: int, *extra: str) -> Pair:
    """0-32 ms of the script: clocks synchronised, the robot stopped, nothing to act on."""
    p = Pair(cut, *extra)
    c, r = p.controller, p.robot
    robot_syncs = cut <= 2  # capture times cross the link only below cut 3

    c.handle_timer(0)
    assert p.drain(c) == ([("camera", SyncRequest(0, 0)), ("robot", SyncRequest(1, 0))], [])
    assert c.next_timer_ns() == 50 * MS  # sync.fast_interval_ms; no stream before an observation

    r.handle_timer(p.robot_at(0))
    out, events = p.drain(r)
    first_status = ("controller", status(0, 0))
    if robot_syncs:
        assert out == [("controller", SyncRequest(0, p.robot_at(0))), first_status]
    else:
        assert out == [first_status]
    # Stopped from the start: no Watchdog event, no command change.
    assert events == [ev.Tick(p.robot_at(0), 0, 0.0, 0.0)]
    assert r.next_timer_ns() == p.robot_at(10 * MS)

    # 2 ms: each side answers the other's request; the first status comes before any sync.
    r.handle_message("controller", SyncRequest(1, 0), p.robot_at(2 * MS))
    reply_to_controller = SyncReply(0, p.robot_at(2 * MS), 1, 0, p.robot_at(2 * MS))
    assert p.drain(r) == ([("controller", reply_to_controller)], [])
    c.handle_message("robot", status(0, 0), 2 * MS)
    assert p.drain(c) == ([], [])  # the robot's clock is not known yet: ignored
    if robot_syncs:
        c.handle_message("robot", SyncRequest(0, p.robot_at(0)), 2 * MS)
        assert p.drain(c) == ([("robot", SyncReply(0, 2 * MS, 0, p.robot_at(0), 2 * MS))], [])

    # 4 ms: symmetric delays, so each offset is exact and the round trip is 4 ms.
    c.handle_message("robot", reply_to_controller, 4 * MS)
    assert p.drain(c) == ([], [ev.ClockSample(4 * MS, "robot", ROBOT_OFF_NS, 4 * MS)])
    if robot_syncs:
        r.handle_message("controller", SyncReply(0, 2 * MS, 0, p.robot_at(0), 2 * MS), p.robot_at(4 * MS))
        assert p.drain(r) == ([], [ev.ClockSample(p.robot_at(4 * MS), "controller", -ROBOT_OFF_NS, 4 * MS)])
    assert set(r.peer_clocks) == ({"controller"} if robot_syncs else set())

    # 10 ms: the camera's reply (camera clock), 5 ms each way.
    camera_ns = 5 * MS + CAMERA_OFF_NS
    c.handle_message("camera", SyncReply(0, camera_ns, 0, 0, camera_ns), 10 * MS)
    assert p.drain(c) == ([], [ev.ClockSample(10 * MS, "camera", CAMERA_OFF_NS, 10 * MS)])

    # Ticks at 10, 20, 30 ms: still stopped; their statuses tell the controller nothing moved.
    for seq, t in ((1, 10 * MS), (2, 20 * MS), (3, 30 * MS)):
        assert r.next_timer_ns() == p.robot_at(t)
        r.handle_timer(p.robot_at(t))
        assert p.drain(r) == ([("controller", status(seq, t))], [ev.Tick(p.robot_at(t), 0, 0.0, 0.0)])
        c.handle_message("robot", status(seq, t), t + LINK_NS)
        assert p.drain(c) == ([], [])
    # Reports settle the history up to their sending, unless the controller keeps its own log.
    own_log = cut == 5 and "controller.applied_feedback=false" in extra
    assert c.history_known_until_ns == (-1 if own_log else 30 * MS)
    return p


def expected_stage_0(cut: int):
    """Stage message 0 (sent at 35 ms): what step `cut` produced from the observation at 20 ms."""
    x, y, raw_theta = OBSERVED
    theta = near(HEADING)  # step 1 wraps the heading into (−π, π]
    if cut == 0:
        return RelayedObservation, dict(
            seq=0, sent_ns=35 * MS, obs_seq=0, capture_ns=20 * MS, x_mm=x, y_mm=y, theta_rad=raw_theta
        )
    observation = dict(seq=0, sent_ns=35 * MS, obs_seq=0, capture_ns=20 * MS, x_mm=x, y_mm=y, theta_rad=theta)
    slip = dict(slip_left_mm_s=PRIOR, slip_right_mm_s=PRIOR)
    # Nothing acted yet: the prediction to 35 + 10 ms (the initial delay) is the observation.
    predicted = dict(seq=0, sent_ns=35 * MS, act_ns=45 * MS, x_mm=x, y_mm=y, theta_rad=theta)
    return [
        None,
        (PoseEstimate, observation),
        (ModelledPose, observation | slip),
        (PredictedPose, predicted | dict(progress_mm=0.0) | slip),  # step 4 starts the path at 0
        (TargetedPose, predicted | dict(target_x_mm=TARGET[0], target_y_mm=TARGET[1]) | slip),
        (WheelCommand, dict(seq=0, sent_ns=35 * MS, left_mm_s=near(ROTATE[0]), right_mm_s=near(ROTATE[1]))),
    ][cut]


def expected_stage_1(cut: int):
    """Stage message 1 (45 ms): the same observation again below cut 3, else a new prediction."""
    kind, values = expected_stage_0(cut)
    values = values | dict(seq=1, sent_ns=45 * MS)
    if cut <= 2:
        return kind, values
    act = dict(act_ns=45 * MS + EWMA_NS, x_mm=20.0, y_mm=0.0, theta_rad=near(CONTROLLER_PREDICTED_HEADING))
    if cut == 5:
        left, right = law((20.0, 0.0, CONTROLLER_PREDICTED_HEADING), TARGET)
        return kind, values | dict(left_mm_s=near(left), right_mm_s=near(right))
    if cut == 3:
        return kind, values | act | dict(progress_mm=20.0)  # step 4 on message 0's pose reached x = 20
    return kind, values | act


@pytest.mark.parametrize("cut", range(6))
def test_one_observation_through_every_cut(cut):
    p = start(cut)
    c, r = p.controller, p.robot
    row = CUTS[cut]

    # 35 ms: the observation captured at 20 ms (camera clock) arrives.
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    assert p.drain(c) == ([], [ev.ObservationUsed(35 * MS, 0, 15 * MS)])
    assert c.next_timer_ns() == 35 * MS  # the fixed stream starts now

    c.handle_timer(35 * MS)
    out, events = p.drain(c)
    assert events == [ev.StageSent(35 * MS, 0, cut)]
    assert [peer for peer, _ in out] == ["robot"]
    stage0 = out[0][1]
    kind, values = expected_stage_0(cut)
    assert type(stage0) is kind is row.stage_message
    assert fields(stage0) == values
    assert c.next_timer_ns() == 45 * MS  # sender.period_ms = 10

    # 37 ms: the robot takes it; below cut 3 it runs step 1 (cut 0) and records the observation.
    r.handle_message("controller", stage0, p.robot_at(37 * MS))
    out, events = p.drain(r)
    assert out == []
    assert events == ([ev.ObservationUsed(p.robot_at(37 * MS), 0, 17 * MS)] if cut <= 2 else [])
    assert r.next_timer_ns() == p.robot_at(40 * MS)

    # 40 ms: the tick acts on it: control resumes (3 ms after the input) and the robot rotates.
    r.handle_timer(p.robot_at(40 * MS))
    out, events = p.drain(r)
    assert [type(e) for e in events] == [ev.Watchdog, ev.CommandApplied, ev.Tick]
    assert events[0] == ev.Watchdog(p.robot_at(40 * MS), 0, 3 * MS)
    assert events[1]._asdict() == dict(
        t_ns=p.robot_at(40 * MS), source_seq=0, left_mm_s=near(ROTATE[0]), right_mm_s=near(ROTATE[1])
    )
    assert events[2]._asdict() == dict(
        t_ns=p.robot_at(40 * MS), lateness_ns=0, left_mm_s=near(ROTATE[0]), right_mm_s=near(ROTATE[1])
    )
    assert len(out) == 1 and out[0][0] == "controller"
    status4 = out[0][1]
    assert (status4.seq, status4.sent_ns) == (4, p.robot_at(40 * MS))
    assert (status4.echo_seqs, status4.echo_received_ns) == ((0,), (p.robot_at(37 * MS),))
    assert len(status4.applied) == 1
    assert fields(status4.applied[0]) == dict(
        source_seq=0, applied_ns=p.robot_at(40 * MS), left_mm_s=near(ROTATE[0]), right_mm_s=near(ROTATE[1])
    )
    assert r.next_timer_ns() == p.robot_at(50 * MS)

    # 42 ms: sent at 35, acted at 40 (robot clock, converted): 5 ms; the EWMA moves a tenth of the way.
    c.handle_message("robot", status4, 42 * MS)
    assert p.drain(c) == ([], [ev.StreamDelay(42 * MS, 0, 5 * MS, INITIAL_DELAY_NS)])
    assert c.predicted_delay_ns == EWMA_NS == 9_500_000
    assert c.pipeline.history.starts == [40 * MS] and c.history_known_until_ns == 40 * MS

    # 45 ms: stage message 1.
    c.handle_timer(45 * MS)
    out, events = p.drain(c)
    assert events == [ev.StageSent(45 * MS, 1, cut)]
    stage1 = out[0][1]
    kind, values = expected_stage_1(cut)
    assert type(stage1) is kind and fields(stage1) == values
    assert c.next_timer_ns() == 50 * MS  # the sync (fast interval) and the stream are both due

    # 47 ms: below cut 3 a repeat of the observation is only echoed.
    r.handle_message("controller", stage1, p.robot_at(47 * MS))
    assert p.drain(r) == ([], [])

    # 50 ms: the robot's tick.
    r.handle_timer(p.robot_at(50 * MS))
    out, events = p.drain(r)
    if cut <= 2:
        # Its own prediction from the capture, over the rotation it applied: aligned, so straight on.
        wheels = law((20.0, 0.0, ROBOT_PREDICTED_HEADING), TARGET)
        assert abs(ROBOT_PREDICTED_HEADING) < 1e-12
        assert wheels == (pytest.approx(ALPHA_MM_S - PRIOR[0]),) * 2
    else:
        # The controller's prediction, one heading error past the path.
        wheels = law((20.0, 0.0, CONTROLLER_PREDICTED_HEADING), TARGET)
    assert [type(e) for e in events] == [ev.CommandApplied, ev.Tick]
    # The source is the newest stage message (below cut 3, the repeat of the same observation).
    assert events[0]._asdict() == dict(
        t_ns=p.robot_at(50 * MS), source_seq=1, left_mm_s=near(wheels[0]), right_mm_s=near(wheels[1])
    )
    assert events[1]._asdict() == dict(
        t_ns=p.robot_at(50 * MS), lateness_ns=0, left_mm_s=near(wheels[0]), right_mm_s=near(wheels[1])
    )
    sync = [("controller", SyncRequest(1, p.robot_at(50 * MS)))] if cut <= 2 else []
    assert [type(m) for _, m in out] == [SyncRequest] * len(sync) + [RobotStatus]
    assert out[: len(sync)] == sync
    status5 = out[-1][1]
    assert (status5.seq, status5.sent_ns) == (5, p.robot_at(50 * MS))
    assert (status5.echo_seqs, status5.echo_received_ns) == ((1,), (p.robot_at(47 * MS),))
    assert [fields(a) for a in status5.applied] == [
        fields(status4.applied[0]),
        dict(
            source_seq=1,
            applied_ns=p.robot_at(50 * MS),
            left_mm_s=near(wheels[0]),
            right_mm_s=near(wheels[1]),
        ),
    ]
    assert r.next_timer_ns() == p.robot_at(60 * MS)


@pytest.mark.parametrize("cut", [3, 4, 5])
def test_the_prediction_counts_the_command_still_in_flight(cut):
    """Stage message 1 leaves before the robot's report of what it did with message 0 (the
    status of 40 ms is late): the controller predicts over the command that message 0 makes
    the robot apply, as if it acts 10 ms (the initial delay) after it was sent, 45-55 ms.

    From cut 3 on the controller predicts, and message 0's command is ROTATE whoever runs
    steps 4-5 (the robot at cuts 3 and 4, on the same path, slip snapshot and law). Ten ms of
    ROTATE turns the robot by exactly its heading error: the prediction is aligned, and the
    robot goes straight on. Without counting it, the prediction keeps the observed 0.3 rad
    and the robot is told to rotate a second time: on a link slower than a tick, the robot
    rotates back and forth and never leaves the start.
    """
    p = start(cut)
    c, r = p.controller, p.robot
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    (_, stage0), *_ = c.take_outgoing()
    r.handle_message("controller", stage0, p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    applied = [e for e in r.take_events() if type(e) is ev.CommandApplied]
    rotate = (0, near(ROTATE[0]), near(ROTATE[1]))
    assert [(e.source_seq, e.left_mm_s, e.right_mm_s) for e in applied] == [rotate]

    # 45 ms: the status of 40 ms has not arrived; nothing acted that the controller knows of.
    assert c.pipeline.history.starts == []
    c.handle_timer(45 * MS)
    (_, stage1), *_ = c.take_outgoing()
    aligned = turned(HEADING, ROTATE, 0.010)
    assert aligned == pytest.approx(0.0, abs=1e-12)
    if cut == 5:
        wheels = law((20.0, 0.0, aligned), TARGET)
        assert wheels == (pytest.approx(ALPHA_MM_S - PRIOR[0]),) * 2  # straight on
        assert (stage1.left_mm_s, stage1.right_mm_s) == (near(wheels[0]), near(wheels[1]))
    else:
        assert (stage1.act_ns, stage1.x_mm, stage1.y_mm) == (55 * MS, 20.0, 0.0)
        assert stage1.theta_rad == pytest.approx(aligned, abs=1e-12)

    # 47 ms: at cuts 3 and 4 the robot acts on it at its next tick: straight on, no second turn.
    r.handle_message("controller", stage1, p.robot_at(47 * MS))
    r.handle_timer(p.robot_at(50 * MS))
    applied = [e for e in r.take_events() if type(e) is ev.CommandApplied]
    assert [(e.source_seq, e.left_mm_s, e.right_mm_s) for e in applied] == [
        (1, pytest.approx(ALPHA_MM_S - PRIOR[0]), pytest.approx(ALPHA_MM_S - PRIOR[0]))
    ]


@pytest.mark.parametrize("cut", range(6))
def test_the_robot_holds_or_repredicts_between_messages(cut):
    """With no new stage message, the robot re-runs its steps each tick only if it predicts."""
    p = start(cut)
    c, r = p.controller, p.robot
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    (_, stage0), *_ = c.take_outgoing()
    r.handle_message("controller", stage0, p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    r.take_events()
    # 50 ms, nothing new arrived.
    r.handle_timer(p.robot_at(50 * MS))
    applied = [e for e in r.take_events() if type(e) is ev.CommandApplied]
    if CUTS[cut].robot_acts_every_tick:
        assert cut <= 2
        assert [(e.source_seq, e.left_mm_s) for e in applied] == [(0, pytest.approx(ALPHA_MM_S - PRIOR[0]))]
    else:
        assert cut >= 3 and applied == []
        assert r.wheels == pytest.approx(ROTATE)


def test_the_robot_accepts_only_its_cuts_stage_message():
    for cut in range(6):
        r = robot_node(config(cut), 0)
        for other in STAGE_MESSAGES:
            if other is STAGE_MESSAGES[cut]:
                continue
            message = other(*range(len(dataclasses.fields(other))))
            r.handle_message("controller", message, 1)
            assert r.take_events() == [ev.Rejected(1, "unexpected", f"{other.__name__} from controller")]


# --- the table ------------------------------------------------------------------------


def test_every_row_of_the_table():
    assert STEPS == ("estimate", "error_model", "predict", "target", "control")
    expected = [
        ((), STEPS, RelayedObservation, ("observation",), ("controller",)),
        (("estimate",), STEPS[1:], PoseEstimate, ("observation",), ("controller",)),
        (("estimate", "error_model"), ("predict", "target", "control"), ModelledPose, ("observation", "slip"),
         ("controller",)),
        (STEPS[:3], ("target", "control"), PredictedPose, ("prediction", "progress", "slip"), ()),
        (STEPS[:4], ("control",), TargetedPose, ("prediction", "target", "slip"), ()),
        (STEPS, (), WheelCommand, ("wheels",), ()),
    ]  # fmt: skip
    for cut, (controller, robot, message, parts, robot_peers) in enumerate(expected):
        row = CUTS[cut]
        assert row.index == cut
        assert (row.controller_steps, row.robot_steps) == (controller, robot)
        assert row.stage_message is message is STAGE_MESSAGES[cut] is Placement(cut).stage_message
        assert row.stage_parts == parts
        assert row.controller_syncs_with == ("camera", "robot")
        assert row.robot_syncs_with == robot_peers
    assert [row.robot_acts_every_tick for row in CUTS] == [True, True, True, False, False, False]
    assert [row.controller_commands for row in CUTS] == [False] * 5 + [True]


def test_a_stage_message_is_its_rows_parts_in_field_order():
    for row in CUTS:
        names = [f.name for f in dataclasses.fields(row.stage_message)]
        assert names == ["seq", "sent_ns", *(name for part in row.stage_parts for name in STAGE_PARTS[part])]


def test_each_part_is_its_protocols_properties_and_each_stage_message_names_its_parts():
    # The parts are declared once, as Protocols; the stage messages are built from them.
    protocols = {
        "observation": CarriesObservation,
        "prediction": CarriesPrediction,
        "progress": CarriesProgress,
        "target": CarriesTarget,
        "slip": CarriesSlip,
        "wheels": CarriesWheels,
    }
    assert STAGE_PARTS == {
        "observation": ("obs_seq", "capture_ns", "x_mm", "y_mm", "theta_rad"),
        "prediction": ("act_ns", "x_mm", "y_mm", "theta_rad"),
        "progress": ("progress_mm",),
        "target": ("target_x_mm", "target_y_mm"),
        "slip": ("slip_left_mm_s", "slip_right_mm_s"),
        "wheels": ("left_mm_s", "right_mm_s"),
    }
    for part, protocol in protocols.items():
        own = [name for name, member in vars(protocol).items() if isinstance(member, property)]
        assert own == list(STAGE_PARTS[part]), part
        assert all(isinstance(getattr(protocol, name), property) for name in ("seq", "sent_ns"))
    types = {f.name: f.type for row in CUTS for f in dataclasses.fields(row.stage_message)}
    assert {name: types[name] for name in ("obs_seq", "act_ns", "x_mm", "slip_left_mm_s")} == {
        "obs_seq": "int", "act_ns": "int", "x_mm": "float", "slip_left_mm_s": "tuple[float, ...]"
    }  # fmt: skip
    for row in CUTS:
        message = row.stage_message
        assert message.__module__ == "wiremote.nodes.messages"
        assert message.__doc__.startswith(f"Cut {row.index}")
        with pytest.raises(dataclasses.FrozenInstanceError):
            message(*range(len(dataclasses.fields(message)))).seq = 1


@given(st.one_of(st.integers(0, 5), st.integers(0, 5).map(str), st.sampled_from(["robot", "controller"])))
def test_the_two_sides_always_run_the_five_steps_in_order(value):
    placement = Placement.parse(value)
    row = placement.row
    assert row.controller_steps + row.robot_steps == STEPS
    assert len(row.controller_steps) == placement.cut == row.index
    assert all(row.controller_runs(s) != row.robot_runs(s) for s in STEPS)
    # What crosses the link is what the controller's last step produced.
    last = row.controller_steps[-1] if row.controller_steps else None
    produces = {None: "observation", "estimate": "observation", "error_model": "slip",
                "predict": "prediction", "target": "target", "control": "wheels"}  # fmt: skip
    assert row.carries(produces[last])
    # The robot needs the capture time in its clock exactly when it predicts from an observation.
    assert (
        (row.robot_syncs_with == ("controller",)) == row.carries("observation") == row.robot_runs("predict")
    )


def test_placement_names_and_bad_values():
    assert Placement.parse("robot") == Placement(0) and Placement(0).name == "robot"
    assert Placement.parse("controller") == Placement(5) and Placement(5).name == "controller"
    assert Placement.parse("3").name == "cut3"
    for bad in ("6", "-1", "edge", None):
        with pytest.raises(ValueError):
            Placement.parse(bad)


def test_pipeline_still_exports_placement():
    from wiremote.nodes import pipeline

    assert pipeline.Placement is Placement


# --- the periodic schedules' skip step --------------------------------------------------


def test_next_slot_skips_missed_slots_without_bursting():
    assert next_slot_ns(100, 10, 100) == 110  # on time
    assert next_slot_ns(100, 10, 105) == 110  # late within a period: the schedule does not shift
    assert next_slot_ns(100, 10, 110) == 120  # a whole period late: one period from now
    assert next_slot_ns(100, 10, 137) == 147
    assert next_slot_ns(100, 10, 137, on_grid=True) == 140  # the first grid slot after now
    assert next_slot_ns(100, 10, 140, on_grid=True) == 150


def test_a_stalled_robot_skips_ticks_and_keeps_its_grid():
    r = robot_node(config(5), 0)
    r.handle_timer(0)
    r.take_events()
    r.handle_timer(37 * MS)  # due at 10 ms: 27 ms late; 20 and 30 are skipped
    assert r.take_events() == [ev.Tick(37 * MS, 27 * MS, 0.0, 0.0)]
    assert r.next_timer_ns() == 40 * MS


@pytest.mark.parametrize("cut", range(6))
def test_step_1_rejects_an_impossible_jump_where_it_runs(cut):
    """500 mm in 33 ms is beyond the 600 mm/s wheels: the side that runs step 1 drops it."""
    p = start(cut)
    c, r = p.controller, p.robot
    for seq, (t_capture, x) in enumerate(((20 * MS, 20.0), (53 * MS, 520.0))):
        capture = t_capture + CAMERA_OFF_NS
        c.handle_message("camera", Observation(seq, capture, capture, x, 0.0, 0.3), t_capture + 15 * MS)
    events = c.take_events()
    rejected = ev.Rejected(68 * MS, "implausible", "observation 1")
    if CUTS[cut].controller_runs("estimate"):
        assert events == [ev.ObservationUsed(35 * MS, 0, 15 * MS), rejected]
        return
    assert events == [ev.ObservationUsed(35 * MS, 0, 15 * MS), ev.ObservationUsed(68 * MS, 1, 15 * MS)]
    # Cut 0: the controller relays both; the robot's step 1 rejects the second.
    relayed = [
        RelayedObservation(0, 35 * MS, 0, 20 * MS, 20.0, 0.0, 0.3),
        RelayedObservation(1, 70 * MS, 1, 53 * MS, 520.0, 0.0, 0.3),
    ]
    for message in relayed:
        r.handle_message("controller", message, p.robot_at(message.sent_ns + LINK_NS))
    assert r.take_events() == [
        ev.ObservationUsed(p.robot_at(37 * MS), 0, 17 * MS),
        ev.Rejected(p.robot_at(72 * MS), "implausible", "observation 1"),
    ]


def stage_with_slip(cut: int, slip: tuple[tuple[float, ...], tuple[float, ...]]):
    """Stage message 0 of cut 2, 3 or 4 (sent at 35 ms) from the pose (20, 0, 0), carrying `slip`."""
    pose = (20.0, 0.0, 0.0)
    return {
        2: ModelledPose(0, 35 * MS, 0, 20 * MS, *pose, *slip),
        3: PredictedPose(0, 35 * MS, 45 * MS, *pose, 0.0, *slip),
        4: TargetedPose(0, 35 * MS, 45 * MS, *pose, *TARGET, *slip),
    }[cut]


@pytest.mark.parametrize("cut", [2, 3, 4])
def test_the_robot_compensates_with_the_slip_model_the_stage_message_carries(cut):
    """A stage message with a model (e = −10 mm/s below the edge) sets the robot's compensation."""
    p = start(cut)
    r = p.robot
    slip = ((-10.0, -50.0), (-10.0, -50.0))
    # Aligned with the path: straight on at α, v' = α + 10.
    r.handle_message("controller", stage_with_slip(cut, slip), p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    applied = [e for e in r.take_events() if type(e) is ev.CommandApplied]
    assert applied == [ev.CommandApplied(p.robot_at(40 * MS), 0, ALPHA_MM_S + 10.0, ALPHA_MM_S + 10.0)]


@pytest.mark.parametrize("cut", range(6))
def test_without_applied_feedback_only_the_commanding_controller_keeps_its_own_log(cut):
    """The study's literal architecture 1 (cut 5, fixed delay, no feedback) logs what it sent,
    as acting after the predicted delay; a controller that does not command must still learn
    from the robot's reports."""
    p = start(cut, "controller.applied_feedback=false", "controller.delay_predictor=fixed")
    c, r = p.controller, p.robot
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    (_, stage0), *_ = c.take_outgoing()
    c.take_events()
    own_log = cut == 5
    assert c.pipeline.history.starts == ([45 * MS] if own_log else [])
    r.handle_message("controller", stage0, p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    (_, status4), *_ = r.take_outgoing()
    c.handle_message("robot", status4, 42 * MS)
    # The delay is still measured and logged; the fixed prediction does not follow it.
    assert c.take_events() == [ev.StreamDelay(42 * MS, 0, 5 * MS, INITIAL_DELAY_NS)]
    assert c.predicted_delay_ns == INITIAL_DELAY_NS
    assert c.pipeline.history.starts == ([45 * MS] if own_log else [40 * MS])
    assert c.history_known_until_ns == (45 * MS if own_log else 40 * MS)


# --- ordering, restarts of a peer, hostile fields ----------------------------------------


def test_an_older_command_never_overrides_a_newer_one():
    r = robot_node(resolve(overrides=["placement.architecture=controller"]), 0)
    r.handle_message("controller", WheelCommand(5, 0, 100.0, 100.0), 1_000_000)
    r.handle_message("controller", WheelCommand(3, 0, 200.0, 200.0), 2_000_000)
    r.handle_timer(10_000_000)
    assert r.wheels == (100.0, 100.0)
    assert any(type(e) is ev.Rejected and e.reason == "outdated" for e in r.take_events())


def test_a_restarted_controller_is_obeyed_again():
    r = robot_node(resolve(overrides=["placement.architecture=controller"]), 0)
    t = 0
    for seq in range(50):
        t += 10_000_000
        r.handle_message("controller", WheelCommand(seq, 0, 100.0, 100.0), t - 1)
        r.handle_timer(t)
    r.take_events()
    # The controller comes back as a new process: its seqs start at 0 again.
    r.peer_restarted("controller", t)
    t += 10_000_000
    r.handle_message("controller", WheelCommand(0, 0, 150.0, 140.0), t - 1)
    r.handle_timer(t)
    assert r.wheels == (150.0, 140.0)
    events = r.take_events()
    assert any(type(e) is ev.PeerRestarted and e.peer == "controller" for e in events)
    assert not any(type(e) is ev.Rejected for e in events)


def test_a_status_with_mismatched_echo_lists_is_not_fatal():
    c = controller_node(resolve(), 0)
    c.peer_clocks["robot"].add_sample(0, 10, 10, 20)
    bad = RobotStatus(0, 100, (AppliedCommand(-1, 50, 0.0, 0.0),), (1, 2, 3), (5,))
    c.handle_message("robot", bad, 1_000)  # must not raise
    assert c.pipeline.history.starts  # the applied part was still taken


def test_the_stage_streams_echoes_stand_in_for_clock_sync_requests():
    p = start(5)
    c = p.controller
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    p.drain(c)
    # The robot took stage message 0 at 38 ms and named it in its status of 40 ms, which
    # arrived at 42 ms: t1..t4 = 35, 38, 40, 42 ms, a round trip of 7 ms less the 2 ms held.
    c.handle_message("robot", status(4, 40 * MS, echoes=((0, 38 * MS),)), 42 * MS)
    c.handle_timer(45 * MS)
    p.drain(c)
    c.handle_timer(50 * MS)  # both sync slots are due (sync.fast_interval_ms)
    out, events = p.drain(c)
    # No request to the robot: the echo was the exchange. Its sample joins the filter, which
    # keeps the start's 4 ms exchange as the least delayed: the offset stays exact.
    assert [(peer, type(m)) for peer, m in out] == [("camera", SyncRequest)]
    assert events == [ev.ClockSample(50 * MS, "robot", ROBOT_OFF_NS, 5 * MS)]
    assert len(c.peer_clocks["robot"].samples) == 2
    # A slot with no echo since the last one falls back to a request.
    c.handle_timer(55 * MS)
    p.drain(c)
    c.handle_timer(100 * MS)
    out, _ = p.drain(c)
    assert ("robot", SyncRequest) in [(peer, type(m)) for peer, m in out]


def test_an_echo_that_changes_the_period_moves_the_next_send():
    class HalvedOnEcho(FixedPeriod):
        def on_echo(self, seq, delay_ns, now_ns):
            assert self._deadline_ns is not None
            self.period_ns //= 2
            self._deadline_ns -= self.period_ns

    p = start(5)
    c = p.controller
    c.strategy = HalvedOnEcho(10.0)
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    p.drain(c)
    assert c.next_timer_ns() == 45 * MS
    c.handle_message("robot", status(4, 38 * MS, echoes=((0, 37 * MS),)), 38 * MS)
    assert c.next_timer_ns() == 40 * MS  # the strategy's new deadline, not the one read at 35 ms


def test_at_cut_3_the_robot_runs_step_4_from_the_controllers_progress():
    """The stage message carries the progress the controller's step 4 started from, so the robot
    selects the target the controller predicted with, whatever its own progress was (a robot
    that had drifted ahead, say by a lost or reordered message, no longer steers elsewhere)."""
    p = start(3)
    c, r = p.controller, p.robot
    capture = 20 * MS + CAMERA_OFF_NS
    c.handle_message("camera", Observation(0, capture, capture, *OBSERVED), 35 * MS)
    c.handle_timer(35 * MS)
    (_, stage0), *_ = c.take_outgoing()
    (_, _, predicted_left, predicted_right, _) = c._pending[-1]  # what the controller predicts from
    r.pipeline.selector.progress_mm = 150.0  # drifted: its own step 4 would aim 150 mm further on
    r.handle_message("controller", stage0, p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    applied = [e for e in r.take_events() if type(e) is ev.CommandApplied]
    assert [(e.left_mm_s, e.right_mm_s) for e in applied] == [(predicted_left, predicted_right)]
    assert (predicted_left, predicted_right) == (near(ROTATE[0]), near(ROTATE[1]))
    assert r.pipeline.selector.progress_mm == 20.0  # and takes the controller's progress on


@pytest.mark.parametrize("cut", [2, 3, 4])
@pytest.mark.parametrize("bins", [0, 1, 16])
def test_a_slip_table_of_another_length_is_refused_and_changes_nothing(cut, bins):
    """A peer's stage message whose slip tables do not have the robot's bins (2 here) is refused
    as malformed; the robot keeps its model and its ticks (an IndexError killed them before)."""
    p = start(cut)
    r = p.robot
    model_before = [list(m) for m in r.pipeline.model.mean_mm_s]
    slip = ((-10.0,) * bins, (-10.0,) * bins)
    r.handle_message("controller", stage_with_slip(cut, slip), p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    events = r.take_events()
    detail = f"stage 0: slip tables of {bins} and {bins} bins, not 2"
    refused = [e for e in events if type(e) is ev.Rejected]
    assert refused == [ev.Rejected(p.robot_at(37 * MS), "malformed", detail)]
    assert not [e for e in events if type(e) is ev.CommandApplied]  # still waiting for input
    assert r.pipeline.model.mean_mm_s == model_before


def test_a_wheel_command_beyond_the_maximum_is_saturated_and_counted():
    """Cut 5: a peer that does not saturate its commands (1e12 mm/s was applied as is) gets them
    saturated at robot.max_wheel_speed_mm_s (600), with a "saturated" rejection to count it."""
    p = start(5)
    r = p.robot
    r.handle_message("controller", WheelCommand(0, 35 * MS, 1e12, -700.0), p.robot_at(37 * MS))
    r.handle_timer(p.robot_at(40 * MS))
    events = r.take_events()
    assert [e for e in events if type(e) is ev.CommandApplied] == [
        ev.CommandApplied(p.robot_at(40 * MS), 0, 600.0, -600.0)
    ]
    assert [e for e in events if type(e) is ev.Rejected] == [
        ev.Rejected(p.robot_at(40 * MS), "saturated", "stage 0: (1e+12, -700) mm/s beyond ±600")
    ]
    r.handle_message("controller", WheelCommand(1, 45 * MS, 600.0, -600.0), p.robot_at(47 * MS))
    r.handle_timer(p.robot_at(50 * MS))
    assert not [e for e in r.take_events() if type(e) is ev.Rejected]  # at the limit: as sent
