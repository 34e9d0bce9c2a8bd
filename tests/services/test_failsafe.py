"""Hardened services: the truth channel cannot be forged, a failed run says so, bounded inputs, caps.

The real-time tests run whole systems on 127.0.0.1 only; their floods are bounded in count and time.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wiremote.config.resolution import resolve
from wiremote.runs import layout
from wiremote.runs.lock import DirectoryRefused, lock_run_directory
from wiremote.runs.reader import read_table
from wiremote.services.base import REJECT_LOG_PER_S, lock_directory
from wiremote.services.run import RUN_LOCK, System, realtime_summary
from wiremote.wire import codec as p

ROOT = Path(__file__).resolve().parents[2]
STEADY = ["slip.world_sd_mm_s=[0.0, 0.0]"]  # as test_realtime: the comparison measures the attack
FORGED = struct.pack("<4sq5d", b"WRT1", 2**62, 0, 0, 0, 0, 0)  # the old unauthenticated truth datagram


def wiremote(*argv, timeout=60, env=None) -> subprocess.CompletedProcess:
    """`python -m wiremote.cli ARGV`, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "wiremote.cli", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env or dict(os.environ, PYTHONPATH=str(ROOT)),
        cwd=ROOT,
    )


# --- bounded numbers, locks: no real time -------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["camera", "--epoch", "99999999999999999999999"],
        ["controller", "--epoch", str(2**63)],
        ["robot", "--epoch", "-1"],
        ["robot", "--spin-us", "10000000000"],
        ["camera", "--epoch", "1e5"],
    ],
)
def test_service_numbers_beyond_the_wire_are_one_line_and_exit_2(argv):
    done = wiremote(*argv, "--insecure")
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert argv[1] in done.stderr


def test_the_largest_epoch_parses():
    from wiremote.cli.main import build_parser

    args = build_parser().parse_args(["camera", "--epoch", str(2**63 - 1)])
    assert args.epoch == 2**63 - 1


def claim_directory(directory, force: bool, command: str):
    """`run`'s claim of its directory: (lock fd, None), or (None, its one-line refusal)."""
    try:
        return lock_run_directory(directory, command, fresh=True, force=force).fd, None
    except DirectoryRefused as e:
        return None, e.line


def test_a_directory_in_use_or_holding_a_run_is_refused_and_force_replaces(tmp_path):
    out = tmp_path / "run"
    fd, refusal = claim_directory(out, False, "run")
    assert refusal is None and (out / RUN_LOCK).exists()
    try:
        again, refusal = claim_directory(out, True, "run")  # in use: --force does not help
        assert again is None and "in use by another run" in refusal
    finally:
        os.close(fd)
    (out / layout.RUN_FACTS).write_text("{}")
    (out / "robot.Tick.csv").write_text("t_ns\n")
    (out / layout.INCARNATIONS / "camera.1").mkdir(parents=True)
    fd, refusal = claim_directory(out, False, "run")
    assert fd is None and "--force" in refusal
    fd, refusal = claim_directory(out, True, "run")
    assert refusal is None
    os.close(fd)
    assert sorted(p.name for p in out.iterdir()) == [RUN_LOCK]  # the earlier run's files are gone


def test_run_refuses_a_finished_run_directory_without_force(tmp_path):
    (tmp_path / layout.RUN_FACTS).write_text("{}")
    done = wiremote("run", "--out", str(tmp_path), "--duration", "5")
    assert done.returncode == 2 and "--force" in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_a_service_refuses_a_directory_another_process_of_its_node_holds(tmp_path):
    fd = lock_directory(tmp_path, "camera")
    try:
        done = wiremote("camera", "--insecure", "--out", str(tmp_path), "--duration", "5")
    finally:
        os.close(fd)
    assert done.returncode == 1 and "in use" in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


# --- the truth channel under attack ---------------------------------------------------------------


def _run_with(tmp_path: Path, name: str, attack=None, duration_s: float = 8.0) -> tuple[dict, System]:
    """A whole run on loopback; `attack(system, stop_event)` runs in a thread from the start."""
    config = resolve(overrides=STEADY, duration_s=duration_s)
    system = System(config, tmp_path / name)
    stop = threading.Event()
    with system:
        thread = threading.Thread(target=attack, args=(system, stop)) if attack else None
        if thread:
            thread.start()
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            time.sleep(0.05)
        system.end_ns = time.monotonic_ns()
        stop.set()
        if thread:
            thread.join(30)
    return realtime_summary(config, system.out, system.go_ns, system.end_ns, duration_s), system


def _sock():
    import socket

    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


def forge_once(system: System, stop: threading.Event) -> None:
    """The old forged datagram, and one correctly signed with a huge timestamp under epoch 0."""
    time.sleep(1.0)  # the run is under way: the camera has the real truth
    target = ("127.0.0.1", system.ports["truth"])
    signed = p.Codec("robot", system.key.encode(), epoch=0).encode(p.TruthPose(0, 2**62, *[0.0] * 5))
    with _sock() as sock:
        sock.sendto(FORGED, target)
        sock.sendto(signed, target)


FLOOD_COUNT = 20_000


def flood_flipped(system: System, stop: threading.Event) -> None:
    """FLOOD_COUNT bit-flipped copies of authentic-looking truth datagrams, ~5,000 a second."""
    time.sleep(1.0)
    target = ("127.0.0.1", system.ports["truth"])
    codec = p.Codec("robot", system.key.encode(), epoch=time.time_ns())
    with _sock() as sock:
        for i in range(FLOOD_COUNT):
            if stop.is_set():
                return
            data = bytearray(codec.encode(p.TruthPose(i, time.monotonic_ns() + 2**40, 1e3, -1e3, 3.0, 0, 0)))
            bit = i * 7919 % (len(data) * 8)
            data[bit // 8] ^= 1 << (bit % 8)
            sock.sendto(bytes(data), target)
            if i % 50 == 49:
                time.sleep(0.01)


@pytest.mark.realtime
def test_forged_and_flooded_truth_leave_the_deviation_as_clean(tmp_path):
    clean, _ = _run_with(tmp_path, "clean")
    forged, _ = _run_with(tmp_path, "forged", forge_once)
    flooded, flood_system = _run_with(tmp_path, "flooded", flood_flipped)
    ref = clean["deviation_mm"]["rms"]
    for label, summary in (("clean", clean), ("forged", forged), ("flooded", flooded)):
        d = summary["deviation_mm"]
        print(f"{label:8} rms {d['rms']:.2f} mm, max {d['max']:.2f} mm, rejected {summary['rejected']}")
    assert clean["rejected"]["auth"] == clean["rejected"]["replay"] == 0
    bound = 1.5 * ref + 2.0
    assert forged["deviation_mm"]["rms"] <= bound and flooded["deviation_mm"]["rms"] <= bound
    assert forged["deviation_mm"]["max"] <= 1.5 * clean["deviation_mm"]["max"] + 2.0
    # The old 52-byte datagram fails the MAC; the signed one under a lower epoch is a replay.
    assert forged["rejected"]["auth"] == 1 and forged["rejected"]["replay"] == 1
    stats = json.loads((flood_system.out / layout.stats_file("camera")).read_text())
    # Every flipped datagram that reached the camera is refused by its MAC (the kernel may drop a few).
    assert stats["rejected"]["auth"] >= 0.95 * FLOOD_COUNT
    assert flooded["rejected"]["auth"] == stats["rejected"]["auth"]  # --json has the true count
    rows = read_table(flood_system.out / "camera.Rejected.csv").dicts()
    assert len(rows) <= REJECT_LOG_PER_S * 12  # the log is rate-limited; the counts are not
    logged_auth = sum(1 for r in rows if r["reason"] == "auth")
    assert stats["rejected_unlogged"]["auth"] == stats["rejected"]["auth"] - logged_auth


# --- failures that must not look like success ------------------------------------------------------


def _start_run(out: Path, duration_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "wiremote.cli",
            "run",
            "--out",
            str(out),
            "--duration",
            str(duration_s),
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        cwd=ROOT,
    )


def _wait_started(out: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            facts = json.loads((out / layout.RUN_FACTS).read_text())
            if "pids" in facts:
                return facts
        except (OSError, ValueError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("the run did not start")


@pytest.mark.realtime
def test_a_killed_robot_fails_the_run_with_its_signal_and_measured_duration(tmp_path):
    out = tmp_path / "run"
    proc = _start_run(out, 30.0)
    try:
        facts = _wait_started(out, proc)
        time.sleep(2.0)
        os.kill(facts["pids"]["robot"], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    print(stderr.strip())
    assert proc.returncode == 1
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "robot killed by SIGKILL" in lines[0] and "Traceback" not in stderr
    result = json.loads((out / layout.RESULT).read_text())
    assert json.loads(stdout) == result
    failure = result["failure"]
    assert failure["node"] == "robot" and failure["signal"] == "SIGKILL" and failure["status"] is None
    assert 1.5 < failure["at_s"] < 10.0
    assert 1.5 < result["measured_s"] < 10.0 and result["duration_s"] == 30.0


@pytest.mark.realtime
def test_a_full_disk_stops_the_run_with_one_line_and_no_torn_lines(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    mnt = tmp_path / "small"
    mnt.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mnt)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}")
    try:
        out = mnt / "run"
        proc = _start_run(out, 40.0)
        try:
            stdout, stderr = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        print(stderr.strip())
        assert proc.returncode == 1
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in stderr
        assert "No space left on device" in lines[0] and "result.json" not in lines[0]
        for path in sorted(out.rglob("*.csv")):
            text = path.read_text()
            assert text.endswith("\n"), f"{path.name}: a torn last line"
            rows = text.splitlines()
            if not path.name.endswith(".Rejected.csv"):  # the only table with quoted commas
                assert {r.count(",") for r in rows} == {rows[0].count(",")}, path.name
        for path in sorted(out.glob("*.stderr.log")):
            assert "Traceback" not in path.read_text(), path.name
        # The space set aside at start holds the result: the failure, the measured duration.
        result = json.loads((out / layout.RESULT).read_text())
        assert result["failure"]["status"] == 1 and "No space left on device" in result["failure"]["stderr"]
        assert 0 < result["measured_s"] < 40.0
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.mark.realtime
def test_an_unplanned_death_fails_the_soak_but_a_scheduled_kill_does_not(tmp_path):
    schedule = tmp_path / "schedule.toml"
    schedule.write_text(
        '[[fault]]\nname = "controller crash"\nkind = "kill"\nnode = "controller"\nat_s = 2\nfor_s = 1\n'
    )
    out = tmp_path / "soak"
    proc = subprocess.Popen(
        [sys.executable, "-m", "wiremote.cli", "soak", "--duration", "30", "--schedule", str(schedule),
         "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)),
        cwd=ROOT,
    )  # fmt: skip
    try:
        facts = _wait_started(out, proc)
        time.sleep(6.0)  # past the scheduled kill and restart
        os.kill(facts["pids"]["robot"], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    print(stderr.strip())
    assert proc.returncode == 1 and "Traceback" not in stderr
    lines = [line for line in stderr.strip().splitlines() if line.startswith("wiremote soak")]
    assert len(lines) == 1 and "robot killed by SIGKILL" in lines[0]
    report = json.loads(stdout)
    assert report["failure"]["node"] == "robot" and report["failure"]["signal"] == "SIGKILL"
    assert report["unexpected_exits"] == ["robot"] and not report["all_recovered"]
    result = json.loads((out / layout.RESULT).read_text())
    assert result["failure"]["node"] == "robot" and 4.0 < result["measured_s"] < 20.0
