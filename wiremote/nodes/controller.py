"""The controller node: runs steps 1..k of the pipeline and sends the stage stream to the robot.

Which steps it runs and what it sends is its placement's row of the cut table
(wiremote.nodes.cuts); nothing here branches on the cut index itself.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from wiremote.model.control import ControlGains
from wiremote.model.kinematics import Pose, RobotParams
from wiremote.model.slip import SlipTable
from wiremote.model.trajectory import ReferencePath
from wiremote.nodes import events as ev
from wiremote.nodes.cuts import Placement
from wiremote.nodes.messages import Observation, RobotStatus, StatusEcho
from wiremote.nodes.node import (
    MAX_ECHOES_PER_STATUS,
    MAX_OBSERVATION_AGE_MS,
    STOP,
    DelayPredictor,
    DelayQuantile,
    LearnerParams,
    Node,
    SyncParams,
)
from wiremote.nodes.pipeline import Pipeline
from wiremote.nodes.strategies import SendStrategy

__all__ = ["ControllerNode"]


class ControllerNode(Node):
    """Runs steps 1..cut of the pipeline and sends the stage message over the wireless link."""

    name = "controller"

    def __init__(
        self,
        *,
        placement: Placement,
        robot: RobotParams,
        gains: ControlGains,
        path: ReferencePath,
        prior: SlipTable,
        learner: LearnerParams,
        delay_predictor: DelayPredictor,
        strategy: SendStrategy,
        sync: SyncParams,
        start_ns: int,
        echo_status: bool = False,
        max_observation_age_ms: float = MAX_OBSERVATION_AGE_MS,
    ):
        """`echo_status`: tell the robot which statuses arrived (StatusEcho), for the send
        strategy of its status stream; off when that stream keeps to the robot's tick."""
        self.row = row = placement.row
        super().__init__(sync, row.controller_syncs_with, start_ns)
        self.placement = placement
        self.robot = robot
        self.cut = placement.cut
        # The row, read once for what runs on every status and send.
        self._learns = row.controller_runs("error_model")
        self._predicts = row.controller_runs("predict")
        self._targets = row.controller_runs("target")
        self._commands = row.controller_commands
        self._sends_observation = row.carries("observation")
        self._sends_slip = row.carries("slip")
        self._sends_progress = row.carries("progress")
        self._stage_parts = row.stage_parts
        self.strategy = strategy
        self.delay_predictor = delay_predictor
        self.predicted_delay_ns = int(delay_predictor.initial_ms * 1e6)
        # control.act_at = planned: the robot holds each stage until its act time, which is
        # planned for a quantile of the stage stream's one-way delays (the echoes' arrivals: what
        # the link took, not what the robot's holding made of it), not for their mean.
        self._plans = row.holds_until_planned
        self._stage_delays = DelayQuantile(delay_predictor.plan_quantile)
        # Every step's object, from the row; its history is what the robot reported, in our clock.
        # Its sensing watchdog is on where the stage message carries no observation (cuts 3-5).
        self.pipeline = Pipeline.for_side(
            "controller", row, robot=robot, gains=gains, path=path, prior=prior, learner=learner,
            max_observation_age_ms=max_observation_age_ms,
        )  # fmt: skip
        self.history_known_until_ns = -1
        self._last_applied_robot_ns = -1
        # Commands sent (cut 5) or that the robot will take from a stage message (cuts 3, 4),
        # not yet reported applied:
        # (seq, sent_ns, left, right, act_ns planned for it).
        self._pending: deque[tuple[int, int, float, float, int]] = deque()
        self._sent_ns: dict[int, int] = {}
        self._latest: tuple[int, int, Pose] | None = None  # (obs_seq, capture in our clock, pose)
        self._newest_obs_sent_ns: int | None = None  # the camera's clock: the order it sent them in
        self._learn_queue: deque[tuple[int, Pose]] = deque()
        # The robot restarted: the next observation, not an older one, re-finds the progress.
        self._refind_progress = False
        self._stream_due_ns: int | None = None
        self.echo_status = echo_status
        self._status_echoes: list[tuple[int, int]] = []  # (status seq, one-way delay) not yet echoed

    def next_timer_ns(self) -> int | None:
        """The next sync request or stage message, whichever is first (own clock, ns)."""
        due = super().next_timer_ns()
        if self._stream_due_ns is not None:
            due = self._stream_due_ns if due is None else min(due, self._stream_due_ns)
        return due

    def handle_timer(self, now_ns: int) -> None:
        """Send what is due at now_ns: sync requests, the stage message."""
        self._run_sync(now_ns)
        if self._stream_due_ns is not None and now_ns >= self._stream_due_ns:
            sent = self._send_stage(now_ns)
            # Withheld (the observation is too old to predict from): the stream pauses until
            # the next observation, which resumes it at once.
            self._stream_due_ns = self.strategy.next_send_ns(now_ns) if sent else None

    def handle_message(self, peer: str, message: object, now_ns: int) -> None:
        """The camera's observations, the robot's status, clock synchronisation; else refused."""
        if self._handle_sync(peer, message, now_ns):
            return
        if isinstance(message, Observation) and peer == "camera":
            self._on_observation(message, now_ns)
        elif isinstance(message, RobotStatus) and peer == "robot":
            self._on_status(message, now_ns)
        else:
            self._reject(now_ns, "unexpected", f"{type(message).__name__} from {peer}")

    # --- inputs ---------------------------------------------------------------
    def _on_observation(self, obs: Observation, now_ns: int) -> None:
        clock = self.peer_clocks["camera"]
        if not clock.synced:
            return  # capture time cannot be placed in our clock yet
        if self._newest_obs_sent_ns is not None and obs.sent_ns <= self._newest_obs_sent_ns:
            self._reject(now_ns, "outdated", f"observation {obs.seq}")
            return
        self._newest_obs_sent_ns = obs.sent_ns
        capture_ns = clock.to_local(obs.capture_ns)
        pose = Pose(obs.x_mm, obs.y_mm, obs.theta_rad)
        if self.row.controller_runs("estimate"):
            estimate = self.pipeline.estimator.estimate(capture_ns, pose)
            if estimate is None:
                self._reject(now_ns, "implausible", f"observation {obs.seq}")
                return
            pose = estimate
        self._latest = (obs.seq, capture_ns, pose)
        if self._refind_progress:
            self._refind_progress = False
            self.pipeline.selector.forget()
        self._events.append(ev.ObservationUsed(now_ns, obs.seq, now_ns - capture_ns))
        if self._learns:
            self._learn_queue.append((capture_ns, pose))
            self._learn(now_ns)
        if self._stream_due_ns is None:
            self._stream_due_ns = self.strategy.next_send_ns(now_ns)

    def _on_status(self, status: RobotStatus, now_ns: int) -> None:
        clock = self.peer_clocks["robot"]
        synced = clock.synced
        # Each echo is a four-timestamp exchange (the stage stream measures the clock, from the
        # start) and, once the clock is known, a one-way delay for the send strategy. Lengths may
        # differ in a hostile datagram: pair what pairs, never raise.
        for echo_seq, received_ns in zip(status.echo_seqs, status.echo_received_ns, strict=False):
            sent = self._sent_ns.get(echo_seq)
            if sent is not None:
                self._stream_exchange("robot", sent, received_ns, status.sent_ns, now_ns)
                if synced:
                    one_way_ns = clock.to_local(received_ns) - sent
                    self.strategy.on_echo(echo_seq, one_way_ns, now_ns)
                    if self._plans:
                        self.predicted_delay_ns = self._stage_delays.add(one_way_ns)
        if not synced:
            return
        if self._stream_due_ns is not None and status.echo_seqs:
            # An echo may change the period, and with it the next deadline (as the robot's does).
            self._stream_due_ns = self.strategy.next_send_ns(now_ns)
        if self.echo_status:
            self._status_echoes.append((status.seq, max(0, now_ns - clock.to_local(status.sent_ns))))
            if len(self._status_echoes) >= MAX_ECHOES_PER_STATUS:
                self._send_status_echo(now_ns)
        # Without feedback the controller keeps its own log of the commands it sent,
        # which it has only when it runs step 5; otherwise it learns them from the robot.
        feedback = self.delay_predictor.feedback or not self._commands
        for applied in status.applied:
            if applied.applied_ns <= self._last_applied_robot_ns:
                continue
            self._last_applied_robot_ns = applied.applied_ns
            applied_ns = clock.to_local(applied.applied_ns)
            if feedback:
                self.pipeline.history.add(applied_ns, applied.left_mm_s, applied.right_mm_s)
            sent = self._sent_ns.get(applied.source_seq)
            if sent is not None:
                delay = applied_ns - sent
                self._events.append(
                    ev.StreamDelay(now_ns, applied.source_seq, delay, self.predicted_delay_ns)
                )
                if self.delay_predictor.kind == "ewma" and not self._plans:
                    self.predicted_delay_ns += int(
                        self.delay_predictor.gain * (delay - self.predicted_delay_ns)
                    )
            while feedback and self._pending and self._pending[0][0] <= applied.source_seq:
                self._pending.popleft()
        if feedback:
            self.history_known_until_ns = max(self.history_known_until_ns, clock.to_local(status.sent_ns))
        if self._learns:
            self._learn(now_ns)

    def peer_restarted(self, peer: str, now_ns: int) -> None:
        """As Node's, and the peer's stream ordering starts again."""
        super().peer_restarted(peer, now_ns)
        if peer == "camera":
            self._newest_obs_sent_ns = None
        elif peer == "robot":
            self._last_applied_robot_ns = -1
            # The robot's process hosts the world (services/robot.py): it may start again from
            # the path's start, so step 4 re-finds the progress from the next observation.
            self._refind_progress = True

    def _learn(self, now_ns: int) -> None:
        # Slip can only be solved over a span whose commands the robot has reported.
        steps = self.pipeline
        while self._learn_queue and self._learn_queue[0][0] <= self.history_known_until_ns:
            capture_ns, pose = self._learn_queue.popleft()
            for (wheel, b), error in steps.learner.add(capture_ns, pose, steps.history).items():
                self._events.append(ev.SlipLearned(now_ns, wheel, b, error, steps.model.mean_mm_s[wheel][b]))

    # --- output ---------------------------------------------------------------
    def _send_stage(self, now_ns: int) -> bool:
        """Run steps 3..k that fall to the controller on the latest pose, send what step k produced;
        False: withheld by the sensing watchdog (cuts 3 and 4)."""
        assert self._latest is not None
        obs_seq, capture_ns, pose = self._latest
        steps = self.pipeline
        stale = steps.sensing.too_old(now_ns, capture_ns, self._events)
        if stale and not self._commands:
            return False  # no prediction from a pose this old: the robot's command watchdog stops it
        seq = self._next_seq("stage")
        # Each part's values in STAGE_PARTS order: ints, floats or tuples of floats by part,
        # which the row's message type takes by position.
        parts: dict[str, tuple[Any, ...]] = {}
        if self._sends_observation:
            parts["observation"] = (obs_seq, capture_ns, *pose)
        if self._sends_slip:
            parts["slip"] = steps.model.snapshot()
        if self._predicts:
            act_ns = now_ns + self.predicted_delay_ns
            if self._plans:  # the robot holds each until its planned time
                assumed = [(act, (l, r)) for _, _, l, r, act in self._pending]
            else:
                assumed = [(sent + self.predicted_delay_ns, (l, r)) for _, sent, l, r, _ in self._pending]
            # Reported history is final up to the last status; pending commands are assumptions.
            settled = self.history_known_until_ns if self.delay_predictor.feedback else -1
            pose = steps.predictor.predict(
                capture_ns, pose, act_ns, steps.history, steps.model, settled, assumed
            )
            parts["prediction"] = (act_ns, *pose)
            # Steps 4 and 5 on this prediction. At cuts 3 and 4 the robot runs them on what this
            # message carries (the same path, slip snapshot and control law), so they give the
            # command it will apply: kept pending like a sent command, or the next prediction
            # would miss every command still in flight and the robot would oscillate.
            if self._sends_progress:
                # Where the robot's step 4 starts: re-found from this pose first after a restart.
                parts["progress"] = (steps.selector.start_for(pose),)
            target = steps.selector.target_for(pose)
            if self._targets:
                parts["target"] = target
            wheels = STOP if stale else steps.law.commands(pose, target, steps.model)
            left, right = wheels
            if self._commands:
                parts["wheels"] = wheels
            if self.delay_predictor.feedback or not self._commands:
                self._pending.append((seq, now_ns, left, right, act_ns))
            else:
                # Assumed to act after the predicted delay, and never corrected.
                steps.history.add(act_ns, left, right)
                self.history_known_until_ns = act_ns
        values: tuple[Any, ...] = (seq, now_ns)
        for part in self._stage_parts:
            values += parts[part]
        message = self.row.stage_message(*values)
        self._sent_ns[seq] = now_ns
        if len(self._sent_ns) > 512:
            del self._sent_ns[next(iter(self._sent_ns))]
        self._outgoing.append(("robot", message))
        self._events.append(ev.StageSent(now_ns, seq, self.cut))
        self.strategy.on_sent(seq, now_ns)
        if self._status_echoes:
            self._send_status_echo(now_ns)
        return True

    def _send_status_echo(self, now_ns: int) -> None:
        """The statuses received since the last echo, and their delays, back to the robot."""
        seqs = tuple(seq for seq, _ in self._status_echoes)
        delays = tuple(d for _, d in self._status_echoes)
        self._status_echoes.clear()
        self._outgoing.append(("robot", StatusEcho(self._next_seq("status_echo"), now_ns, seqs, delays)))
