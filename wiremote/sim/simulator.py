"""A discrete-event simulator in virtual time that drives the sans-IO endpoints.

Each node sits behind its wire endpoint (wiremote.wire.endpoint), as in the services:
what it sends is encoded to the datagram the services would send, the bytes cross the
same netem link models the proxy uses (a `rate` counts their length, a corruption flips
one of their bits), and the receiver's endpoint decodes and checks them (MAC, replay
window, staleness against its own clock estimates) before its node sees them. Each node
keeps its own clock (offset and drift from ClockSpec). Deterministic for a seed: the only
source of randomness is the seeded generators of wiremote.build.
"""

from __future__ import annotations

import gc
import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Final

import numpy as np
from numpy.typing import NDArray

from netem.model import Copies, LinkModel
from wiremote.config import build
from wiremote.config.schema import Config
from wiremote.nodes.clock import ClockSpec
from wiremote.nodes.events import Event
from wiremote.nodes.node import Node
from wiremote.topology import LINK_OF, NODES
from wiremote.wire.codec import INSECURE_KEY, MAC_BYTES, Codec, Message, Parsed
from wiremote.wire.endpoint import Endpoint

__all__ = ["SIM_EPOCH", "SIM_KEY", "LinkRecord", "SimResult", "simulate"]

_TIMER: Final = 0
_DELIVER: Final = 1


@dataclass
class LinkRecord:
    """Per-datagram record of one link: when it was offered and when it left (−1: dropped)."""

    kind: list[str] = field(default_factory=list)  # the message type's name
    sent_ns: list[int] = field(default_factory=list)
    released_ns: list[int] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)


@dataclass
class SimResult:
    """One simulated run: its config, what truly happened, what each node logged, each link's record."""

    config: Config
    wall_s: float
    # Per robot tick: t_s, x_mm, y_mm, theta_rad, commanded and actual speeds.
    truth: dict[str, NDArray[np.float64]]
    events: dict[str, list[Event]]  # node → its events, in order
    links: dict[str, LinkRecord]
    clocks: dict[str, ClockSpec]


# One direction's link model (LinkModel.offer), its datagrams' message types, and its record.
_Route = tuple[Callable[[int, int], tuple[Copies, str | None]], list[type[Message]], LinkRecord]

# The run's key: a simulation authenticates nothing, but its datagrams carry a MAC as the
# services' do (same length, same checks).
SIM_KEY: Final = INSECURE_KEY
# Every node's epoch: the services' is the wall clock in ns, which msgpack packs as a uint64,
# as it does this: the datagrams are as long as the services'.
SIM_EPOCH: Final = 1 << 62


def _flipped(data: bytes, bit: int) -> bytes:
    """`data` with bit `bit` flipped, as the proxy corrupts a copy (netem/proxy.py)."""
    out = bytearray(data)
    out[(bit // 8) % len(data)] ^= 1 << (bit % 8)
    return bytes(out)


def _ideal(spec: ClockSpec) -> bool:
    """A clock that reads true time: its conversions are the identity, and cost nothing."""
    return spec.offset_s == 0.0 and spec.drift_ppm == 0.0


def _identity(t_ns: int) -> int:
    return t_ns


def _deadline_true_ns(spec: ClockSpec, local_ns: int) -> int:
    """The first true time at which the node's clock reads at least local_ns."""
    t = spec.true_ns(local_ns)
    while spec.local_ns(t) < local_ns:
        t += 1
    return t


def simulate(
    config: Config, keep_events: bool = True, wall_clock: Callable[[], float] | None = None
) -> SimResult:
    """Run one configuration in virtual time. `wall_clock` (e.g. time.perf_counter, passed by
    the CLI) only measures how long the run took: the simulation itself reads no clock."""
    wall_start = wall_clock() if wall_clock else 0.0
    run = _Run(config, keep_events)
    # The loop makes no reference cycles, only many small records that the cyclic collector
    # would rescan again and again (every event is kept): it stays off until the loop is done.
    collecting = gc.isenabled()
    gc.disable()
    try:
        run.until(int(config["duration_s"] * 1e9))
    finally:
        if collecting:
            gc.enable()
    return run.result(wall_clock() - wall_start if wall_clock else 0.0)


# A heap entry: (true time, order, _TIMER or _DELIVER, node, (sender, datagram, what it parses
# to if known) to deliver, or None). `order` breaks ties: equal times run as scheduled. A copy
# whose parse is known travels as its datagram's body only (_Run._carry).
_Entry = tuple[int, int, int, str, tuple[str, bytes, Parsed | None] | None]


class _Run:
    """One simulated run: the participants (three endpoints and the world), the link models
    between them, and the heap of what happens next, in true time."""

    def __init__(self, config: Config, keep_events: bool):
        self.config, self.keep_events = config, keep_events
        streams = build.rngs(config["seed"])
        self.clocks = {n: build.clock_spec(config, n) for n in NODES}
        self.camera = build.camera_node(config, self.clocks["camera"].local_ns(0), streams["camera"])
        self.controller = build.controller_node(config, self.clocks["controller"].local_ns(0))
        self.robot = build.robot_node(config, self.clocks["robot"].local_ns(0))
        nodes: dict[str, Node] = {"camera": self.camera, "controller": self.controller, "robot": self.robot}
        self.endpoints = {n: Endpoint(nodes[n], Codec(n, SIM_KEY, SIM_EPOCH)) for n in NODES}
        self.world = build.world(config, streams["world"])
        models = build.link_models(config, streams)
        self.records = {name: LinkRecord() for name in models}
        # Per link, the message type of each datagram: named once at the end (cheaper per datagram).
        self.kinds: dict[str, list[type[Message]]] = {name: [] for name in models}
        self.routes = _routes(models, self.kinds, self.records)
        self.events: dict[str, list[Event]] = {name: [] for name in NODES}
        self.truth_rows: list[float] = []  # per robot tick, its row's values one after another
        self.to_local, self.to_true = _clock_maps(self.clocks)
        self.heap: list[_Entry] = []
        self.order = itertools.count()
        self.scheduled: dict[str, int | None] = dict.fromkeys(NODES)  # each node's pending timer
        for name, endpoint in self.endpoints.items():
            self._schedule(name, endpoint)

    def _schedule(self, name: str, endpoint: Endpoint) -> None:
        """The node's next timer on the heap (its clock's deadline in true time)."""
        local = endpoint.next_timer_ns()
        if local is None:
            self.scheduled[name] = None
            return
        t = self.to_true[name](local)
        if self.scheduled[name] != t:
            self.scheduled[name] = t
            heapq.heappush(self.heap, (t, next(self.order), _TIMER, name, None))

    def _carry(
        self,
        route: _Route,
        sign: Callable[[bytes], bytes],
        sender: str,
        peer: str,
        body: bytes,
        parsed: Parsed,
        now_ns: int,
    ) -> None:
        """One datagram (`body`, which `sign` makes the datagram) over its link: each copy the
        model releases onto the heap, recorded."""
        submit, link_kinds, record = route
        # The UDP payload, MAC included, is what the proxy's `rate` counts too.
        releases, dropped = submit(now_ns, len(body) + MAC_BYTES)
        link_kinds.append(type(parsed[3]))
        record.sent_ns.append(now_ns)
        if not releases:
            record.released_ns.append(-1)
            reason = dropped or "loss"
            record.dropped[reason] = record.dropped.get(reason, 0) + 1
            return
        # Its arrival is its first intact copy's, as the receiver logs it; a datagram whose every
        # copy is corrupted never arrives (lost, as in real time). Every copy reaches the
        # receiver's endpoint, which refuses a corrupted one (auth) and a duplicate (replay), as
        # the services do. An intact copy is known to parse to what it was encoded from: it
        # travels as its body, unsigned (the MAC's value is read only where a receiver checks
        # it, a corrupted copy, which is signed and then has its bit flipped).
        heap, order, push = self.heap, self.order, heapq.heappush
        arrived_ns = -1
        for at_ns, corrupt_bit in releases:
            if corrupt_bit is not None:
                record.dropped["corrupt"] = record.dropped.get("corrupt", 0) + 1
                push(
                    heap,
                    (at_ns, next(order), _DELIVER, peer, (sender, _flipped(sign(body), corrupt_bit), None)),
                )
                continue
            if arrived_ns < 0 or at_ns < arrived_ns:
                arrived_ns = at_ns
            push(heap, (at_ns, next(order), _DELIVER, peer, (sender, body, parsed)))
        record.released_ns.append(arrived_ns)

    def until(self, end_ns: int) -> None:
        """Everything that happens up to end_ns (true time), in order."""
        heap, pop, push, order = self.heap, heapq.heappop, heapq.heappush, self.order
        scheduled, world, endpoints = self.scheduled, self.world, self.endpoints
        camera, controller, robot = self.camera, self.controller, self.robot
        to_local, to_true, routes, carry = self.to_local, self.to_true, self.routes, self._carry
        robot_local, camera_local, ctrl_local = to_local["robot"], to_local["camera"], to_local["controller"]
        events, keep_events, truth_rows = self.events, self.keep_events, self.truth_rows
        while heap:
            t, _, kind, name, payload = pop(heap)
            if t > end_ns:
                break
            endpoint = endpoints[name]
            if kind == _DELIVER:
                assert payload is not None
                source, datagram, parsed = payload
                endpoint.receive(datagram, source, to_local[name](t), parsed)
            elif scheduled[name] != t:
                continue  # superseded
            else:
                scheduled[name] = None
                if name == "robot":
                    if world.robot_timer(robot, t, robot_local(t)):
                        x, y, theta = world.pose
                        cmd_left, cmd_right = world.commanded
                        act_left, act_right = world.actual
                        truth_rows.extend((t, x, y, theta, cmd_left, cmd_right, act_left, act_right))
                elif name == "camera":
                    local = camera_local(t)
                    camera.handle_timer(local, world.pose_at(t) if camera.capture_due(local) else None)
                else:
                    controller.handle_timer(ctrl_local(t))
            # What the node did with the input: its datagrams onto their links, its events
            # kept, its next timer scheduled (its clock's deadline in true time). Inline: this
            # runs after every one of the run's inputs.
            outgoing = endpoint.bodies_to_send()
            if outgoing:
                node_routes = routes[name]
                for peer, body, parsed in outgoing:
                    carry(node_routes[peer], endpoint.codec.sign, name, peer, body, parsed, t)
            produced = endpoint.take_events()
            if produced and keep_events:
                events[name].extend(produced)
            local_due = endpoint.next_timer_ns()
            if local_due is None:
                scheduled[name] = None
            else:
                due = to_true[name](local_due)
                if scheduled[name] != due:
                    scheduled[name] = due
                    push(heap, (due, next(order), _TIMER, name, None))

    def result(self, wall_s: float) -> SimResult:
        for link, record in self.records.items():
            record.kind = [k.__name__ for k in self.kinds[link]]
        return SimResult(
            self.config, wall_s, _truth_table(self.truth_rows), self.events, self.records, self.clocks
        )


def _clock_maps(
    clocks: dict[str, ClockSpec],
) -> tuple[dict[str, Callable[[int], int]], dict[str, Callable[[int], int]]]:
    """Per node: true time → its clock, and its deadlines back (identity for an ideal clock)."""
    to_local: dict[str, Callable[[int], int]] = {
        n: _identity if _ideal(spec) else spec.local_ns for n, spec in clocks.items()
    }
    to_true: dict[str, Callable[[int], int]] = {
        n: _identity if _ideal(spec) else partial(_deadline_true_ns, spec) for n, spec in clocks.items()
    }
    return to_local, to_true


def _routes(
    models: dict[str, LinkModel], kinds: dict[str, list[type[Message]]], records: dict[str, LinkRecord]
) -> dict[str, dict[str, _Route]]:
    """Per sender, per receiver: the link's model, its datagrams' types and its record (nested by
    name: no pair to build and hash per datagram)."""
    routes: dict[str, dict[str, _Route]] = {n: {} for n in NODES}
    for (sender, receiver), link in LINK_OF.items():
        routes[sender][receiver] = (models[link].offer, kinds[link], records[link])
    return routes


# The truth's columns, one row per robot tick (t_ns becomes t_s in the result).
_TRUTH_COLUMNS: Final = (
    "t_ns",
    "x_mm",
    "y_mm",
    "theta_rad",
    "cmd_left_mm_s",
    "cmd_right_mm_s",
    "left_mm_s",
    "right_mm_s",
)


def _truth_table(rows: list[float]) -> dict[str, NDArray[np.float64]]:
    """The truth's columns from its rows' values, laid out one row after another."""
    array = np.asarray(rows, dtype=float).reshape(-1, len(_TRUTH_COLUMNS))
    truth = {col: array[:, i] for i, col in enumerate(_TRUTH_COLUMNS)}
    truth["t_s"] = truth.pop("t_ns") * 1e-9
    return truth
