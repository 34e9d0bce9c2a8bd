#!/usr/bin/env python3
"""A robot for wiremote's wire protocol at cut 5, written from PROTOCOL.md alone (stdlib and msgpack):
what §12 asks of a robot, with the truth channel of a simulation (§9). It prints its counters at exit.

    python examples/robot_minimal.py --listen 0.0.0.0:9003 --key-file wiremote.key --duration 60
"""

import argparse
import contextlib
import hmac
import json
import math
import signal
import socket
import sys
import time

import msgpack

VERSION, MAC_BYTES, MAX_DATAGRAM_BYTES, WINDOW = 1, 32, 1400, 64
LIFESPAN_NS = {"wheel_command": 500_000_000, "sync_request": 2_000_000_000}
LEAD_NS = {"wheel_command": 500_000_000, "sync_request": 1_000_000_000}  # how far sent_ns may lead (§4)
EPOCH_SILENCE_NS = 500_000_000  # another epoch only once the current one has been silent this long
PAYLOAD_LEN = {"wheel_command": 2, "sync_request": 0}  # the only streams a controller sends a cut-5 robot
REASONS = ("malformed", "auth", "replay", "stale")


def send(sock, data, to):
    """One datagram; a full buffer or an unreachable peer loses it, as the network may."""
    with contextlib.suppress(OSError):
        sock.sendto(data, to)


def address(text):
    """'HOST:PORT' as a (host, port) pair: where to listen, where to send the truth."""
    host, _, port = text.rpartition(":")
    return host or "0.0.0.0", int(port)


class Robot:
    """The protocol's robot end: the checks of PROTOCOL.md §3-§4, the wheels, the pose."""

    def __init__(self, key, args):
        self.key, self.epoch, self.args = key, time.time_ns(), args
        self.pose = tuple(float(v) for v in args.start.split(","))
        if len(self.pose) != 3 or not all(map(math.isfinite, self.pose)):
            raise ValueError(f"--start {args.start}: expected X,Y,THETA (finite numbers)")
        self.wheels, self.command, self.applied, self.echoes = (0.0, 0.0), None, [], []
        # Per stream of the controller's current epoch: (highest seq, the window's accepted seqs,
        # newest sent_ns, largest sent_ns − now, now at the latest, the window's floor: §4).
        self.streams = {}
        self.peer_epoch, self.peer_seen = None, None  # the controller's epoch, when last accepted
        self.seq = {"status": 0, "sync_reply": 0, "truth": 0}
        self.controller = None  # where the latest authentic datagram came from
        names = ("commands_received", "sync_replies_sent", "statuses_sent", "watchdog_stops")
        self.counts = dict.fromkeys(names, 0) | {"rejected": dict.fromkeys(REASONS, 0)}

    def sign(self, stream, sent_ns, payload):
        """Envelope, msgpack, HMAC-SHA256 tag appended."""
        seq, self.seq[stream] = self.seq[stream], self.seq[stream] + 1
        body = msgpack.packb([VERSION, "robot", stream, self.epoch, seq, sent_ns, payload], use_bin_type=True)
        return body + hmac.digest(self.key, body, "sha256")

    def check(self, data, now):
        """(stream, seq, sent_ns, payload) of a datagram acceptable at `now` (our monotonic clock,
        ns), or the reason it is refused."""
        if not MAC_BYTES < len(data) <= MAX_DATAGRAM_BYTES:
            return "malformed"
        body, tag = data[:-MAC_BYTES], data[-MAC_BYTES:]
        if not hmac.compare_digest(tag, hmac.digest(self.key, body, "sha256")):
            return "auth"
        try:
            version, sender, stream, epoch, seq, sent_ns, payload = msgpack.unpackb(body, raw=False)
        except Exception:  # not msgpack, or not a 7-element envelope
            return "malformed"
        if not (
            type(version) is int
            and version == VERSION
            and sender == "controller"
            and stream in PAYLOAD_LEN
            and type(payload) is list
            and len(payload) == PAYLOAD_LEN[stream]
            and all(type(v) is int and -(2**63) <= v < 2**63 for v in (epoch, seq, sent_ns))
            and epoch >= 0
            and seq >= 0
            and all(type(v) in (int, float) and math.isfinite(v) and abs(v) <= 1e12 for v in payload)
        ):
            return "malformed"
        switching = self.peer_epoch is not None and epoch != self.peer_epoch
        if switching and (epoch < self.peer_epoch or now - self.peer_seen < EPOCH_SILENCE_NS):
            return "replay"  # a lower epoch, or another while the current one is live
        streams = {} if switching else self.streams  # a new process: the checks run on a fresh state
        highest, window, newest, lead_ref, last_now, floor = streams.get(
            stream, (-1, set(), None, None, 0, None)
        )
        anew = False
        if seq <= highest - WINDOW:  # older than the window: a replay unless sent after all accepted
            if newest is None or sent_ns <= newest:
                return "replay"
            anew = True  # the window's top was a jump: it starts anew here
        elif seq in window or (floor is not None and sent_ns <= floor):  # a duplicate, or before the window
            return "replay"
        if newest is not None and sent_ns < newest - LIFESPAN_NS[stream]:
            return "stale"
        lead = sent_ns - now
        if lead_ref is not None and lead > lead_ref + LEAD_NS[stream] + (now - last_now) // 2:
            return "stale"  # ahead of the controller's clock as its least delayed datagram shows it
        if anew:
            highest, window, floor = seq, set(), newest
        highest = max(highest, seq)  # §4's bitmap, kept as the set of the seqs whose bit is set:
        window = {s for s in window | {seq} if s > highest - WINDOW}
        newest = sent_ns if newest is None else max(newest, sent_ns)
        streams[stream] = (
            highest,
            window,
            newest,
            lead if lead_ref is None else max(lead, lead_ref),
            now,
            floor,
        )
        self.streams, self.peer_epoch, self.peer_seen = streams, epoch, now
        return stream, seq, sent_ns, payload

    def on_datagram(self, data, source, sock):
        """Verify, then apply a command or answer a clock-sync request at once."""
        now = time.monotonic_ns()
        checked = self.check(data, now)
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
        epoch = self.peer_epoch  # a restarted controller starts its seqs again from 0
        # Never an older one: the order the controller sent them in (its seq may jump, §4).
        if self.command is None or sent_ns > self.command[5] or epoch != self.command[3]:
            self.command = (seq, float(payload[0]), float(payload[1]), epoch, now, sent_ns)
            if len(self.echoes) < 16:  # a status's arrays stay small
                self.echoes.append((seq, now))

    def tick(self, now, last_ns, sock):
        """Integrate the elapsed time, apply the newest command or the watchdog's stop, report."""
        (x, y, theta), (left, right) = self.pose, self.wheels
        dt_s = (now - last_ns) * 1e-9
        distance, turn = (left + right) * 0.5 * dt_s, (right - left) * dt_s / self.args.wheel_base_mm
        heading = theta + turn / 2
        self.pose = (x + distance * math.cos(heading), y + distance * math.sin(heading), theta + turn)
        fresh = self.command is not None and now - self.command[4] <= self.args.watchdog_ms * 1e6
        wheels, source = (self.command[1:3], self.command[0]) if fresh else ((0.0, 0.0), -1)
        if wheels != self.wheels:
            self.counts["watchdog_stops"] += source == -1
            self.wheels, self.applied = wheels, [*self.applied, [source, now, *wheels]][-8:]  # the last 8
        if self.controller is not None:
            echoes = [[s for s, _ in self.echoes], [t for _, t in self.echoes]]
            send(sock, self.sign("status", now, [self.applied, *echoes]), self.controller)
            self.counts["statuses_sent"] += 1
        self.echoes.clear()
        if self.args.truth:
            # Signed like every stream: payload [x_mm, y_mm, theta_rad, left_mm_s, right_mm_s].
            send(sock, self.sign("truth", now, [*self.pose, *self.wheels]), self.args.truth)


def main(argv=None):
    """Run the robot until --duration has passed (or SIGTERM); print its counters as one JSON line."""
    ap = argparse.ArgumentParser(description="A minimal wiremote robot (cut 5) from PROTOCOL.md.")
    ap.add_argument("--listen", type=address, required=True, metavar="HOST:PORT", help="UDP, port 0: any")
    ap.add_argument("--key-file", required=True, metavar="FILE", help="the shared key (its bytes, stripped)")
    ap.add_argument("--duration", type=float, required=True, metavar="S", help="seconds to run")
    ap.add_argument("--truth", type=address, metavar="HOST:PORT", help="the camera's truth port")
    ap.add_argument("--tick-ms", type=float, default=10.0, help="integration period (default 10)")
    ap.add_argument("--watchdog-ms", type=float, default=200.0, help="robot.command_timeout_ms (default 200)")
    ap.add_argument("--wheel-base-mm", type=float, default=14.0, help="W (default 14)")
    ap.add_argument("--start", default="0,0,0", metavar="X,Y,THETA", help="start pose, mm and rad")
    args = ap.parse_args(argv)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if not all(0 < v < 1e9 for v in (args.duration, args.tick_ms, args.watchdog_ms, args.wheel_base_mm)):
            raise ValueError("--duration, --tick-ms, --watchdog-ms and --wheel-base-mm: above 0, below 10⁹")
        with open(args.key_file, "rb") as f:
            key = f.read().strip()
        if len(key) < 16:
            raise ValueError(f"{args.key_file}: key shorter than 16 bytes")
        robot = Robot(key, args)
        sock.bind(args.listen)
    except (OSError, ValueError, OverflowError) as e:  # OverflowError: a port beyond 65535
        print(f"robot_minimal: {e}", file=sys.stderr)
        return 2
    print(f"robot_minimal ready: listen={':'.join(map(str, sock.getsockname()))}", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    tick_ns = max(1, round(args.tick_ms * 1e6))
    last = deadline = time.monotonic_ns()
    end = last + round(args.duration * 1e9)
    try:
        while (now := time.monotonic_ns()) < end:
            if now >= deadline:  # absolute deadlines; after a stall, skip ticks rather than burst
                robot.tick(now, last, sock)
                last, deadline = now, deadline + tick_ns * ((now - deadline) // tick_ns + 1)
                continue
            sock.settimeout((deadline - now) * 1e-9)
            with contextlib.suppress(OSError):  # the timeout, or an ICMP error of an earlier send
                robot.on_datagram(*sock.recvfrom(2048), sock)
    finally:
        print(json.dumps(robot.counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
