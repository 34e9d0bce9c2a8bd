"""The simulator runs the real wire: every datagram is encoded, carried as bytes and checked by
the receiver's endpoint, so it refuses what the services refuse, for the same reason.

The figures are pinned exactly where they are counts (integers); they come from the seeded
simulator, which is deterministic on one machine and across machines for counts.
"""

from __future__ import annotations

import time

import pytest

import wiremote.sim.simulator as simulator
from tests.pins import pinned
from wiremote.analysis.summary import sim_summary
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.nodes import events as ev
from wiremote.nodes.messages import RobotStatus
from wiremote.topology import NODES
from wiremote.wire import codec as p
from wiremote.wire.endpoint import Endpoint


def _run(*overrides: str, duration_s: float = 6.0) -> dict:
    return sim_summary(
        simulator.simulate(resolve(overrides=[*overrides, "warmup_s=1"], duration_s=duration_s))
    )


class _RecordingModel:
    """A link model that records the size of every datagram offered to it."""

    def __init__(self, model, sizes: list[int]):
        self._model, self._sizes = model, sizes
        self.profile = model.profile

    def offer(self, now_ns: int, size_bytes: int):
        self._sizes.append(size_bytes)
        return self._model.offer(now_ns, size_bytes)


RATES = [
    "links.camera_controller=delay 133ms rate 10mbit",
    "links.controller_camera=rate 10mbit",
    "links.controller_robot=delay 3ms 1ms order fifo rate 200kbit",
    "links.robot_controller=rate 1mbit",
]


@pytest.mark.parametrize(
    "overrides",
    [
        ["placement.architecture=controller", *RATES],
        ["placement.architecture=robot", "sender.strategy=optimal", "sender.min_period_ms=2", *RATES],
        ["placement.architecture=2", "clocks.controller.offset_s=-20", "clocks.robot.offset_s=1000", *RATES],
    ],
)
def test_each_link_is_offered_the_length_of_the_services_datagram(monkeypatch, overrides):
    """The bytes a link carries are as long as a service's datagram of the same message: the
    services' epoch (the wall clock in ns) packs as long as the simulator's."""
    sizes: list[int] = []
    offered: list[tuple[str, object]] = []
    real_models = build.link_models
    monkeypatch.setattr(
        build,
        "link_models",
        lambda c, streams: {n: _RecordingModel(m, sizes) for n, m in real_models(c, streams).items()},
    )

    class RecordingEndpoint(Endpoint):
        def bodies_to_send(self):
            out = super().bodies_to_send()
            offered.extend((sender, message) for _, _, (sender, _, _, message) in out)
            return out

    monkeypatch.setattr(simulator, "Endpoint", RecordingEndpoint)
    simulator.simulate(resolve(overrides=[*overrides, "warmup_s=1"], duration_s=6))
    services = {n: p.Codec(n, b"k" * 32, time.time_ns()) for n in NODES}
    assert len(sizes) == len(offered) > 1000
    assert sizes == [len(services[sender].encode(message)) for sender, message in offered]
    statuses = [m for _, m in offered if isinstance(m, RobotStatus)]
    assert max(len(m.echo_seqs) for m in statuses) >= 1 and max(len(m.applied) for m in statuses) == 8


def test_on_a_600_ms_link_the_robot_refuses_the_stale_stage_messages_as_in_real_time():
    """The real nodes refuse every stage message older than its 500 ms lifespan (real time: progress
    0.006, 1846 stale in 20 s); the simulator, which used to skip the check (progress 0.64, none
    stale), does the same."""
    summary = _run('links.controller_robot="delay 600ms"', duration_s=20.0)
    # 1850 before sync requests waited their whole lifespan (52f4046): replies that came after
    # the 16 newest requests had moved on were "unexpected" (376), now they are clock samples.
    assert summary["rejected"]["stale"] == 1881
    assert summary["rejected"].get("unexpected", 0) == 0
    assert summary["progress"]["ratio"] == pinned(0.055571326245098814)
    ordinary = _run('links.controller_robot="delay 100ms"', duration_s=20.0)
    assert ordinary["rejected"]["stale"] == 0 and ordinary["progress"]["ratio"] > 0.9


def test_a_duplicated_datagram_is_refused_as_a_replay_and_a_corrupted_one_fails_its_mac():
    # The reverse link copies the profile: both directions duplicate and corrupt.
    summary = _run('links.controller_robot="delay 3ms duplicate 10% corrupt 5%"')
    corrupted = sum(link["dropped"].get("corrupt", 0) for link in summary["links"].values())
    # Each corrupted copy reaches its receiver and fails the MAC there, as in real time (it used
    # to vanish in the simulator); each duplicate copy is refused as a replay.
    assert summary["rejected"]["auth"] == corrupted == 71
    assert summary["rejected"]["replay"] == 100


def test_the_endpoint_counts_a_refusal_as_an_event_with_its_reason():
    config = resolve()
    robot = build.robot_node(config, 0)
    endpoint = Endpoint(robot, p.Codec("robot", simulator.SIM_KEY, 1))
    sender = p.Codec("controller", simulator.SIM_KEY, 1)
    command = p.WheelCommand(0, 5, 1.0, 1.0)
    assert endpoint.receive(sender.encode(command), ("192.0.2.1", 9), 15) == ("controller", command)
    assert endpoint.addresses["controller"] == ("192.0.2.1", 9)  # the stage stream binds
    message = p.SyncRequest(0, 10)
    datagram = sender.encode(message)
    assert endpoint.receive(datagram, ("192.0.2.7", 9), 20) == ("controller", message)
    assert endpoint.addresses["controller"] == ("192.0.2.1", 9)  # a sync request does not
    assert endpoint.receive(datagram, ("192.0.2.66", 9), 30) is None  # the same datagram again
    assert endpoint.addresses["controller"] == ("192.0.2.1", 9)  # a refused datagram moves nothing
    assert endpoint.receive(datagram[:-1] + bytes([datagram[-1] ^ 1]), None, 40) is None
    rejected = [e for e in endpoint.take_events() if type(e) is ev.Rejected]
    assert [(e.t_ns, e.reason) for e in rejected] == [(30, "replay"), (40, "auth")]
    assert rejected[0].detail.startswith("192.0.2.66:9 ")
    [(peer, data, (_, _, _, reply))] = endpoint.datagrams_to_send()
    assert peer == "controller" and type(reply) is p.SyncReply and data == endpoint.codec.encode(reply)


def test_a_datagram_replayed_to_another_nodes_port_moves_nothing():
    """Datagrams captured on their way from the controller to the robot, sent to the camera from
    elsewhere: a stage message is not carried to the camera (refused before anything else); a
    sync request is (the controller syncs with both, under one sequence, so it is new to the
    camera), but it does not move the camera's record of the controller: its reply, and every
    observation, still go to the controller."""
    config = resolve()
    camera = Endpoint(
        build.camera_node(config, 0, build.rngs(1)["camera"]), p.Codec("camera", simulator.SIM_KEY, 1)
    )
    camera.addresses["controller"] = ("192.0.2.1", 9)
    controller = p.Codec("controller", simulator.SIM_KEY, 1)
    stolen = [controller.encode(p.WheelCommand(3, 5, 1.0, 1.0)), controller.encode(p.SyncRequest(4, 10))]
    assert camera.receive(stolen[0], ("203.0.113.5", 666), 20) is None
    [refusal] = camera.take_events()
    assert (refusal.reason, refusal.detail) == (
        "malformed",
        "203.0.113.5:666 controller/wheel_command: not carried to camera",
    )
    assert camera.receive(stolen[1], ("203.0.113.5", 666), 30) is not None
    assert camera.addresses["controller"] == ("192.0.2.1", 9)
    [(peer, _, (_, _, _, reply))] = camera.datagrams_to_send()
    assert peer == "controller" and type(reply) is p.SyncReply


class _ParsingEndpoint(Endpoint):
    """An endpoint that parses every datagram itself, MAC included: what the simulator's
    shortcut for intact copies (`parsed`, the datagram travelling as its body, unsigned) must
    be indistinguishable from. Every node signs with the run's key (SIM_KEY), as does this
    node's codec: it signs such a body as its sender did."""

    def receive(self, datagram, addr, now_ns, parsed=None):
        if parsed is not None:
            datagram = self.codec.sign(datagram)
        return super().receive(datagram, addr, now_ns, None)


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ['links.controller_robot="delay 600ms"'],
        [
            'links.controller_robot="delay 3ms 2ms loss 5% duplicate 10% corrupt 5%"',
            "placement.architecture=2",
        ],
        ["placement.architecture=robot", "sender.strategy=optimal", "clocks.robot.offset_s=1000"],
    ],
)
def test_the_shortcut_for_intact_copies_changes_nothing(monkeypatch, overrides):
    """An intact copy is handed to its receiver with what it parses to (it was encoded from that
    message), sparing the MAC and msgpack; parsing every datagram instead gives the same run:
    every event of every node, the truth and every link's record."""
    config = resolve(overrides=[*overrides, "warmup_s=1"], duration_s=8.0)
    fast = simulator.simulate(config)
    monkeypatch.setattr(simulator, "Endpoint", _ParsingEndpoint)
    parsed = simulator.simulate(config)
    assert len(fast.events["robot"]) > 500
    assert fast.events == parsed.events
    assert fast.links == parsed.links
    assert all((fast.truth[k] == parsed.truth[k]).all() for k in fast.truth)


def test_a_peer_moves_on_its_newest_datagram_only_and_the_move_is_recorded():
    """A peer's address follows a fresh datagram of a stream it sends this node alone, and the
    move is a PeerMoved event; a reordered older one (accepted: inside the window) does not take
    it back, nor does a sync request (which the peer sends every node it syncs with)."""
    config = resolve()
    robot = Endpoint(build.robot_node(config, 0), p.Codec("robot", simulator.SIM_KEY, 1))
    controller = p.Codec("controller", simulator.SIM_KEY, 1)
    first, moved, late, sync = ("192.0.2.1", 9), ("192.0.2.2", 9), ("203.0.113.5", 666), ("203.0.113.6", 7)
    older = controller.encode(p.WheelCommand(1, 10, 1.0, 1.0))
    assert robot.receive(controller.encode(p.WheelCommand(0, 5, 1.0, 1.0)), first, 20) is not None
    assert robot.receive(controller.encode(p.WheelCommand(2, 15, 1.0, 1.0)), moved, 30) is not None
    assert robot.receive(older, late, 40) is not None  # seq 1, sent before seq 2: accepted, reordered
    assert robot.receive(controller.encode(p.SyncRequest(3, 35)), sync, 50) is not None
    assert robot.addresses["controller"] == moved
    assert [e for e in robot.take_events() if type(e) is ev.PeerMoved] == [
        ev.PeerMoved(30, "controller", "192.0.2.2:9", "192.0.2.1:9")
    ]
