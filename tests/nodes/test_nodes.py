"""The sans-IO nodes driven by hand: ordering, restarts of a peer, hostile fields."""

from wiremote.config.build import robot_node
from wiremote.config.schema import resolve
from wiremote.nodes import events as ev
from wiremote.nodes.messages import AppliedCommand, RobotStatus, WheelCommand


def robot(start_ns=0):
    return robot_node(resolve(overrides=["placement.architecture=controller"]), start_ns)


def applied_sources(node):
    return [e.source_seq for e in node.take_events() if type(e) is ev.CommandApplied]


def test_an_older_command_never_overrides_a_newer_one():
    r = robot()
    r.handle_message("controller", WheelCommand(5, 0, 100.0, 100.0), 1_000_000)
    r.handle_message("controller", WheelCommand(3, 0, 200.0, 200.0), 2_000_000)
    r.handle_timer(10_000_000)
    assert r.wheels == (100.0, 100.0)
    assert any(type(e) is ev.Rejected and e.reason == "outdated" for e in r.take_events())


def test_a_restarted_controller_is_obeyed_again():
    r = robot()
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
    from wiremote.config.build import controller_node

    c = controller_node(resolve(), 0)
    c.peer_clocks["robot"].add_sample(0, 10, 10, 20)
    bad = RobotStatus(0, 100, (AppliedCommand(-1, 50, 0.0, 0.0),), (1, 2, 3), (5,))
    c.handle_message("robot", bad, 1_000)  # must not raise
    assert c.history.starts  # the applied part was still taken
