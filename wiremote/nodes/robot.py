"""The robot node: runs steps k+1..5 every tick, applies the wheel speeds, reports its status.

Which steps it runs and what the stage message carries is its placement's row
of the cut table (wiremote.nodes.cuts); nothing here branches on the cut index.
"""

from __future__ import annotations

import math
from collections import deque
from typing import cast

from wiremote.model.control import ControlGains
from wiremote.model.kinematics import Pose, RobotParams
from wiremote.model.slip import SlipTable
from wiremote.model.trajectory import ReferencePath
from wiremote.nodes import events as ev
from wiremote.nodes.clock import next_slot_ns
from wiremote.nodes.cuts import Placement
from wiremote.nodes.messages import (
    AppliedCommand,
    CarriesObservation,
    CarriesPrediction,
    CarriesProgress,
    CarriesSlip,
    CarriesTarget,
    CarriesWheels,
    RobotStatus,
    StageMessage,
    StatusEcho,
)
from wiremote.nodes.node import (
    MAX_ECHOES_PER_STATUS,
    MAX_OBSERVATION_AGE_MS,
    STOP,
    LearnerParams,
    Node,
    SyncParams,
)
from wiremote.nodes.pipeline import Pipeline
from wiremote.nodes.strategies import SendStrategy

__all__ = ["CONTROL_STATES", "MAX_HELD_STAGES", "RobotNode", "next_control_state"]

# Stage messages held for their act time at most (control.act_at = planned): 64 at the shortest
# stage period (1 ms) is longer than any plan a link's delay calls for; the oldest then goes.
MAX_HELD_STAGES = 64

# The robot's control state at each tick, in the manner of h11's _state.py: a table, not flags.
#   no_input         nothing received yet: the wheels stand, silently
#   acting           input within the command timeout and sensing fresh: steps k+1..5 decide
#   command_timeout  no input for robot.command_timeout_ms: the command watchdog stops the wheels
#   stale_sensing    input, but its observation older than control.max_observation_age_ms: stop
CONTROL_STATES = ("no_input", "acting", "command_timeout", "stale_sensing")
# (state, timed out) → the next state when the command watchdog fires; (state, sensing stale)
# → the next when it does not. Only "acting" moves the wheels.
_ON_TIMEOUT = {
    "no_input": "no_input",
    "acting": "command_timeout",
    "command_timeout": "command_timeout",
    "stale_sensing": "command_timeout",
}
_ON_INPUT = {False: "acting", True: "stale_sensing"}  # by: is the sensing stale?
# The command watchdog's state: stopped (Watchdog event 1 on entering it from a running state,
# 0 on leaving it; "no_input" is stopped from the start, without an event).
_WATCHDOG_STOPPED = {"no_input": True, "command_timeout": True, "acting": False, "stale_sensing": False}


def next_control_state(state: str, timed_out: bool, sensing_stale: bool) -> str:
    """The control state after a tick (CONTROL_STATES): `timed_out`, no input within the
    command timeout; `sensing_stale`, the newest observation too old (read only if not timed out)."""
    return _ON_TIMEOUT[state] if timed_out else _ON_INPUT[sensing_stale]


class RobotNode(Node):
    """Applies wheel commands every tick, running steps cut+1..5 itself.

    It carries no sensors: the pose it works from (when it runs step 3) is the
    camera's, relayed by the controller, and it knows exactly which commands it
    applied since, which is what makes robot-side prediction accurate.
    """

    name = "robot"

    def __init__(
        self,
        *,
        placement: Placement,
        robot: RobotParams,
        gains: ControlGains,
        path: ReferencePath,
        prior: SlipTable,
        learner: LearnerParams,
        sync: SyncParams,
        start_ns: int,
        status_history: int = 8,
        status_strategy: SendStrategy | None = None,
        max_observation_age_ms: float = MAX_OBSERVATION_AGE_MS,
    ):
        """`status_strategy`: when the status leaves (the controller echoes it back with
        StatusEcho); None: with every tick, carrying that tick's echoes."""
        self.row = row = placement.row
        super().__init__(sync, row.robot_syncs_with, start_ns)
        self.placement = placement
        self.robot = robot
        self.cut = placement.cut
        self.stage_type = row.stage_message
        # The row, read once (these run on every message and tick).
        self._takes_observation = row.carries("observation")
        self._takes_slip = row.carries("slip")
        self._takes_progress = row.carries("progress")
        self._takes_wheels = row.carries("wheels")
        # control.act_at = planned (a playout buffer): a stage message waits here until its act
        # time, the prediction's act_ns in the controller's clock, read in ours (this row
        # synchronises with the controller); at most the command timeout after it came, so that
        # no time far ahead holds the wheels on an old command while input keeps coming.
        self._holds = row.holds_until_planned
        self._held: deque[tuple[int, StageMessage]] = deque(maxlen=MAX_HELD_STAGES)  # (came, message)
        self._runs_predict = row.robot_runs("predict")
        self._runs_target = row.robot_runs("target")
        self._acts_every_tick = row.robot_acts_every_tick
        self.tick_ns = int(robot.tick_ms * 1e6)
        self.timeout_ns = int(robot.command_timeout_ms * 1e6)
        # Every step's object, from the row; its history is exact (the commands it applied). Its
        # sensing watchdog is on where the stage message carries the observation (cuts 0-2).
        self.pipeline = Pipeline.for_side(
            "robot", row, robot=robot, gains=gains, path=path, prior=prior, learner=learner,
            max_observation_age_ms=max_observation_age_ms,
        )  # fmt: skip
        self.wheels = STOP  # commanded (v'_l, v'_r) in force
        self._tick_due_ns = start_ns
        self._applied: deque[AppliedCommand] = deque(maxlen=status_history)
        # The newest stage message. Its class is the row's: what it carries is read by the
        # row's parts (casts to the part's Protocol, which the class check makes true).
        self._latest: StageMessage | None = None
        # In the controller's clock: the order its messages were sent in (a seq may jump, see
        # PROTOCOL.md §4; a time too far ahead the codec refuses).
        self._newest_stage_sent_ns: int | None = None
        self._latest_fresh = False  # not yet acted on
        self._last_input_ns: int | None = None
        self.control_state = "no_input"  # one of CONTROL_STATES
        # When the stage message carries the observation: (capture in our clock, pose).
        self._estimate: tuple[int, Pose] | None = None
        self._echoes: list[tuple[int, int]] = []  # (seq, received) since the last status
        self.status_strategy = status_strategy
        self._status_due_ns: int | None = None

    def next_timer_ns(self) -> int:
        """The next tick or sync request, whichever is first (own clock, ns)."""
        due = super().next_timer_ns()
        due = self._tick_due_ns if due is None else min(due, self._tick_due_ns)
        if self.status_strategy is not None:
            if self._status_due_ns is None:
                self._status_due_ns = self.status_strategy.next_send_ns(self._tick_due_ns)
            due = min(due, self._status_due_ns)
        return due

    def tick_due(self, now_ns: int) -> bool:
        """Whether a tick is due at now_ns, so the driver advances the world first."""
        return now_ns >= self._tick_due_ns

    def handle_message(self, peer: str, message: object, now_ns: int) -> None:
        """The controller's stage messages of this cut, clock synchronisation; else refused."""
        if self._handle_sync(peer, message, now_ns):
            return
        if type(message) is StatusEcho and peer == "controller" and self.status_strategy is not None:
            for seq, delay_ns in zip(message.echo_seqs, message.echo_delay_ns, strict=False):
                self.status_strategy.on_echo(seq, delay_ns, now_ns)
            self._status_due_ns = self.status_strategy.next_send_ns(now_ns)
            if len(self._echoes) >= MAX_ECHOES_PER_STATUS:
                self._status_due_ns = now_ns
            return
        if type(message) is not self.stage_type or peer != "controller":
            self._reject(now_ns, "unexpected", f"{type(message).__name__} from {peer}")
            return
        if self._newest_stage_sent_ns is not None and message.sent_ns <= self._newest_stage_sent_ns:
            # An older message never overrides a newer one.
            self._reject(now_ns, "outdated", f"stage {message.seq}")
            return
        if self._takes_slip:
            slip = cast(CarriesSlip, message)
            left, right = slip.slip_left_mm_s, slip.slip_right_mm_s
            bins = len(self.pipeline.model.mean_mm_s[0])
            if len(left) != bins or len(right) != bins:
                # A table of another length would fail at the first lookup of a missing bin.
                detail = f"stage {message.seq}: slip tables of {len(left)} and {len(right)} bins, not {bins}"
                self._reject(now_ns, "malformed", detail)
                return
        if self._takes_observation and not self._take_observation(message, now_ns):
            return
        if self._holds:
            self._held.append((now_ns, message))
        else:
            self._take_stage(message)
        self._newest_stage_sent_ns = message.sent_ns
        self._last_input_ns = now_ns
        self._echo(message.seq, now_ns)

    def _take_stage(self, message: StageMessage) -> None:
        """The stage message steps k+1..5 act on next (its slip model with it)."""
        if self._takes_slip:
            slip = cast(CarriesSlip, message)
            self.pipeline.model.load(slip.slip_left_mm_s, slip.slip_right_mm_s)
        self._latest, self._latest_fresh = message, True

    def _release_held(self, now_ns: int) -> None:
        """The held stage messages due by this tick (the one nearest their act time, or later)
        taken in order: the newest of them is acted on, the ones before it are superseded. Before
        the controller's clock is known, a message is due as it comes."""
        clock = self.peer_clocks["controller"]
        half_tick = self.tick_ns // 2
        held = self._held
        while held:
            came_ns, message = held[0]
            due_ns = came_ns
            if clock.synced:
                due_ns = min(
                    clock.to_local(cast(CarriesPrediction, message).act_ns), came_ns + self.timeout_ns
                )
                if due_ns - half_tick > now_ns:
                    return
            held.popleft()
            self._events.append(ev.StagePlayed(now_ns, message.seq, now_ns - came_ns, now_ns - due_ns))
            self._take_stage(message)

    def _take_observation(self, message: StageMessage, now_ns: int) -> bool:
        """Steps 1..k on the observation a stage message carries; False: nothing new to act on."""
        clock = self.peer_clocks["controller"]
        if not clock.synced:
            return False
        obs = cast(CarriesObservation, message)
        capture_ns = clock.to_local(obs.capture_ns)
        pose = Pose(obs.x_mm, obs.y_mm, obs.theta_rad)
        if self._estimate is not None and capture_ns <= self._estimate[0]:
            # The same observation again (the stream repeats it until a new one comes).
            self._latest, self._newest_stage_sent_ns = message, message.sent_ns
            self._echo(message.seq, now_ns)
            return False
        if self.row.robot_runs("estimate"):
            estimate = self.pipeline.estimator.estimate(capture_ns, pose)
            if estimate is None:
                self._reject(now_ns, "implausible", f"observation {obs.obs_seq}")
                return False
            pose = estimate
        self._estimate = (capture_ns, pose)
        self._events.append(ev.ObservationUsed(now_ns, obs.obs_seq, now_ns - capture_ns))
        if self.row.robot_runs("error_model"):
            steps = self.pipeline
            for (wheel, b), error in steps.learner.add(capture_ns, pose, steps.history).items():
                self._events.append(ev.SlipLearned(now_ns, wheel, b, error, steps.model.mean_mm_s[wheel][b]))
        return True

    def _saturated(self, left: float, right: float, seq: int, now_ns: int) -> tuple[float, float]:
        """Commanded speeds within ±robot.max_wheel_speed_mm_s, as the controller sends them; a
        command beyond it (a peer that does not saturate) is saturated and counted ("saturated")."""
        limit = self.robot.max_wheel_speed_mm_s
        if -limit <= left <= limit and -limit <= right <= limit:
            return left, right
        self._reject(now_ns, "saturated", f"stage {seq}: ({left:.6g}, {right:.6g}) mm/s beyond ±{limit:g}")
        return max(-limit, min(limit, left)), max(-limit, min(limit, right))

    def _echo(self, seq: int, received_ns: int) -> None:
        if len(self._echoes) < MAX_ECHOES_PER_STATUS:  # beyond that the stream is far too fast
            self._echoes.append((seq, received_ns))
        if self.status_strategy is not None and len(self._echoes) >= MAX_ECHOES_PER_STATUS:
            # A slow status stream must not lose echoes of a fast stage stream: a full list leaves now.
            self._status_due_ns = received_ns

    def peer_restarted(self, peer: str, now_ns: int) -> None:
        """As Node's, and the controller's stream ordering starts again."""
        super().peer_restarted(peer, now_ns)
        if peer == "controller":
            self._newest_stage_sent_ns = None
            self._held.clear()  # planned in the clock of a process that is gone: the new one plans anew

    def handle_timer(self, now_ns: int) -> None:
        """Send due sync requests; tick if due (steps k+1..5, the watchdog, the status)."""
        self._run_sync(now_ns)
        if now_ns >= self._tick_due_ns:
            self._tick(now_ns)
        if self._status_due_ns is not None and now_ns >= self._status_due_ns:
            self._send_status(now_ns)

    def _tick(self, now_ns: int) -> None:
        lateness = now_ns - self._tick_due_ns
        # A stall longer than a tick skips the missed ticks, keeping to the tick grid.
        self._tick_due_ns = next_slot_ns(self._tick_due_ns, self.tick_ns, now_ns, on_grid=True)
        silence = now_ns - self._last_input_ns if self._last_input_ns is not None else math.inf
        timed_out = silence > self.timeout_ns
        was_stopped = _WATCHDOG_STOPPED[self.control_state]
        if not timed_out and was_stopped:
            self._events.append(ev.Watchdog(now_ns, 0, int(silence)))  # logged before the sensing check's
        if self._held:
            self._release_held(now_ns)
        # The sensing check logs its own event, and only runs while input comes.
        estimate = self._estimate
        stale = (
            not timed_out
            and estimate is not None
            and self.pipeline.sensing.too_old(now_ns, estimate[0], self._events)
        )
        self.control_state = state = next_control_state(self.control_state, timed_out, stale)
        if timed_out and not was_stopped:
            self._events.append(ev.Watchdog(now_ns, 1, int(silence)))
        wheels, source = self._decide(now_ns) if state == "acting" else (STOP, -1)
        # The wheel speeds passed one by one: a compiled build then calls without an argument tuple.
        left, right = wheels
        if wheels != self.wheels:
            self.wheels = wheels
            self.pipeline.history.add(now_ns, left, right)
            self._applied.append(AppliedCommand(source, now_ns, left, right))
            self._events.append(ev.CommandApplied(now_ns, source, left, right))
        else:
            left, right = self.wheels
        self._events.append(ev.Tick(now_ns, lateness, left, right))
        if self.status_strategy is None:
            self._send_status(now_ns)

    def _send_status(self, now_ns: int) -> None:
        """The status: the recent command changes and the echoes since the previous one."""
        echo_seqs = tuple([seq for seq, _ in self._echoes])
        echo_received = tuple([t for _, t in self._echoes])
        self._echoes.clear()
        status = RobotStatus(self._next_seq("status"), now_ns, tuple(self._applied), echo_seqs, echo_received)
        self._outgoing.append(("controller", status))
        if self.status_strategy is not None:
            self.status_strategy.on_sent(status.seq, now_ns)
            self._status_due_ns = self.status_strategy.next_send_ns(now_ns)

    def _decide(self, now_ns: int) -> tuple[tuple[float, float], int]:
        """Steps k+1..5 on the newest stage message: the wheel speeds and the seq they come from."""
        if not self._acts_every_tick and not self._latest_fresh:
            # Each message is acted on once; the wheels hold until the next.
            return self.wheels, self._applied[-1].source_seq if self._applied else -1
        self._latest_fresh = False
        # Set with the first input, which the watchdog waits for; with the observation
        # that came with it when the robot predicts.
        message = self._latest
        assert message is not None
        if self._takes_wheels:
            wheels = cast(CarriesWheels, message)
            return self._saturated(wheels.left_mm_s, wheels.right_mm_s, message.seq, now_ns), message.seq
        if self._runs_predict:
            # From the capture to now with the commands we know we applied: our history is final.
            assert self._estimate is not None
            capture_ns, pose = self._estimate
            steps = self.pipeline
            pose = steps.predictor.predict(capture_ns, pose, now_ns, steps.history, steps.model, now_ns)
        else:  # the prediction the stage message carries
            predicted = cast(CarriesPrediction, message)
            pose = Pose(predicted.x_mm, predicted.y_mm, predicted.theta_rad)
        if self._runs_target:
            if self._takes_progress:
                # Step 4 from the controller's progress, as the controller ran it on this pose: the
                # two sides select the same target, whatever each saw before.
                self.pipeline.selector.take_progress(cast(CarriesProgress, message).progress_mm)
            target = self.pipeline.selector.target_for(pose)
        else:
            targeted = cast(CarriesTarget, message)
            target = (targeted.target_x_mm, targeted.target_y_mm)
        return self.pipeline.law.commands(pose, target, self.pipeline.model), message.seq
