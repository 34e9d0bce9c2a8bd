"""examples/robot_minimal.py, a robot written from PROTOCOL.md alone, against the controller and camera.

Real UDP on loopback, as `tests/services/test_realtime.py` runs the services: each process listens on
127.0.0.1:0 and prints its address. The controller's clock is set 5 s ahead of the host's, which the
minimal robot uses as it is, so its clock-sync replies must be right for the controller to place its
statuses in time. Its decoder is also checked against the wire test vectors, without a network.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.runs.reader import read_table

ROBOT = Path(__file__).parents[2] / "examples" / "robot_minimal.py"
CONTROLLER_S = 4.0
CONTROLLER_OFFSET_S = 5.0


def spawn(argv, out: Path, name: str) -> subprocess.Popen:
    """A process whose stdout is read line by line (the ready line first); stderr to a file."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("WIREMOTE_KEY", None)
    env.pop("WIREMOTE_KEY_FILE", None)
    return subprocess.Popen(
        [sys.executable, *argv],
        stdout=subprocess.PIPE,
        stderr=(out / f"{name}.stderr.log").open("w"),
        stdin=subprocess.DEVNULL,
        env=env,
        text=True,
    )


def ready(proc: subprocess.Popen) -> dict[str, str]:
    """The `key=HOST:PORT` pairs of a ready line."""
    line = proc.stdout.readline()
    assert "ready" in line, line
    return dict(word.split("=", 1) for word in line.split() if "=" in word)


def load_robot_module():
    """examples/robot_minimal.py as a module (it is a script, not part of a package)."""
    spec = importlib.util.spec_from_file_location("robot_minimal", ROBOT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_minimal_robot_checks_agree_with_the_vectors():
    # Its own decoder against tests/vectors: what a cut-5 robot receives is accepted, the rest refused
    # for the codec's reason. It keeps no estimate of the controller's clock, so the age check is not its.
    module = load_robot_module()
    vectors = json.loads((ROBOT.parents[1] / "tests" / "vectors" / "vectors.json").read_text())
    key = bytes.fromhex(vectors["key_hex"])
    args = module.argparse.Namespace(start="0,0,0")
    for v in vectors["valid"]:
        checked = module.Robot(key, args).check(bytes.fromhex(v["datagram_hex"]), v["sent_ns"])
        if v["receiver"] == "robot" and v["stream"] in ("wheel_command", "sync_request"):
            assert checked == (v["stream"], v["seq"], v["sent_ns"], list(v["fields"].values())), v["name"]
        else:
            assert checked == "malformed", v["name"]  # not for a cut-5 robot
    refused = {}
    to_robot = [v for v in vectors["rejected"] if v["receiver"] == "robot"]  # truth_ahead: the camera's
    assert len(to_robot) == len(vectors["rejected"]) - 1
    for v in to_robot:
        robot = module.Robot(key, args)
        for data in v.get("after_hex", ()):
            assert not isinstance(robot.check(bytes.fromhex(data), v["now_ns"]), str)
        refused[v["name"]] = robot.check(bytes.fromhex(v["datagram_hex"]), v["now_ns"])
    assert refused == {v["name"]: v["reason"] for v in to_robot if "receiver_clock" not in v} | {
        "stale_age": ("wheel_command", 12, 2_050_000_000, [250.5, 271.0])
    }


@pytest.mark.realtime
def test_minimal_robot_is_driven_by_the_controller(tmp_path):
    key_file = tmp_path / "wiremote.key"
    key_file.write_text("5c1e" * 16 + "\n")  # the bytes of the file, stripped: a 64-byte key
    common = ["--key-file", str(key_file), "--out", str(tmp_path), "--listen", "127.0.0.1:0"]
    start = ",".join(repr(v) for v in build.path(resolve()).start_pose())
    procs = []
    try:
        camera = spawn(["-m", "wiremote.cli", "camera", *common, "--truth", "127.0.0.1:0",
                        "--duration", "12"], tmp_path, "camera")  # fmt: skip
        procs.append(camera)
        at = ready(camera)
        robot = spawn([str(ROBOT), "--listen", "127.0.0.1:0", "--key-file", str(key_file), "--duration", "12",
                       "--truth", at["truth"], "--start", start], tmp_path, "robot")  # fmt: skip
        procs.append(robot)
        robot_at = ready(robot)["listen"]
        controller = spawn(["-m", "wiremote.cli", "controller", *common, "--camera", at["listen"],
                            "--robot", robot_at, "--duration", str(CONTROLLER_S),
                            "--set", f"clocks.controller.offset_s={CONTROLLER_OFFSET_S}"],
                           tmp_path, "controller")  # fmt: skip
        procs.append(controller)
        ready(controller)
        assert controller.wait(timeout=CONTROLLER_S + 5) == 0
        time.sleep(0.5)  # the controller has gone: the robot's watchdog stops the wheels 200 ms later
        robot.send_signal(signal.SIGTERM)
        counts = json.loads(robot.communicate(timeout=5)[0].strip().splitlines()[-1])
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    print(f"minimal robot: {counts}")
    ticks = CONTROLLER_S / 0.010
    assert counts["commands_received"] >= 0.5 * ticks  # the stage stream runs at 10 ms once observing
    # The controller asks until the stage stream's echoes stand in for its requests (PROTOCOL.md §6):
    # at least its first request, and 8 samples in all (below) as its fast phase needs.
    assert counts["sync_replies_sent"] >= 1
    assert counts["watchdog_stops"] >= 1
    assert counts["rejected"] == {"malformed": 0, "auth": 0, "replay": 0, "stale": 0}

    received = read_table(tmp_path / "controller.rx.csv").dicts()
    rx = [r for r in received if r["sender"] == "robot"]
    statuses = [r for r in rx if r["stream"] == "RobotStatus"]
    assert len(statuses) >= 0.5 * ticks
    assert sum(r["stream"] == "SyncReply" for r in rx) == counts["sync_replies_sent"]
    stats = json.loads((tmp_path / "controller.stats.json").read_text())
    assert all(n == 0 for n in stats["rejected"].values()), stats
    # The camera saw the robot through its truth channel and sent the controller what it saw.
    assert sum(r["stream"] == "Observation" for r in received) >= 30

    clock_rows = read_table(tmp_path / "controller.ClockSample.csv").dicts()
    samples = [(int(r["offset_ns"]), int(r["delay_ns"])) for r in clock_rows if r["peer"] == "robot"]
    assert len(samples) >= 8
    offset_ns = samples[-1][0]
    # robot − controller: the controller's clock is 5 s ahead of the host's monotonic clock the robot uses.
    assert abs(offset_ns + CONTROLLER_OFFSET_S * 1e9) < 2e6, offset_ns
    assert 0 <= min(d for _, d in samples) < 5e6
    # The robot's AppliedCommands, placed in the controller's clock, say when each command acted.
    stream_delays = read_table(tmp_path / "controller.StreamDelay.csv").column("delay_ns", int)
    delays_ms = [d * 1e-6 for d in stream_delays.tolist()]
    print(f"send→act delay: p50 {statistics.median(delays_ms):.2f} ms over {len(delays_ms)} commands")
    assert len(delays_ms) >= 0.3 * ticks
    assert 0.0 < statistics.median(delays_ms) < 20.0  # the next 10 ms tick, plus loopback
