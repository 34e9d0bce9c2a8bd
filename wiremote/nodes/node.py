"""Camera, controller and robot as sans-IO state machines.

Like aioquic's QuicConnection, a node never reads a clock, opens a socket,
sleeps or draws unseeded randomness. Its inputs are

    handle_message(peer, message, now_ns)   a decoded datagram and when it arrived
    handle_timer(now_ns)                    the timer it asked for fired

and its outputs, which the driver drains after each input, are

    take_outgoing() -> [(peer, message)]    datagrams to send
    take_events()   -> [event]              records for the run log
    next_timer_ns() -> int | None           when it next wants handle_timer

All times are the node's own clock, integer nanoseconds. The simulator
(wiremote.sim.simulator) and the asyncio services drive these same classes.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from wiremote.nodes import events as ev
from wiremote.nodes.clock import PeerClock
from wiremote.nodes.events import Event
from wiremote.nodes.messages import (
    SYNC_LIFESPAN_NS,
    Message,
    SyncReply,
    SyncRequest,
)

__all__ = [
    "MAX_ECHOES_PER_STATUS",
    "MAX_OBSERVATION_AGE_MS",
    "STOP",
    "CameraParams",
    "DelayPredictor",
    "DelayQuantile",
    "LearnerParams",
    "Node",
    "SyncParams",
]

STOP: Final = (0.0, 0.0)  # wheel speeds (left, right), mm/s
# The sensing watchdog's default bound on the age of the newest observation (ms): the camera
# link's 133 ms delay plus 3.5 frames at 30 fps (117 ms), which covers the frame interval
# (33 ms), the wireless hop and a stage period of normal operation with two frames to spare.
MAX_OBSERVATION_AGE_MS: Final = 250.0
MAX_ECHOES_PER_STATUS: Final = 16
# Sync requests waiting for their replies, per peer: a sync lifespan's worth at the shortest
# interval (1 ms, config sync.*_interval_ms), a bound on memory, never reached otherwise.
MAX_PENDING_SYNC: Final = 2048
# The one-way delays of the stage stream a planned act time is taken from (control.act_at =
# planned): the newest 1024, 10 s at the default 10 ms period. Over 256 a 0.9-0.99 quantile of a
# heavy-tailed link rested on a handful of tail samples and jumped as each came and went, and
# some runs lost the path (EXPERIMENTS.md, "The playout buffer"); a link that changes is
# followed within a few seconds all the same.
PLAN_DELAY_SAMPLES: Final = 1024


@dataclass(frozen=True)
class CameraParams:
    """The camera's frame rate (Hz) and measurement noise. The defaults of these classes
    are the configuration's (wiremote.config.schema), written once there."""

    fps: float
    position_noise_mm: float  # standard deviation of each coordinate
    heading_noise_rad: float


@dataclass(frozen=True)
class SyncParams:
    """How often a node measures a peer's clock: fast until it has a few samples."""

    fast_interval_ms: float
    interval_ms: float
    fast_samples: int = 8  # not a configuration key


@dataclass(frozen=True)
class LearnerParams:
    """How step 2 learns the slip model: window length and how much a new estimate weighs."""

    interval_s: float  # observations per least-squares slip estimate
    forgetting: float  # the smallest weight a new estimate gets
    prior_weight: float  # the prior counts as this many estimates


@dataclass(frozen=True)
class DelayPredictor:
    """How the controller predicts the delay until a message it sends acts on the wheels."""

    kind: str  # ewma: follow the measured delays; fixed: always `initial_ms`
    initial_ms: float
    gain: float  # EWMA weight of a new measurement
    # Correct the command history with the robot's reports of when each command
    # acted. Off, the controller relies on its own send log shifted by the
    # predicted delay alone (the source study's architecture 1, literally).
    feedback: bool
    # With control.act_at = planned: the quantile of the measured one-way delays planned for.
    plan_quantile: float


class DelayQuantile:
    """A quantile of the newest `samples` delays: the smallest delay with at least that fraction
    of them at or below it (a sorted copy kept as they come and go, bisect-cheap at this size)."""

    def __init__(self, quantile: float, samples: int = PLAN_DELAY_SAMPLES):
        if not 0.0 <= quantile <= 1.0:
            raise ValueError(f"a quantile is within [0, 1], got {quantile}")
        self.quantile = quantile
        self.samples = samples
        self._arrived: deque[int] = deque()
        self._sorted: list[int] = []

    def add(self, delay_ns: int) -> int:
        """One more delay, ns (the oldest leaves beyond `samples`); the quantile with it."""
        self._arrived.append(delay_ns)
        bisect.insort(self._sorted, delay_ns)
        if len(self._arrived) > self.samples:
            del self._sorted[bisect.bisect_left(self._sorted, self._arrived.popleft())]
        return self._at_quantile()

    def value_ns(self) -> int | None:
        """The quantile, ns; None before the first delay."""
        return self._at_quantile() if self._sorted else None

    def _at_quantile(self) -> int:
        n = len(self._sorted)
        return self._sorted[min(n - 1, max(0, math.ceil(self.quantile * n) - 1))]


class Node:
    """What the three nodes share: outputs, sequence numbers, clock synchronisation."""

    name = "node"

    def __init__(self, sync: SyncParams, sync_peers: tuple[str, ...], start_ns: int):
        self._outgoing: list[tuple[str, Message]] = []
        self._events: list[Event] = []
        self._seq: dict[str, int] = {}
        self.sync = sync
        self.peer_clocks = {peer: PeerClock() for peer in sync_peers}
        self._sync_due_ns = dict.fromkeys(sync_peers, start_ns)
        self._sync_requests: dict[str, dict[int, int]] = {peer: {} for peer in sync_peers}
        # The least-delayed exchange a stream gave since the last sync slot, per peer:
        # (delay, t1, t2, t3, t4). It stands in for that slot's SyncRequest.
        self._stream_samples: dict[str, tuple[int, int, int, int, int]] = {}

    # --- outputs --------------------------------------------------------------
    # Both are asked after every input, and most inputs produce nothing: then an empty tuple,
    # not a new list each time.
    def take_outgoing(self) -> Sequence[tuple[str, Message]]:
        """The datagrams to send since the last call: (peer, message)."""
        out = self._outgoing
        if not out:
            return ()
        self._outgoing = []
        return out

    def take_events(self) -> Sequence[Event]:
        """The run-log records since the last call, in order."""
        out = self._events
        if not out:
            return ()
        self._events = []
        return out

    def next_timer_ns(self) -> int | None:
        """When the node next wants handle_timer (own clock, ns); None: no timer."""
        # min(..., default=None), spelled out: it runs after every input, and a compiled loop
        # does without the builtin's keyword call.
        due: int | None = None
        for t in self._sync_due_ns.values():
            if due is None or t < due:
                due = t
        return due

    def _next_seq(self, stream: str) -> int:
        seq = self._seq.get(stream, 0)
        self._seq[stream] = seq + 1
        return seq

    # --- clock synchronisation ---------------------------------------------------
    def _run_sync(self, now_ns: int) -> None:
        for peer, due in self._sync_due_ns.items():
            if now_ns < due:
                continue
            stream_sample = self._stream_samples.pop(peer, None)
            if stream_sample is not None:
                # A stream already carried four timestamps both ways: no request, so
                # that a queued link carries the stream alone.
                _, t1, t2, t3, t4 = stream_sample
                self._add_clock_sample(peer, t1, t2, t3, t4, now_ns)
            else:
                seq = self._next_seq("sync")
                pending = self._sync_requests[peer]
                # A reply may come as long as the exchange lives: requests are kept that long,
                # not a fixed number (16 kept at 10 ms a request all expired before a 266 ms
                # round trip's replies, and the clock never synced: no stage message left).
                while pending:  # oldest first: a dict keeps the order they were sent in
                    oldest = next(iter(pending))
                    if now_ns - pending[oldest] <= SYNC_LIFESPAN_NS and len(pending) < MAX_PENDING_SYNC:
                        break
                    del pending[oldest]
                pending[seq] = now_ns
                self._outgoing.append((peer, SyncRequest(seq, now_ns)))
            fast = len(self.peer_clocks[peer].samples) < self.sync.fast_samples
            interval = self.sync.fast_interval_ms if fast else self.sync.interval_ms
            self._sync_due_ns[peer] = now_ns + int(interval * 1e6)

    def handle_message(self, peer: str, message: object, now_ns: int) -> None:
        """A decoded datagram from `peer`, arrived at now_ns (own clock). Here: clock
        synchronisation only, anything else refused; the controller and robot add their streams."""
        if not self._handle_sync(peer, message, now_ns):
            self._reject(now_ns, "unexpected", type(message).__name__)

    def _handle_sync(self, peer: str, message: object, now_ns: int) -> bool:
        if isinstance(message, SyncRequest):
            reply = SyncReply(self._next_seq("sync_reply"), now_ns, message.seq, message.sent_ns, now_ns)
            self._outgoing.append((peer, reply))
            return True
        if isinstance(message, SyncReply):
            t1 = self._sync_requests.get(peer, {}).pop(message.request_seq, None)
            if t1 is None or t1 != message.request_sent_ns:
                self._events.append(ev.Rejected(now_ns, "unexpected", f"sync reply {message.request_seq}"))
                return True
            self._add_clock_sample(peer, t1, message.request_received_ns, message.sent_ns, now_ns, now_ns)
            return True
        return False

    def _add_clock_sample(self, peer: str, t1: int, t2: int, t3: int, t4: int, now_ns: int) -> None:
        clock = self.peer_clocks[peer]
        clock.add_sample(t1, t2, t3, t4)
        delay = (t4 - t1) - (t3 - t2)
        self._events.append(ev.ClockSample(now_ns, peer, int(clock.offset_ns(now_ns)), delay))

    def _stream_exchange(self, peer: str, t1: int, t2: int, t3: int, t4: int) -> None:
        """A stream message we sent at t1 (ours), that the peer received at t2 and echoed
        in a message it sent at t3 (its clock), reached us at t4: a clock sample for free.

        Of those since the last sync slot, the least-delayed is kept (the NTP clock
        filter's idea: it saw the least queueing, so the least asymmetry)."""
        if peer not in self._sync_due_ns:
            return
        delay = (t4 - t1) - (t3 - t2)
        if delay < 0 or t4 < t1:
            return
        best = self._stream_samples.get(peer)
        if best is None or delay < best[0]:
            self._stream_samples[peer] = (delay, t1, t2, t3, t4)

    def _reject(self, now_ns: int, reason: str, detail: str) -> None:
        self._events.append(ev.Rejected(now_ns, reason, detail))

    def peer_restarted(self, peer: str, now_ns: int) -> None:
        """The peer is a new process (the transport saw a newer epoch): its sequence
        numbers start again and its clock may differ, so forget what depended on them."""
        if peer in self.peer_clocks:
            self.peer_clocks[peer] = PeerClock()
            self._sync_requests[peer].clear()
            self._stream_samples.pop(peer, None)
            self._sync_due_ns[peer] = now_ns
        self._events.append(ev.PeerRestarted(now_ns, peer))
