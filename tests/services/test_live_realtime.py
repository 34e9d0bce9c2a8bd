"""The live view of a real-time run: a plain WebSocket client speaking the Foxglove WebSocket
protocol (the subprotocol foxglove-sdk's server accepts) sees every channel advertised with its
schema and receives pose messages while the run goes. 127.0.0.1 only, bounded in time."""

import asyncio
import json
import re
import struct
import subprocess
import sys

import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

from wiremote.runs.mcap_log import SCHEMAS  # noqa: E402

pytestmark = pytest.mark.realtime

SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK's server refuses a handshake without it
MESSAGE_DATA = 0x01  # binary opcode: u8 op, u32 subscription id, u64 log time (ns), payload


async def watch(port: int, want_poses: int) -> tuple[dict, list, list]:
    """(server info, advertised channels, pose messages) once `want_poses` poses have arrived."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info, channels, poses = None, {}, []
        while len(poses) < want_poses:
            frame = await asyncio.wait_for(ws.recv(), 20)
            if isinstance(frame, str):
                message = json.loads(frame)
                if message["op"] == "serverInfo":
                    info = message
                elif message["op"] == "advertise":
                    channels.update({c["id"]: c for c in message["channels"]})
                    # Subscribe to every channel, with subscription id = channel id.
                    subscriptions = [{"id": c, "channelId": c} for c in channels]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                continue
            op, subscription, log_time_ns = struct.unpack_from("<BIQ", frame)
            assert op == MESSAGE_DATA
            if channels[subscription]["topic"] == "/robot/pose":
                poses.append((log_time_ns, json.loads(frame[13:])))
        return info, list(channels.values()), poses


def test_a_client_sees_the_channels_and_live_poses(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "wiremote.cli", "run", "--duration", "6", "--set", "warmup_s=1",
         "--out", str(tmp_path / "run"), "--foxglove", "127.0.0.1:0", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stderr.readline().strip()
        found = re.fullmatch(r"wiremote run: Foxglove live view on ws://127\.0\.0\.1:(\d+)", line)
        assert found, line
        # 1.5 s of poses: the robot starts moving about 0.6 s after its first tick (the controller's
        # clock samples and first observation come first), and a client may connect before that.
        info, channels, poses = asyncio.run(watch(int(found.group(1)), want_poses=150))
        summary = json.loads(proc.communicate(timeout=60)[0])
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0 and summary["duration_s"] == 6.0
    assert info["name"] == "wiremote"
    by_topic = {c["topic"]: c for c in channels}
    assert set(by_topic) == {
        "/path", "/robot/pose", "/robot/status", "/robot/commands", "/observations", "/robot/watchdog",
        "/links/camera_controller/delay", "/links/controller_camera/delay",
        "/links/controller_robot/delay", "/links/robot_controller/delay",
    }  # fmt: skip
    pose = by_topic["/robot/pose"]
    assert (pose["encoding"], pose["schemaName"]) == ("json", "foxglove.PoseInFrame")
    assert pose["schemaEncoding"] == "jsonschema"
    assert json.loads(pose["schema"]) == SCHEMAS["foxglove.PoseInFrame"]
    times = [t for t, _ in poses]
    assert times == sorted(times) and times[-1] - times[0] > 1.0e9  # 150 ticks of 10 ms, as they happen
    assert {p["frame_id"] for _, p in poses} == {"world"}
    assert poses[-1][1]["pose"]["position"]["x"] != poses[0][1]["pose"]["position"]["x"]  # the robot moves
