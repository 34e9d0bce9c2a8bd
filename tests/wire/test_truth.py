"""The truth stream: authenticated, carried only on its own port, and bounded ahead of the sender's clock."""

from __future__ import annotations

import pytest

from wiremote.nodes.messages import WheelCommand
from wiremote.wire import codec as p

KEY = b"k" * 32
MS = 1_000_000


def truth(seq: int, sent_ns: int) -> p.TruthPose:
    return p.TruthPose(seq, sent_ns, 1.0, 2.0, 0.5, 100.0, 110.0)


def test_truth_only_on_the_truth_port_and_nothing_else_there():
    robot, controller = p.Codec("robot", KEY, 7), p.Codec("controller", KEY, 8)
    camera = p.Codec("camera", KEY, 9)
    with pytest.raises(p.ProtocolError) as caught:
        camera.decode(robot.encode(truth(0, 5)), 0, p.NETWORK_STREAMS)
    assert caught.value.reason == "malformed"
    with pytest.raises(p.ProtocolError) as caught:
        camera.decode(controller.encode(WheelCommand(0, 5, 1.0, 1.0)), 0, {"truth"})
    assert caught.value.reason == "malformed"
    assert camera.rejected["malformed"] == 2 and camera.accepted == 0
    # Refused for its stream, it moved no window: the same datagram is accepted where it belongs.
    assert camera.decode(robot.encode(truth(0, 5)), 0, {"truth"})[1] == truth(0, 5)


def test_a_forged_truth_is_refused_by_the_mac():
    camera = p.Codec("camera", KEY, 9)
    forged = p.Codec("robot", b"x" * 32, 7).encode(truth(0, 2**62))
    with pytest.raises(p.ProtocolError) as caught:
        camera.decode(forged, 0, {"truth"})
    assert caught.value.reason == "auth"


def test_lead_bound_refuses_a_future_timestamp_and_follows_the_least_delayed_arrival():
    robot, camera = p.Codec("robot", KEY, 7), p.Codec("camera", KEY, 9)
    offset = 5_000 * MS  # the robot host's clock reads 5 s ahead of the camera's: any offset works
    now = 1_000 * MS
    camera.decode(robot.encode(truth(0, now + offset)), now)
    # Delayed arrivals (sent_ns − now below the reference) are fine; so is a lead just at the bound.
    camera.decode(robot.encode(truth(1, now + 10 * MS + offset)), now + 60 * MS)
    camera.decode(robot.encode(truth(2, now + 80 * MS + offset + p.LEAD_NS["truth"])), now + 80 * MS)
    # The reference rose with that one; a lead of more than the bound above it is refused (the bound
    # has widened by half the 10 ms since: 5 ms).
    ahead = robot.encode(truth(3, now + 90 * MS + offset + 2 * p.LEAD_NS["truth"] + 5 * MS + 1))
    with pytest.raises(p.ProtocolError) as caught:
        camera.decode(ahead, now + 90 * MS)
    assert caught.value.reason == "stale" and "ahead" in caught.value.detail
    with pytest.raises(p.ProtocolError):
        camera.decode(robot.encode(truth(4, 2**62)), now + 95 * MS)
    # The refused ones moved nothing: the next real datagram is accepted and newest.
    camera.decode(robot.encode(truth(5, now + 100 * MS + offset)), now + 100 * MS)
    assert camera.rejected["stale"] == 2 and camera.accepted == 4


def test_a_restarted_robot_may_start_its_truth_anywhere():
    camera = p.Codec("camera", KEY, 9)
    camera.decode(p.Codec("robot", KEY, 7).encode(truth(0, 10**12)), 0)
    # A new epoch, once the old one is silent: a fresh state, no reference yet (a restarted
    # host may run another clock).
    camera.decode(p.Codec("robot", KEY, 8).encode(truth(0, 10)), p.EPOCH_SILENCE_NS)
    assert camera.accepted == 2


def test_a_reference_from_a_delayed_first_arrival_repairs_itself():
    robot, camera = p.Codec("robot", KEY, 7), p.Codec("camera", KEY, 9)
    backlog = 300 * MS  # the first datagram waited in the socket's buffer while the camera started
    camera.decode(robot.encode(truth(0, 0)), backlog)
    # On-time datagrams now lead the reference by the backlog: refused while the bound is narrower...
    refused = 0
    for seq in range(1, 400):
        sent = seq * 10 * MS
        try:
            camera.decode(robot.encode(truth(seq, sent)), sent)
        except p.ProtocolError as e:
            assert e.reason == "stale"
            refused += 1
        else:
            break
    # ...which widens by half the time since the last acceptance (at 300 ms): it covers the
    # 300 ms error once (300 − 100) ms × 2 = 400 ms have passed, at 700 ms.
    assert refused == 69 and seq == 70
    for seq in range(71, 80):  # and then the reference is the on-time one
        camera.decode(robot.encode(truth(seq, seq * 10 * MS)), seq * 10 * MS)
    with pytest.raises(p.ProtocolError):
        camera.decode(robot.encode(truth(80, 800 * MS + 2 * p.LEAD_NS["truth"])), 800 * MS)


def test_a_truth_datagram_under_another_epoch_cannot_displace_the_live_robot():
    """One truth datagram under the highest epoch, from a key holder, while the robot sends
    every tick: refused, and the robot's own go on being accepted (before: all refused)."""
    robot, bogus = p.Codec("robot", KEY, 7), p.Codec("robot", KEY, p.INT64_MAX)
    camera = p.Codec("camera", KEY, 9)
    for seq in range(60):
        now = seq * 10 * MS
        if seq == 20:
            with pytest.raises(p.ProtocolError) as caught:
                camera.decode(bogus.encode(truth(0, now)), now)
            assert caught.value.reason == "replay"
        camera.decode(robot.encode(truth(seq, now)), now)
    assert camera.accepted == 60 and camera.rejected["replay"] == 1
