"""A service shell driven without a socket or a clock: a fake socket records what it sends, a fake
clock says when it is. What the shell does with a datagram (the endpoint's checks, the peer's
address, the counts and the rate-limited Rejected log) is then deterministic."""

from __future__ import annotations

import csv

from netem.proxy import Address
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.runs import layout
from wiremote.services.base import REJECT_LOG_PER_S, DatagramReceiver, RunLogs
from wiremote.services.camera import CameraService
from wiremote.services.controller import ControllerService
from wiremote.services.robot import RobotService
from wiremote.wire import codec as p

KEY = b"k" * 32
ROBOT_AT = ("198.18.0.2", 9000)


class _Socket:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, tuple[str, int]]] = []

    def sendto(self, data: bytes, addr: tuple[str, int]) -> int:
        self.sent.append((data, addr))
        return len(data)


class _Clock:
    """A node's clock `offset_ns` ahead of the world's (true) time, which the test sets."""

    def __init__(self, now_ns: int, offset_ns: int = 0) -> None:
        self.now = now_ns  # the node's clock
        self.offset_ns = offset_ns

    def now_ns(self) -> int:
        return self.now

    def true_ns(self) -> int:
        return self.now - self.offset_ns

    def local_of(self, true_ns: int) -> int:
        return true_ns + self.offset_ns


def _controller(tmp_path) -> tuple[ControllerService, _Socket, _Clock]:
    config = resolve()
    clock = _Clock(1_000_000_000)
    node = build.controller_node(config, clock.now_ns())
    peers = {"camera": None, "robot": Address(*ROBOT_AT)}
    logs = RunLogs(tmp_path, "controller")
    service = ControllerService(
        node, config, p.Codec("controller", KEY, 5), clock, Address("127.0.0.1", 0), peers, logs
    )
    service.sock = _Socket()
    return service, service.sock, clock


def test_an_accepted_datagram_is_answered_at_its_source_and_logged(tmp_path):
    service, sock, clock = _controller(tmp_path)
    robot = p.Codec("robot", KEY, 7)
    clock.now = 1_000_000_400
    service.on_datagram(robot.encode(p.RobotStatus(0, 30, (), (), ())), ("198.18.0.9", 4000))
    clock.now = 1_000_000_500
    service.on_datagram(robot.encode(p.SyncRequest(0, 40)), ("198.18.0.10", 4000))
    [(data, addr)] = sock.sent
    # The source of the latest datagram of the robot's own stream (its status), not ROBOT_AT;
    # a sync request does not move it.
    assert addr == ("198.18.0.9", 4000)
    reply = p.Codec("robot", KEY, 7).decode(data, 0)[1]
    assert type(reply) is p.SyncReply and (reply.request_seq, reply.request_received_ns) == (0, 1_000_000_500)
    assert service.codec.accepted == 2 and service.counts["sent"] == 1
    service.logs.flush()
    with open(tmp_path / f"controller.{layout.RX}.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["t_ns"], r["sender"], r["stream"]) for r in rows] == [
        ("1000000400", "robot", "RobotStatus"),
        ("1000000500", "robot", "SyncRequest"),
    ]


def test_refused_datagrams_are_counted_and_logged_at_most_so_many_a_second(tmp_path):
    service, sock, clock = _controller(tmp_path)
    robot = p.Codec("robot", KEY, 7)
    datagram = robot.encode(p.RobotStatus(0, 40, (), (), ()))
    service.on_datagram(datagram, ("198.18.0.9", 4000))
    floods = 3 * REJECT_LOG_PER_S
    for i in range(floods):
        clock.now += 1_000
        service.on_datagram(datagram, ("198.18.0.66", 4000 + i))  # the same datagram: a replay
    assert all(addr == ("198.18.0.9", 4000) for _, addr in sock.sent)  # a replay moves nothing
    assert service.addresses["robot"] == ("198.18.0.9", 4000)
    assert service.counts["rejected_replay"] == service.codec.rejected["replay"] == floods
    logged = service.counts["rejected_replay"] - service.rejected_unlogged["replay"]
    assert logged == REJECT_LOG_PER_S  # the flood came within one second of the node's clock
    service.logs.flush()
    with open(tmp_path / "controller.Rejected.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == logged and {r["reason"] for r in rows} == {"replay"}
    assert rows[0]["detail"] == "198.18.0.66:4000 robot/status seq 0"  # where from, what


def test_a_stage_message_from_an_unknown_key_is_refused_before_the_node_sees_it(tmp_path):
    service, sock, _ = _controller(tmp_path)
    forged = p.Codec("robot", b"x" * 32, 7).encode(p.SyncRequest(0, 40))
    service.on_datagram(forged, ("198.18.0.9", 4000))
    assert sock.sent == [] and service.counts["rejected_auth"] == 1
    assert service.addresses["robot"] == ROBOT_AT and service.codec.accepted == 0


CONTROLLER_AT = ("198.18.0.1", 9001)
CAMERA_TRUTH_AT = ("198.18.0.3", 9102)


def _robot(tmp_path) -> tuple[RobotService, _Socket, _Socket, _Clock]:
    config = resolve()
    clock = _Clock(5_000_000_000, offset_ns=2_000_000_000)  # the robot's clock 2 s ahead of the world's
    node = build.robot_node(config, clock.now_ns())
    world = build.world(config, build.rngs(config["seed"])["world"], start_ns=clock.true_ns())
    service = RobotService(
        node,
        config,
        p.Codec("robot", KEY, 9),
        clock,
        Address("127.0.0.1", 0),
        {"controller": Address(*CONTROLLER_AT)},
        RunLogs(tmp_path, "robot"),
        world=world,
        truth=Address(*CAMERA_TRUTH_AT),
        spin_ns=0,
    )
    service.sock, service.truth_sock = _Socket(), _Socket()
    return service, service.sock, service.truth_sock, clock


def _tick(service: RobotService, clock: _Clock) -> None:
    """The tick thread's work at the node's next deadline, on the fake clock."""
    clock.now = service.node.next_timer_ns()
    with service.lock:
        service._tick()


def test_the_robot_shell_ticks_the_world_on_its_clock_and_publishes_status_and_truth(tmp_path):
    service, sock, truth_sock, clock = _robot(tmp_path)
    controller = p.Codec("controller", KEY, 3)
    _tick(service, clock)
    command = p.WheelCommand(0, 1_000, 120.0, 80.0)
    clock.now += 1_000_000
    service.on_datagram(controller.encode(command), CONTROLLER_AT)
    for _ in range(5):
        _tick(service, clock)
    assert service.world.commanded == (120.0, 80.0)  # in force from the first tick after it came
    for _ in range(45):  # 0.45 s without input: the 200 ms command watchdog stops the wheels
        _tick(service, clock)
    assert service.world.commanded == (0.0, 0.0)
    ticks = 50
    camera = p.Codec("camera", KEY, 1)
    truths = [camera.decode(data, clock.now, {"robot": {"truth"}})[1] for data, _ in truth_sock.sent]
    assert all(addr == CAMERA_TRUTH_AT for _, addr in truth_sock.sent) and len(truths) == ticks + 1
    # Stamped with the world's time, which the fake clock put 2 s behind the robot's.
    assert truths[-1].sent_ns == clock.true_ns()
    assert (truths[-1].x_mm, truths[-1].y_mm, truths[-1].theta_rad) == tuple(service.world.pose)
    statuses = [p.Codec("controller", KEY, 3).decode(data, 0)[1] for data, addr in sock.sent]
    assert {type(m) for m in statuses} >= {p.RobotStatus}
    assert [(a.source_seq, a.left_mm_s) for a in statuses[-1].applied][-2:] == [(0, 120.0), (-1, 0.0)]
    service.logs.flush()
    with open(tmp_path / "robot.Watchdog.csv") as f:
        assert [row["stopped"] for row in csv.DictReader(f)] == ["0", "1"]  # acting, then stopped


def test_the_camera_shell_extrapolates_the_truth_it_was_told_and_refuses_a_forged_one(tmp_path):
    config = resolve()
    clock = _Clock(7_000_000_000)
    node = build.camera_node(config, clock.now_ns(), build.rngs(config["seed"])["camera"])
    service = CameraService(
        node,
        config,
        p.Codec("camera", KEY, 2),
        clock,
        Address("127.0.0.1", 0),
        {"controller": Address(*CONTROLLER_AT)},
        RunLogs(tmp_path, "camera"),
        truth_listen=Address("127.0.0.1", 0),
        wheel_base_mm=config["robot.wheel_base_mm"],
    )
    service.sock = _Socket()
    robot = p.Codec("robot", KEY, 9)
    forged = p.Codec("robot", b"x" * 32, 9).encode(p.TruthPose(0, clock.true_ns(), 0.0, 0.0, 0.0, 0.0, 0.0))
    service.on_truth(forged, ("198.18.0.2", 5000))
    assert service.pose_now(clock.true_ns()) is None and service.counts["rejected_auth"] == 1
    service.on_truth(robot.encode(p.TruthPose(1, clock.true_ns(), 100.0, 50.0, 0.0, 200.0, 200.0)), None)
    clock.now = node.next_timer_ns() + 100_000_000  # a capture 0.1 s after the truth: 20 mm further on
    with service.lock:
        service.on_timer(clock.now)
        service.drain(clock.now)
    [(data, addr)] = service.sock.sent
    observation = p.Codec("controller", KEY, 3).decode(data, 0)[1]
    assert addr == CONTROLLER_AT and type(observation) is p.Observation
    noise_mm = 5 * config["camera.position_noise_mm"]
    assert abs(observation.x_mm - 120.0) < noise_mm and abs(observation.y_mm - 50.0) < noise_mm


def test_an_exception_on_the_tick_thread_stops_the_robot_service_loudly(tmp_path):
    """Before, the tick thread died and the process stayed up without ticks, watchdog or truth
    (and `run` exited 0); now the service fails: exit status 1 and the reason on stderr."""
    service, _, _, clock = _robot(tmp_path)
    clock.true_deadline_ns = lambda local_ns: local_ns - clock.offset_ns
    service._wait.sleep_until = lambda deadline_ns: True  # no real sleeping or spinning
    service._wait.spin_until = lambda deadline_ns: None

    def broken(now_ns, *args):
        raise IndexError("list index out of range")

    service.node.handle_timer = broken
    service._tick_loop()  # returns: the thread ends
    assert service.exit_status == 1
    assert service.counts["internal_error"] == 1
    assert service._stop.is_set()


def _broken(*args):
    raise KeyError("a bug of the node")


def test_an_exception_in_the_node_on_a_datagram_stops_the_service_loudly(tmp_path):
    """Before, it was counted and the service went on with a node in a half-changed state."""
    service, _, clock = _controller(tmp_path)
    service.node.handle_message = _broken
    clock.now = 1_000_000_400
    receiver = DatagramReceiver(service, service.on_datagram)
    receiver.datagram_received(p.Codec("robot", KEY, 7).encode(p.RobotStatus(0, 30, (), (), ())), ROBOT_AT)
    assert service.exit_status == 1 and service._stop.is_set()
    assert service.counts["internal_error"] == 1
    # What a peer sends wrongly is refused by the checks, counted, and stops nothing.
    healthy, _, _ = _controller(tmp_path / "healthy")
    DatagramReceiver(healthy, healthy.on_datagram).datagram_received(b"\x00" * 40, ROBOT_AT)
    assert healthy.exit_status == 0 and healthy.codec.rejected["auth"] == 1


def test_an_exception_in_the_nodes_timer_stops_the_service_loudly(tmp_path):
    service, _, clock = _controller(tmp_path)
    clock.true_deadline_ns = lambda local_ns: 0  # long due: no waiting
    service.node.handle_timer = _broken
    service._fire(clock.now)
    assert service.exit_status == 1 and service._stop.is_set()
    assert service.counts["internal_error"] == 1
