"""A hostile client of the live view cannot flood stderr: foxglove-sdk logs each bad message of a
client (7,317 lines in 12 s of `wiremote run` once), and the live view lets the first few through,
then one in a thousand, each numbered, and says the total when it stops."""

import subprocess
import sys

import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

pytestmark = pytest.mark.realtime

CLIENTS = 60
BAD_MESSAGES = 4  # per client, each one the SDK logs

# A live view and CLIENTS clients each sending BAD_MESSAGES bad messages, in a process of its own
# (its stderr as `wiremote run`'s: no logging configured, so the last-resort handler prints).
SCRIPT = f"""
import asyncio, json
import websockets
from netem.proxy import Address
from wiremote.config.resolution import resolve
from wiremote.services.live import LiveView

view = LiveView(resolve(None, []), Address("127.0.0.1", 0))

async def hostile():
    url = f"ws://127.0.0.1:{{view.port}}"
    for _ in range({CLIENTS}):
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            await ws.send("not json")
            await ws.send(b"\\x07garbage")
            await ws.send(json.dumps({{"op": "subscribe", "subscriptions": [{{"id": 1, "channelId": 999}}]}}))
            await ws.send(json.dumps({{"op": "bogus"}}))
            await asyncio.sleep(0.02)

asyncio.run(hostile())
import time
deadline = time.monotonic() + 10
while view.client_log.count < {CLIENTS * BAD_MESSAGES} and time.monotonic() < deadline:
    time.sleep(0.05)
view.close()
print(view.client_log.count)
"""


def test_a_hostile_clients_log_is_rate_limited_and_counted():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    total = CLIENTS * BAD_MESSAGES
    assert int(done.stdout.strip()) == total
    lines = done.stderr.strip().splitlines()
    # Unlimited, each bad message was a line: 240 here. Now the first 5 and the total.
    assert len(lines) == 6, done.stderr
    assert all("live view (foxglove-sdk) (#" in line for line in lines[:5])
    assert f"foxglove-sdk logged {total} messages in all" in lines[-1]
    assert "Traceback" not in done.stderr
