#!/usr/bin/env python3
"""A minimal robot for wiremote's wire protocol, written from PROTOCOL.md alone (stdlib and msgpack).

Cut 5 (architecture `controller`): verifies and applies WheelCommands, answers SyncRequests,
integrates DESIGN.md §1's kinematics every tick, sends a RobotStatus with its command changes and
echoes every tick, stops the wheels after --watchdog-ms without a fresh command, and publishes its pose
to the camera's truth port (simulation only). At exit it prints its counters as one JSON line.

    python examples/robot_minimal.py --listen 0.0.0.0:9003 --key-file wiremote.key --duration 60
"""

import argparse
import contextlib
import hashlib
import hmac
import json
import math
import signal
import socket
import struct
import sys
import time
from collections import deque

import msgpack

VERSION, MAC_BYTES, MAX_DATAGRAM_BYTES, WINDOW = 1, 32, 1400, 64
LIFESPAN_NS = {"wheel_command": 500_000_000, "sync_request": 2_000_000_000}
TRUTH = struct.Struct("<4sq5d")  # b"WRT1", t_ns, x_mm, y_mm, theta_rad, left_mm_s, right_mm_s
INT64 = (-(1 << 63), (1 << 63) - 1)
REASONS = ("malformed", "auth", "replay", "stale")
PAYLOAD_LEN = {"wheel_command": 2, "sync_request": 0}  # the only streams a controller sends a cut-5 robot


def send(sock, data, address):
    """One datagram; a full buffer or an unreachable peer loses it, as the network may."""
    with contextlib.suppress(OSError):
        sock.sendto(data, address)


def host_port(text):
    """'HOST:PORT' as a (host, port) pair."""
    host, _, port = text.rpartition(":")
    return host or "0.0.0.0", int(port)


class Robot:
    """The protocol's robot end: the checks of PROTOCOL.md, the wheels, the pose."""

    def __init__(self, key, args):
        self.key, self.epoch, self.args = key, time.time_ns(), args
        self.pose = tuple(float(v) for v in args.start.split(","))
        if len(self.pose) != 3:
            raise ValueError(f"--start {args.start}: expected X,Y,THETA")
        self.wheels, self.command, self.last_command_ns = (0.0, 0.0), None, None
        self.streams = {}  # stream -> [epoch, highest seq, bitmap, newest sent_ns]
        self.seq = {"status": 0, "sync_reply": 0}
        self.applied, self.echoes = deque(maxlen=8), []
        self.controller = None  # where the latest authentic datagram came from
        names = ("commands_received", "sync_replies_sent", "statuses_sent", "watchdog_stops")
        self.counts = dict.fromkeys(names, 0) | {"rejected": dict.fromkeys(REASONS, 0)}

    def sign(self, stream, sent_ns, payload):
        """Envelope, msgpack, HMAC-SHA256 tag appended."""
        seq = self.seq[stream]
        self.seq[stream] += 1
        body = msgpack.packb([VERSION, "robot", stream, self.epoch, seq, sent_ns, payload], use_bin_type=True)
        return body + hmac.new(self.key, body, hashlib.sha256).digest()

    def check(self, data):
        """(stream, seq, sent_ns, payload) of an acceptable datagram, or the reason it is refused."""
        if not MAC_BYTES < len(data) <= MAX_DATAGRAM_BYTES:
            return "malformed"
        body, tag = data[:-MAC_BYTES], data[-MAC_BYTES:]
        if not hmac.compare_digest(tag, hmac.new(self.key, body, hashlib.sha256).digest()):
            return "auth"
        try:
            version, sender, stream, epoch, seq, sent_ns, payload = msgpack.unpackb(body, raw=False)
        except Exception:  # not msgpack, or not a 7-element envelope
            return "malformed"
        ok = (type(version) is int and version == VERSION and sender == "controller" and stream in PAYLOAD_LEN
              and all(type(v) is int and INT64[0] <= v <= INT64[1] for v in (epoch, seq, sent_ns))
              and epoch >= 0 and seq >= 0 and type(payload) is list and len(payload) == PAYLOAD_LEN[stream]
              and all(type(v) in (int, float) and math.isfinite(v) and abs(v) <= 1e12 for v in payload))
        if not ok:
            return "malformed"
        state = self.streams.get(stream)
        if state is not None and epoch < state[0]:
            return "replay"
        if state is None or epoch > state[0]:
            state = [epoch, -1, 0, None]  # a new process: the window starts afresh
        _, highest, bitmap, newest = state
        if seq <= highest and (highest - seq >= WINDOW or bitmap >> (highest - seq) & 1):
            return "replay"
        if newest is not None and sent_ns < newest - LIFESPAN_NS[stream]:
            return "stale"
        if seq > highest:
            shift = seq - highest
            state[1], state[2] = seq, ((bitmap << shift) | 1) & ((1 << WINDOW) - 1) if shift < WINDOW else 1
        else:
            state[2] = bitmap | 1 << (highest - seq)
        state[3] = sent_ns if newest is None else max(newest, sent_ns)
        self.streams[stream] = state
        return stream, seq, sent_ns, payload

    def on_datagram(self, data, source, sock):
        """Verify, then apply a command or answer a clock-sync request at once."""
        now = time.monotonic_ns()
        checked = self.check(data)
        if isinstance(checked, str):
            self.counts["rejected"][checked] += 1
            return
        self.controller = source
        stream, seq, sent_ns, payload = checked
        if stream == "sync_request":  # t2 = t3 = now: the reply leaves as soon as it is made
            send(sock, self.sign("sync_reply", now, [seq, sent_ns, now]), source)
            self.counts["sync_replies_sent"] += 1
            return
        self.counts["commands_received"] += 1
        epoch = self.streams[stream][0]
        if self.command is None or seq > self.command[0] or epoch != self.command[3]:  # never an older one
            self.command = (seq, float(payload[0]), float(payload[1]), epoch)
            self.last_command_ns = now
            if len(self.echoes) < 16:
                self.echoes.append((seq, now))

    def tick(self, now, last_ns, sock):
        """Integrate the elapsed time, apply the command or the watchdog's stop, report."""
        x, y, theta = self.pose
        left, right = self.wheels
        dt_s = (now - last_ns) * 1e-9
        distance, turn = (left + right) * 0.5 * dt_s, (right - left) * dt_s / self.args.wheel_base_mm
        heading = theta + turn / 2
        self.pose = (x + distance * math.cos(heading), y + distance * math.sin(heading), theta + turn)
        fresh = self.last_command_ns is not None and now - self.last_command_ns <= self.args.watchdog_ms * 1e6
        wheels, source = (self.command[1:3], self.command[0]) if fresh else ((0.0, 0.0), -1)
        if wheels != self.wheels:
            self.counts["watchdog_stops"] += source == -1
            self.wheels = wheels
            self.applied.append([source, now, *wheels])
        if self.controller is not None:
            echoes = [[s for s, _ in self.echoes], [t for _, t in self.echoes]]
            send(sock, self.sign("status", now, [list(self.applied), *echoes]), self.controller)
            self.counts["statuses_sent"] += 1
        self.echoes.clear()
        if self.args.truth:
            send(sock, TRUTH.pack(b"WRT1", now, *self.pose, *self.wheels), host_port(self.args.truth))


def main(argv=None):
    """Run the robot until --duration has passed (or SIGTERM); print its counters as one JSON line."""
    ap = argparse.ArgumentParser(description="A minimal wiremote robot (cut 5) from PROTOCOL.md.")
    ap.add_argument("--listen", required=True, metavar="HOST:PORT", help="UDP address (port 0: any free)")
    ap.add_argument("--key-file", required=True, metavar="FILE", help="the shared key (its bytes, stripped)")
    ap.add_argument("--duration", type=float, required=True, metavar="S", help="seconds to run")
    ap.add_argument("--truth", metavar="HOST:PORT", help="the camera's truth port (simulation only)")
    ap.add_argument("--tick-ms", type=float, default=10.0, help="integration period (default 10)")
    ap.add_argument("--watchdog-ms", type=float, default=200.0, help="robot.command_timeout_ms (default 200)")
    ap.add_argument("--wheel-base-mm", type=float, default=14.0, help="W (default 14)")
    ap.add_argument("--start", default="0,0,0", metavar="X,Y,THETA", help="start pose, mm and rad")
    args = ap.parse_args(argv)
    try:
        with open(args.key_file, "rb") as f:
            key = f.read().strip()
        if len(key) < 16:
            raise ValueError(f"{args.key_file}: key shorter than 16 bytes")
        listen, robot = host_port(args.listen), Robot(key, args)
    except (OSError, ValueError) as e:
        print(f"robot_minimal: {e}", file=sys.stderr)
        return 2
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(listen)
    print(f"robot_minimal ready: listen={':'.join(map(str, sock.getsockname()))}", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    tick_ns = int(args.tick_ms * 1e6)
    last = start = time.monotonic_ns()
    deadline, end = start + tick_ns, start + int(args.duration * 1e9)
    try:
        while (now := time.monotonic_ns()) < end:
            if now >= deadline:  # absolute deadlines; after a stall, skip ticks rather than burst
                robot.tick(now, last, sock)
                last, deadline = now, deadline + tick_ns * max(1, (now - deadline) // tick_ns + 1)
                continue
            sock.settimeout((deadline - now) * 1e-9)
            try:
                data, source = sock.recvfrom(2048)
            except OSError:  # the timeout, or an ICMP error of an earlier send
                continue
            robot.on_datagram(data, source, sock)
    finally:
        print(json.dumps(robot.counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
