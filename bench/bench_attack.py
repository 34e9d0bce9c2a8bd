"""A run under attack, without the key: replayed and forged datagrams on every port.

Two `wiremote run --duration 60` on loopback, one after the other: a clean one, and one with an
attacker beside it that captures every datagram the run sends on loopback (an AF_PACKET socket
on `lo`, as tcpdump does: needs root) and, every 10 ms, sends to every port of the run (the
three nodes', the camera's truth port and the two proxies'):

- replays: captured datagrams as they were, each to every port (its own and the others);
- forgeries: a captured datagram with one bit flipped, with its body changed under the old tag,
  cut short, grown past 1400 bytes, and random bytes.

At most ATTACK_RATE datagrams a second, for the run's duration. The attacked run must keep its
progress and deviation within 10% of the clean one's, and its nodes' counts say what they
refused (`rejected`, per reason; the proxies forward what reaches them, so the nodes judge it).

    python bench/bench_attack.py [--duration S] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WIREMOTE = [sys.executable, "-m", "wiremote"]
DURATION_S = 60.0
ATTACK_RATE = 2_000  # datagrams a second, all kinds together
TICK_S = 0.01
NODES = ("camera", "controller", "robot")
ETH_P_ALL = 0x0003


def _run(out: Path, duration_s: float) -> subprocess.Popen:
    argv = [*WIREMOTE, "run", "--duration", str(duration_s), "--out", str(out), "--json"]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _ports(out: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> dict[str, int]:
    """The run's ports, from its run.json, once it is written."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            ports = json.loads((out / "run.json").read_text())["ports"]
            if ports:
                return {name: int(port) for name, port in ports.items()}
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    raise SystemExit("bench_attack: the run wrote no ports")


class Attacker:
    """Captures the run's datagrams on loopback and sends replays and forgeries to its ports."""

    def __init__(self, ports: dict[str, int], seed: int = 1):
        self.targets = sorted(set(ports.values()))
        self.rng = random.Random(seed)
        self.captured: list[bytes] = []
        self.sent = dict.fromkeys(("replay", "flipped", "body_changed", "truncated", "oversize", "random"), 0)
        self.stop = threading.Event()
        self.sniffer = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(ETH_P_ALL))
        self.sniffer.bind(("lo", 0))
        self.sniffer.settimeout(0.2)
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.lock = threading.Lock()

    def sniff(self) -> None:
        targets = set(self.targets)
        while not self.stop.is_set():
            try:
                frame, (_, _, packet_type, *_) = self.sniffer.recvfrom(65535)
            except TimeoutError:
                continue
            if packet_type == socket.PACKET_OUTGOING or len(frame) < 42 or frame[12:14] != b"\x08\x00":
                continue  # loopback shows each frame twice; IPv4 only
            ihl = (frame[14] & 0x0F) * 4
            if frame[23] != 17:  # UDP
                continue
            udp = 14 + ihl
            (dst_port,) = struct.unpack_from("!H", frame, udp + 2)
            if dst_port in targets and len(frame) > udp + 8:
                with self.lock:
                    self.captured.append(frame[udp + 8 :])
                    if len(self.captured) > 4096:
                        del self.captured[:2048]

    def _forge(self, kind: str, data: bytes) -> bytes:
        rng = self.rng
        if kind == "flipped":
            out = bytearray(data)
            bit = rng.randrange(len(out) * 8)
            out[bit // 8] ^= 1 << (bit % 8)
            return bytes(out)
        if kind == "body_changed":  # the old tag on a body with one value changed
            out = bytearray(data)
            out[rng.randrange(max(1, len(out) - 32))] = rng.randrange(256)
            return bytes(out)
        if kind == "truncated":
            return data[: rng.randrange(len(data))]
        if kind == "oversize":
            return data + bytes(1401 - len(data))
        return rng.randbytes(rng.randrange(1, 1400))

    def attack(self, duration_s: float) -> None:
        per_tick = max(1, int(ATTACK_RATE * TICK_S))
        kinds = list(self.sent)
        end = time.monotonic() + duration_s
        next_tick = time.monotonic()
        while time.monotonic() < end and not self.stop.is_set():
            with self.lock:
                pool = self.captured[-256:]
            for _ in range(per_tick if pool else 0):
                kind = self.rng.choice(kinds)
                data = self.rng.choice(pool)
                payload = data if kind == "replay" else self._forge(kind, data)
                # An oversize datagram may be refused by the kernel: counted all the same.
                with contextlib.suppress(OSError):
                    self.sender.sendto(payload, ("127.0.0.1", self.rng.choice(self.targets)))
                self.sent[kind] += 1
            next_tick += TICK_S
            time.sleep(max(0.0, next_tick - time.monotonic()))


def _summary(proc: subprocess.Popen, out: Path) -> dict:
    stdout, stderr = proc.communicate(timeout=DURATION_S * 4)
    if proc.returncode != 0:
        raise SystemExit(f"bench_attack: run exited {proc.returncode}: {stderr.strip()[-500:]}")
    summary = json.loads(stdout)
    summary["node_rejected"] = {
        node: json.loads((out / f"{node}.stats.json").read_text()).get("rejected", {}) for node in NODES
    }
    return summary


def measure(duration_s: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        clean_out, attacked_out = Path(tmp) / "clean", Path(tmp) / "attacked"
        clean = _summary(_run(clean_out, duration_s), clean_out)
        proc = _run(attacked_out, duration_s)
        attacker = Attacker(_ports(attacked_out, proc))
        sniffer = threading.Thread(target=attacker.sniff, daemon=True)
        sniffer.start()
        try:
            attacker.attack(duration_s + 2.0)
        finally:
            attacker.stop.set()
        attacked = _summary(proc, attacked_out)
        sniffer.join(timeout=2)
    return {"clean": clean, "attacked": attacked, "sent": attacker.sent, "duration_s": duration_s}


def section(result: dict) -> str:
    """BENCHMARKS.md's section for one measurement."""
    clean, attacked, sent = result["clean"], result["attacked"], result["sent"]
    progress = attacked["progress"]["ratio"] / clean["progress"]["ratio"]
    deviation = attacked["deviation_mm"]["rms"] / clean["deviation_mm"]["rms"]
    duration = f"{result['duration_s']:g}"
    lines = [
        "<!-- bench: bench_attack -->",
        "## Under attack (no key)",
        "",
        f"`python bench/bench_attack.py --duration {duration}` — two `wiremote run --duration {duration}` "
        "(default config), one clean, one with an attacker beside it that captures the run's datagrams "
        "on loopback (AF_PACKET, root) and sends, to every port of the run (the three nodes', the "
        f"camera's truth port, the two proxies'), {ATTACK_RATE} datagrams a second: "
        + ", ".join(f"{count} {kind}" for kind, count in sent.items())
        + " (replay: a captured datagram as it was, to any port; flipped: one bit; body_changed: a byte "
        "of the body under the old tag; truncated; oversize: past 1400 bytes; random bytes).",
        "",
        "| run | progress ratio | deviation rms | rejected by the nodes |",
        "|---|---|---|---|",
    ]
    for name, run in (("clean", clean), ("attacked", attacked)):
        refused = "; ".join(
            f"{node} " + ", ".join(f"{reason} {count}" for reason, count in counts.items() if count)
            for node, counts in run["node_rejected"].items()
            if any(counts.values())
        )
        figures = f"{run['progress']['ratio']:.4f} | {run['deviation_mm']['rms']:.2f} mm"
        lines.append(f"| {name} | {figures} | {refused or 'none'} |")
    ok = abs(progress - 1) <= 0.1 and abs(deviation - 1) <= 0.1
    lines += [
        "",
        f"Attacked ÷ clean: progress {progress:.3f}×, deviation rms {deviation:.3f}×. Goal: both within "
        f"10%: {'met' if ok else 'NOT met'}. A datagram replayed to another node's port is `malformed` (a "
        "stream its sender does not send there, refused before anything changes); one replayed to its "
        "own port is a `replay`; every altered one fails its MAC (`auth`) or its size or structure "
        "(`malformed`). The proxies forward what reaches them, so the nodes judge those too.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=DURATION_S, help="each run's length (s)")
    parser.add_argument("--json", action="store_true", help="print the measurement as JSON, not Markdown")
    args = parser.parse_args(argv)
    if os.geteuid() != 0:
        print("<!-- bench: bench_attack -->\n## Under attack (no key)\n\nSkipped: capturing on loopback "
              "needs root (AF_PACKET).")  # fmt: skip
        return 0
    result = measure(args.duration)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(section(result), end="")
    clean, attacked = result["clean"], result["attacked"]
    ok = abs(attacked["progress"]["ratio"] / clean["progress"]["ratio"] - 1) <= 0.1 and (
        abs(attacked["deviation_mm"]["rms"] / clean["deviation_mm"]["rms"] - 1) <= 0.1
    )
    print(f"bench_attack: {'within' if ok else 'NOT within'} 10% of the clean run", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
