"""Benchmark of the UDP impairment proxy: what a receiver on the wire sees, rate, CPU.

Runs the proxy as its own process (`python -m netem`) on loopback. Every timing is
shown beside a baseline measured in the same run, since the 2-core host is shared:

* the machine's floor: how late a bare loop wakes for a deadline (`wait_floor_ms`);
* delay and added latency from a tcpdump capture on `lo`, datagrams matched by payload
  (netem/capture.py), beside the proxy's own `/stats` for the same datagrams;
* throughput of 200-byte datagrams from the project's sender and from iperf3 (UDP; its
  TCP control channel carried directly by socat, the proxy being UDP only), each beside
  the same sender's rate straight to the receiver, and the proxy's CPU per packet.

Prints one Markdown section on stdout. Bounded: about two minutes.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from netem.capture import BareRelay, Capture, match_delays, unavailable_reason, wait_floor_ms  # noqa: E402
from netem.proxy import SOCKET_BUFFER_BYTES  # noqa: E402

LOCALHOST = "127.0.0.1"
CLK_TCK = os.sysconf("SC_CLK_TCK")
SIZE_BYTES = 200
RATES_HZ = (20_000, 40_000, 60_000, 80_000)
PROFILES = ("", "delay 5ms")
LOSS_LIMIT = 0.01
ROUNDS = 3  # interleaved capture rounds (bare relay, empty profile, delay 20ms), pooled
# The empty profile again with the proxy polling instead of sleeping between datagrams.
BUSY_POLL = ("--busy-poll-us", "2000")
# Each capture trial: its label, the proxy's profile and options, the delay it should add (ms).
TRIALS = {
    "": ("", (), 0.0),
    "busy": ("", BUSY_POLL, 0.0),
    "delay 20ms": ("delay 20ms", (), 20.0),
}
TRIAL_NAMES = {
    "": "empty profile (added latency)",
    "busy": f"empty profile, `{' '.join(BUSY_POLL)}`",
    "delay 20ms": "`delay 20ms`",
}
IPERF_WINDOW = "4M"  # both ends' socket buffers (net.core.rmem_max here)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_SNDBUFFORCE = getattr(socket, "SO_SNDBUFFORCE", 32)


class Proxy:
    """`python -m netem` on ephemeral loopback ports (or `port`), with its control API."""

    def __init__(self, upstream_port: int, up: str, port: int = 0, extra: tuple[str, ...] = ()):
        self.args = [sys.executable, "-m", "netem", "--listen", f"{LOCALHOST}:{port}",
                     "--upstream", f"{LOCALHOST}:{upstream_port}", "--control", f"{LOCALHOST}:0",
                     "--netem", up, *extra]  # fmt: skip

    def __enter__(self) -> Proxy:
        self.proc = subprocess.Popen(self.args, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 20)
        line = self.proc.stdout.readline() if ready else ""
        match = re.search(r"listen=[\d.]+:(\d+) .*control=[\d.]+:(\d+)", line)
        assert match, f"proxy did not start: {line!r}"
        self.port, self.control_port = int(match[1]), int(match[2])
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def call(self, method: str, path: str) -> dict:
        conn = http.client.HTTPConnection(LOCALHOST, self.control_port, timeout=10)
        try:
            conn.request(method, path)
            return json.loads(conn.getresponse().read())
        finally:
            conn.close()

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK


def sink_socket() -> socket.socket:
    """A receiver that is read only after a trial: a queue large enough for all of it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 256 << 20)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 256 << 20)
    sock.bind((LOCALHOST, 0))
    sock.setblocking(False)
    return sock


def drain(sock: socket.socket, settle_s: float = 0.5) -> int:
    """Datagrams waiting on `sock`, read until none has come for `settle_s`."""
    n, quiet_since = 0, time.monotonic()
    while time.monotonic() - quiet_since < settle_s:
        try:
            sock.recv(65536)
            n += 1
            quiet_since = time.monotonic()
        except BlockingIOError:
            time.sleep(0.005)
    return n


def blast(
    addr,
    rate_hz: float,
    duration_s: float,
    payloads: list[bytes] | None = None,
    sock: socket.socket | None = None,
) -> tuple[int, float]:
    """The project's sender: paced batches every 0.2 ms, from `sock` (left open) or a socket of its
    own; returns (sent, rate achieved)."""
    own = sock is None
    if sock is None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, SO_SNDBUFFORCE, 64 << 20)
    n = len(payloads) if payloads is not None else int(rate_hz * duration_s)
    payload = bytes(SIZE_BYTES)
    period_ns = 1e9 / rate_hz
    start_ns = time.monotonic_ns()
    sent = i = 0
    while i < n:
        due = min(n, int((time.monotonic_ns() - start_ns) / period_ns) + 1)
        while i < due:
            with contextlib.suppress(BlockingIOError):
                sock.sendto(payloads[i] if payloads is not None else payload, addr)
                sent += 1
            i += 1
        time.sleep(0.0002)
    elapsed_s = (time.monotonic_ns() - start_ns) / 1e9
    if own:
        sock.close()
    return sent, n / elapsed_s


def throughput(profile: str, rates_hz=RATES_HZ, duration_s: float = 1.0) -> list[dict]:
    """Each rate straight to a receiver, then through the proxy: delivered, and proxy CPU."""
    rows = []
    upstream = sink_socket()
    with Proxy(upstream.getsockname()[1], profile) as proxy:
        for rate in rates_hz:
            direct_sink = sink_socket()
            sent_d, achieved_d = blast(direct_sink.getsockname(), rate, duration_s)
            got_d = drain(direct_sink, 0.2)
            direct_sink.close()
            proxy.call("POST", "/reset")
            cpu0, wall0 = proxy.cpu_s(), time.monotonic()
            sent_p, achieved_p = blast((LOCALHOST, proxy.port), rate, duration_s)
            got_p = drain(upstream)
            cpu_s = proxy.cpu_s() - cpu0
            busy_s = time.monotonic() - wall0 - 0.5  # less drain()'s quiet wait at the end
            delay = proxy.call("GET", "/stats")["up"]["delay_ms"]
            rows.append({"rate": rate,
                         "direct_loss": 1 - got_d / max(sent_d, 1), "direct_kpps": achieved_d / 1e3,
                         "proxy_loss": 1 - got_p / max(sent_p, 1), "proxy_kpps": achieved_p / 1e3,
                         "cpu_us": cpu_s / max(got_p, 1) * 1e6,
                         "delay_p50": delay["p50"], "delay_p99": delay["p99"],
                         "core_share": cpu_s / max(busy_s, 1e-3)})  # fmt: skip
    upstream.close()
    return rows


def tagged_payloads(count: int) -> tuple[bytes, list[bytes]]:
    """`count` payloads of 64 bytes unique to this trial (its tag, then a sequence number): a
    capture pairs each datagram's appearances by payload alone."""
    tag = os.urandom(8)
    return tag, [tag + i.to_bytes(8, "big") + bytes(48) for i in range(count)]


def delays_ms(delays_ns: dict[bytes, int], payloads: list[bytes]) -> np.ndarray:
    """The matched delays (`match_delays`) of `payloads` in ms, in sending order; the unmatched left out."""
    return np.array([delays_ns[p] for p in payloads if p in delays_ns]) / 1e6


def capture_trial(
    profile: str, count: int = 2000, rate_hz: float = 1000, extra: tuple[str, ...] = ()
) -> dict:
    """Delay (ms) as tcpdump sees it and as `/stats` says, for `count` datagrams at `rate_hz`."""
    upstream = sink_socket()
    up_port = upstream.getsockname()[1]
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with Proxy(up_port, profile, extra=extra) as proxy:
        # From the trial's own socket: its mapping opens before the capture.
        blast((LOCALHOST, proxy.port), 1000, 0.01, sock=client)
        time.sleep(0.2)
        proxy.call("POST", "/reset")
        tag, payloads = tagged_payloads(count)
        cap = Capture([proxy.port, up_port])
        with cap:
            blast((LOCALHOST, proxy.port), rate_hz, 0, payloads, sock=client)
            time.sleep(0.3)
        everything = proxy.call("GET", "/stats")
        stats = everything["up"]
    upstream.close()
    client.close()
    datagrams = cap.datagrams()
    cap.close()
    captured = delays_ms(match_delays(datagrams, proxy.port, up_port), payloads)
    into = sum(1 for d in datagrams if d.dst_port == proxy.port and d.payload[:8] == tag)
    return {"captured": captured, "stats": stats, "into": into, "out": len(captured),
            "send_path": everything.get("send_path", {}).get("up")}  # fmt: skip


def echo_trial(count: int = 2000, rate_hz: float = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Delay (ms) as tcpdump sees it in each direction, empty profile, through an upstream that
    sends every datagram straight back: (up, down); a request/reply pattern, where a second
    reading thread would make each reply wait for that thread's wake-up (netem.proxy.ReadThread)."""
    upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    upstream.bind((LOCALHOST, 0))
    up_port = upstream.getsockname()[1]
    stop = threading.Event()

    def echo() -> None:  # bounded: the trial's few seconds, or 60 s at most
        deadline = time.monotonic() + 60
        while not stop.is_set() and time.monotonic() < deadline:
            if select.select([upstream], [], [], 0.05)[0]:
                data, addr = upstream.recvfrom(65536)
                upstream.sendto(data, addr)

    echoer = threading.Thread(target=echo, daemon=True)
    echoer.start()
    client = sink_socket()  # the replies wait in its queue, unread
    try:
        with Proxy(up_port, "") as proxy:
            blast((LOCALHOST, proxy.port), 1000, 0.01, sock=client)  # this client's mapping opens first
            time.sleep(0.2)
            tag, payloads = tagged_payloads(count)
            cap = Capture([proxy.port, up_port])
            with cap:
                blast((LOCALHOST, proxy.port), rate_hz, 0, payloads, sock=client)
                time.sleep(0.3)
    finally:
        stop.set()
        echoer.join(2)
        upstream.close()
        client.close()
    datagrams = [d for d in cap.datagrams() if d.payload[:8] == tag]
    cap.close()
    mapping_ports = {d.src_port for d in datagrams if d.dst_port == up_port}
    client_ports = {d.src_port for d in datagrams if d.dst_port == proxy.port}
    if len(mapping_ports) != 1 or len(client_ports) != 1:
        return np.array([]), np.array([])
    up = match_delays(datagrams, proxy.port, up_port)
    down = match_delays(datagrams, mapping_ports.pop(), client_ports.pop())
    return delays_ms(up, payloads), delays_ms(down, payloads)


def relay_trial(count: int = 2000, rate_hz: float = 1000) -> np.ndarray:
    """Delay (ms) as tcpdump sees it through a bare relay (the floor of any userspace relay here)."""
    upstream = sink_socket()
    up_port = upstream.getsockname()[1]
    with BareRelay(up_port) as relay:
        _, payloads = tagged_payloads(count)
        cap = Capture([relay.port, up_port])
        with cap:
            blast((LOCALHOST, relay.port), rate_hz, 0, payloads)
            time.sleep(0.3)
    upstream.close()
    delays = match_delays(cap.datagrams(), relay.port, up_port)
    cap.close()
    return delays_ms(delays, payloads)


def send_path_trial(count: int = 2000, rate_hz: float = 1000) -> np.ndarray:
    """How long (ms) after a plain blocking `sendto` begins the capture sees its datagram on `lo`:
    the kernel's send path, the least delay error of any release that starts its send when due."""
    sink = sink_socket()
    sink.setblocking(False)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = (LOCALHOST, sink.getsockname()[1])
    tag = os.urandom(8)
    began_ns: dict[bytes, int] = {}
    cap = Capture([addr[1]])
    with cap:
        next_s = time.monotonic()
        for i in range(count):
            next_s += 1 / rate_hz
            while time.monotonic() < next_s:
                pass
            payload = tag + i.to_bytes(8, "big")
            began_ns[payload] = time.time_ns()  # the capture stamps CLOCK_REALTIME too
            sender.sendto(payload, addr)
            with contextlib.suppress(BlockingIOError):
                while True:
                    sink.recv(64)
        time.sleep(0.3)
    sender.close()
    sink.close()
    lags = [d.ts_ns - began_ns[d.payload] for d in cap.datagrams() if d.payload in began_ns]
    cap.close()
    return np.array(lags) / 1e6


def iperf3_trials(rates_hz=RATES_HZ, duration_s: float = 2.0) -> list[dict]:
    """iperf3 -u at each rate: straight to its server, then through an empty-profile proxy."""
    server_port, relay_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    server = subprocess.Popen(["iperf3", "-s", "-p", str(server_port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    # The control channel (TCP) straight to the server; the proxy carries the UDP test data.
    relay = subprocess.Popen(["socat", f"TCP-LISTEN:{relay_port},bind={LOCALHOST},reuseaddr,fork",
                              f"TCP:{LOCALHOST}:{server_port}"])  # fmt: skip
    rows = []
    try:
        time.sleep(0.5)
        with Proxy(server_port, "", port=relay_port) as proxy:
            for rate in rates_hz:
                row = {"rate": rate}
                for path, port in (("direct", server_port), ("proxy", relay_port)):
                    cpu0 = proxy.cpu_s()
                    # -w: iperf3's server takes the socket buffer size too; with its default, a
                    # proxy that was descheduled for a few ms and then forwards its backlog at once
                    # overflows the server's queue, a loss of the receiver and not of the path.
                    out = subprocess.run(["iperf3", "-c", LOCALHOST, "-p", str(port), "-u", "-l",
                                          str(SIZE_BYTES), "-b", str(rate * SIZE_BYTES * 8), "-t",
                                          str(duration_s), "-w", IPERF_WINDOW, "-J"],
                                         capture_output=True, text=True, timeout=30)  # fmt: skip
                    cpu_s = proxy.cpu_s() - cpu0
                    try:
                        end = json.loads(out.stdout)["end"]["sum"]
                        row[path] = {"loss": end["lost_percent"] / 100, "packets": end["packets"],
                                     "kpps": end["packets"] / end["seconds"] / 1e3,
                                     "cpu_us": cpu_s / max(end["packets"], 1) * 1e6}  # fmt: skip
                    except (ValueError, KeyError):
                        row[path] = None
                rows.append(row)
    finally:
        for proc in (relay, server):
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
    return rows


def _stats_gap_ms(trial: dict) -> float | None:
    """`/stats`' delay p50 minus the capture's, of one trial (ms)."""
    if not len(trial["captured"]):
        return None
    return float(trial["stats"]["delay_ms"]["p50"] - np.percentile(trial["captured"], 50))


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LOCALHOST, 0))
        return s.getsockname()[1]


def fmt(x, digits: int = 3) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def highest(rows: list[dict], loss_key: str) -> int:
    ok = [r["rate"] for r in rows if r[loss_key] is not None and r[loss_key] < LOSS_LIMIT]
    return max(ok, default=0)


def main() -> int:
    t0 = time.monotonic()
    load0 = os.getloadavg()[0]
    floor = np.array(wait_floor_ms(2000))
    f50, f99 = np.percentile(floor, [50, 99])
    why_no_capture = unavailable_reason()
    # Rounds of relay and proxy trials in turn, pooled: the host's noise (a bare relay's p50 moves
    # 2-3× between minutes here) then falls alike on the baseline and on the proxy.
    rounds: list[dict] = []
    for _ in range(0 if why_no_capture else ROUNDS):
        rounds.append(
            {
                "relay": relay_trial(),
                "send": send_path_trial(),
                "echo": echo_trial(),
                **{
                    label: capture_trial(profile, extra=extra)
                    for label, (profile, extra, _) in TRIALS.items()
                },
            }
        )
    relay = np.concatenate([r["relay"] for r in rounds]) if rounds else None
    send_path = np.concatenate([r["send"] for r in rounds]) if rounds else None
    captures = {
        p: {
            "captured": np.concatenate([r[p]["captured"] for r in rounds]),
            "into": sum(r[p]["into"] for r in rounds),
            "out": sum(r[p]["out"] for r in rounds),
            "rounds": [r[p] for r in rounds],
        }
        for p in (TRIALS if rounds else ())
    }
    floor_after = np.array(wait_floor_ms(2000))
    g50, g99 = np.percentile(floor_after, [50, 99])
    rates = {p: throughput(p) for p in PROFILES}
    have_iperf = shutil.which("iperf3") and shutil.which("socat")
    iperf = iperf3_trials() if have_iperf else []
    wall_s = time.monotonic() - t0

    print("<!-- bench: bench_proxy -->")
    print("## Proxy\n")
    print("Command: `python bench/bench_proxy.py` (or `python bench/run_all.py proxy`). "
          f"Took {wall_s:.0f} s; "
          f"load average {load0:.2f} at the start (2 cores shared with other work). Every figure beside "
          "a baseline of the same run.\n")  # fmt: skip

    print("### Delay as a receiver sees it (tcpdump on `lo`, matched by payload)\n")
    print("`tcpdump -i lo --time-stamp-precision=nano` captures each datagram going into the proxy and "
          f"its copy going out; {ROUNDS} rounds of 2000 datagrams of 64 bytes at 1 kpps per profile, "
          "through a bare relay, and from a bare `sendto` to the capture (the kernel's send path). "
          "Buffered, not in `--immediate-mode`, which wakes tcpdump from inside each sender's "
          "system call and so adds 10-35 µs to the very path it measures here (`netem.capture`). "
          "`/stats` is the proxy's own figure for the same datagrams (kernel receive "
          "timestamp to the kernel's transmit stamp of a release, to the middle of its `sendto` "
          "for a datagram forwarded at once). A release begins its send early by a lead learnt from "
          "the transmit stamps, so that the median copy crosses at its due time "
          "(`netem.send_path`). "
          "Floor: a bare loop waiting for 2000 deadlines 1 ms apart (`netem.capture.wait_floor_ms`), "
          "before and after the captures.\n")  # fmt: skip
    print("| measure | p50 ms | p99 ms | p99 / floor p99 | note |")
    print("|---|---|---|---|---|")
    print(f"| machine floor (bare loop), before | {fmt(f50)} | {fmt(f99)} | 1 | |")
    print(f"| machine floor (bare loop), after | {fmt(g50)} | {fmt(g99)} | {g99 / f99:.2f} | |")
    if why_no_capture:
        print(f"| capture | — | — | — | not run: {why_no_capture} |")
    else:
        r50, r99 = np.percentile(relay, [50, 99])
        print(f"| bare relay (`netem.capture.BareRelay`: Python `recv` then `sendto`), capture | "
              f"{fmt(r50)} | {fmt(r99)} | {r99 / max(f99, g99):.2f} | the floor of any userspace "
              f"relay here; {len(relay)} of {ROUNDS * 2000} forwarded |")  # fmt: skip
        s50, s99 = np.percentile(send_path, [50, 99]) if len(send_path) else (math.nan, math.nan)
        print(f"| bare `sendto` (`send_path_trial`): the capture's time less the call's start | "
              f"{fmt(s50)} | {fmt(s99)} | {s99 / max(f99, g99):.2f} | the kernel's send path: the "
              f"delay error of a release that starts its send when due; {len(send_path)} of "
              f"{ROUNDS * 2000} captured |")  # fmt: skip
    if rounds:
        for i, direction in enumerate(("up (to the upstream)", "down (its replies)")):
            both = np.concatenate([r["echo"][i] for r in rounds])
            e50, e99 = np.percentile(both, [50, 99]) if len(both) else (None, None)
            print(f"| empty profile, an echoing upstream, {direction}, capture | {fmt(e50)} | {fmt(e99)} | "
                  f"{fmt(None if e99 is None else e99 / max(f99, g99), 2)} | {len(both)} of "
                  f"{ROUNDS * 2000} matched; one thread reads both directions, so a reply that "
                  f"comes while it forwards the request finds it awake |")  # fmt: skip
    for label, c in captures.items():
        name, target = TRIAL_NAMES[label], TRIALS[label][2]
        cap = c["captured"]
        c50, c99 = np.percentile(cap, [50, 99]) if len(cap) else (None, None)
        received = sum(r["stats"]["received"] for r in c["rounds"])
        sent = sum(r["stats"]["sent"] for r in c["rounds"])
        dropped = sum(r["stats"]["dropped_total"] for r in c["rounds"])
        counts = (f"captured in {c['into']}, out {c['out']}; /stats received {received}, "
                  f"sent {sent}, dropped {dropped}")  # fmt: skip
        if target:
            early = float(np.mean(cap < target)) if len(cap) else math.nan
            c1 = (np.percentile(cap, 1) - target) * 1000 if len(cap) else math.nan
            counts += f"; {early:.0%} crossed before their due time, the 1st percentile {c1:+.1f} µs"
        print(f"| {name}, capture | {fmt(c50)} | {fmt(c99)} | "
              f"{fmt(None if c99 is None else (c99 - target) / max(f99, g99), 2)} | "
              f"p50 error {fmt(None if c50 is None else (c50 - target) * 1000, 1)} µs; "
              f"{counts} |")  # fmt: skip
        gaps = [_stats_gap_ms(r) for r in c["rounds"]]
        print(f"| {name}, `/stats` (median of rounds) | "
              f"{fmt(float(np.median([r['stats']['delay_ms']['p50'] for r in c['rounds']])))} | "
              f"{fmt(float(np.median([r['stats']['delay_ms']['p99'] for r in c['rounds']])))} | — | "
              f"differs from the same round's capture p50 by "
              f"{', '.join(fmt(None if g is None else g * 1000, 1) for g in gaps)} µs |")  # fmt: skip
    if rounds:

        def per_round(label: str, target_ms: float = 0.0) -> str:
            return ", ".join(f"{(np.percentile(r[label]['captured'], 50) - target_ms) * 1000:.1f}"
                             for r in rounds)  # fmt: skip

        relay_p50 = ", ".join(f"{np.percentile(r['relay'], 50) * 1000:.1f}" for r in rounds)
        print(f"\nRounds ({ROUNDS}, each: bare relay, empty profile, empty profile busy-polling, "
              f"`delay 20ms`, 2000 datagrams apiece), p50 per round, µs: bare relay {relay_p50}; "
              f"empty profile {per_round('')}; busy-polling {per_round('busy')}; `delay 20ms` error "
              f"{per_round('delay 20ms', 20.0)}. The tables pool the rounds.")  # fmt: skip
    print()

    print("### Throughput, 200-byte datagrams\n")
    print("The project's sender (`blast` in this script: paced batches every 0.2 ms, one socket) at "
          "each rate for 1 s, first straight to a receiver socket (the baseline), then through the "
          "proxy; the receivers are read after each trial. Loss = 1 − received / sent. CPU = the "
          "proxy process's user + system time / datagrams forwarded; core share = that time / the "
          "trial's wall time: a proxy losing datagrams at a share well below 100% was waiting for "
          "a CPU that other work held, not out of speed.\n")  # fmt: skip
    print("| profile | offered kpps | direct: achieved kpps, loss | via proxy: achieved kpps, loss | "
          "proxy CPU µs/packet | proxy core share | `/stats` delay p50, p99 ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for profile, rows in rates.items():
        for r in rows:
            print(f"| `{profile or 'empty'}` | {r['rate'] / 1000:.0f} | {r['direct_kpps']:.1f}, "
                  f"{r['direct_loss']:.2%} | {r['proxy_kpps']:.1f}, {r['proxy_loss']:.2%} | "
                  f"{r['cpu_us']:.1f} | {r['core_share']:.0%} | "
                  f"{fmt(r['delay_p50'])}, {fmt(r['delay_p99'])} |")  # fmt: skip
    print("\nA `/stats` delay far above the profile's is datagrams queued in the proxy's socket "
          f"receive buffer ({SOCKET_BUFFER_BYTES >> 20} MiB asked, about a second of these rates) "
          "while it waited for a CPU: counted from the kernel's receive timestamp, as a receiver "
          "sees it. The empty profile forwards from the proxy's read thread alone; with a delay, "
          "the release thread sends, so two threads share the work (and the host's CPUs).\n")  # fmt: skip
    if iperf:
        print(f"iperf3 3.x in UDP mode (`iperf3 -c 127.0.0.1 -p PORT -u -l 200 -b RATE×1600 -t 2 "
              f"-w {IPERF_WINDOW} -J`, server `iperf3 -s`; `-w` sizes the server's socket buffer too, "
              "so that a burst after the proxy was descheduled is not lost at the receiver): "
              "straight to its server, and through an empty-profile proxy "
              "listening on the relay's port, with the TCP control channel carried straight to the "
              "server by `socat TCP-LISTEN:PORT,fork TCP:127.0.0.1:SERVER`. Loss as iperf3's server "
              "counted it.\n")  # fmt: skip
        print("| offered kpps | direct: kpps, loss | via proxy: kpps, loss | proxy CPU µs/packet |")
        print("|---|---|---|---|")
        for r in iperf:
            d, p = r["direct"], r["proxy"]
            cells = ["—" if x is None else "{:.1f}, {:.2%}".format(x["kpps"], x["loss"]) for x in (d, p)]
            cpu = "—" if p is None else "{:.1f}".format(p["cpu_us"])
            print(f"| {r['rate'] / 1000:.0f} | {cells[0]} | {cells[1]} | {cpu} |")
        print()
    else:
        print(
            "iperf3 or socat is not installed: `apt-get install iperf3 socat` for the standard tool's rows.\n"
        )

    print("Goals (each against a baseline of the same run where the host's load enters):\n")
    print("| goal | met | measured |")
    print("|---|---|---|")
    if captures:
        d = captures["delay 20ms"]["captured"]
        d50 = np.percentile(d, 50) - 20.0
        for label in ("", "busy"):
            e50, e99 = np.percentile(captures[label]["captured"], [50, 99])
            how = "default" if label == "" else f"`{' '.join(BUSY_POLL)}`"
            print(f"| empty profile added latency p50 ≤ 0.050 ms, {how} | {'yes' if e50 <= 0.05 else 'no'} | "
                  f"{e50:.3f} ms (bare relay {r50:.3f}: the proxy adds {(e50 - r50) * 1000:.0f} µs to it; "
                  f"bare loop's floor p50 {f50:.3f}) |")  # fmt: skip
            floor_ratio = e99 / max(f99, g99)
            print(f"| empty profile added latency p99 ≤ 0.200 ms, {how} | {'yes' if e99 <= 0.2 else 'no'} "
                  f"| {e99:.3f} ms (bare relay {r99:.3f}) = {floor_ratio:.2f} × floor p99 |")  # fmt: skip
        lateness = np.median([r["stats"]["lateness_ms"]["p50"] for r in captures["delay 20ms"]["rounds"]])
        leads = [r["send_path"]["lead_ns"] / 1000 for r in captures["delay 20ms"]["rounds"]]
        print(f"| `delay 20ms` captured p50 error ≤ 0.020 ms | {'yes' if abs(d50) <= 0.02 else 'no'} | "
              f"{d50 * 1000:.1f} µs, {np.mean(d < 20.0):.0%} of copies before their due time (its "
              f"`/stats` lateness p50, median of rounds, {lateness * 1000:.1f} µs; the release lead "
              f"learnt, µs: {', '.join(f'{x:.1f}' for x in leads)}; a bare `sendto` reaches the "
              f"capture {s50 * 1000:.1f} µs after it begins, p50 of the same rounds) |")  # fmt: skip
        for label, cap in captures.items():
            exact = all(
                r["stats"]["received"] == r["into"]
                and r["stats"]["sent"] == r["out"]
                and r["stats"]["dropped_total"] == r["into"] - r["out"]
                for r in cap["rounds"]
            )
            gaps = [_stats_gap_ms(r) for r in cap["rounds"]]
            worst = None if None in gaps else max(gaps, key=abs)
            ok = exact and worst is not None and abs(worst) <= 0.02
            print(f"| `/stats` agrees with the capture, {TRIAL_NAMES[label]}: counts exactly, "
                  f"delay p50 within 0.020 ms | {'yes' if ok else 'no'} | counts "
                  f"{'equal' if exact else 'differ'} in every round; "
                  f"p50 at most {fmt(worst)} ms apart |")  # fmt: skip
    else:
        print(f"| latency, delay and `/stats` goals (capture) | not measured | {why_no_capture} |")
    for profile, want in (("", 60_000), ("delay 5ms", 40_000)):
        rows = rates[profile]
        got, direct = highest(rows, "proxy_loss"), highest(rows, "direct_loss")
        met = got >= want or (direct < want and got >= 0.9 * direct)
        cpu = next((r["cpu_us"] for r in rows if r["rate"] == got), None)
        print(f"| ≥ {want // 1000} kpps with < 1% loss, `{profile or 'empty'}`, project's sender "
              f"(or ≥ 90% of the direct rate) | {'yes' if met else 'no'} | "
              f"{got / 1000:.0f} kpps via proxy ({fmt(cpu, 1)} µs CPU/packet); direct "
              f"{direct / 1000:.0f} kpps (highest offered {max(RATES_HZ) // 1000}) |")  # fmt: skip
    if iperf:
        ok_p = [r["rate"] for r in iperf if r["proxy"] and r["proxy"]["loss"] < LOSS_LIMIT]
        ok_d = [r["rate"] for r in iperf if r["direct"] and r["direct"]["loss"] < LOSS_LIMIT]
        got, direct = max(ok_p, default=0), max(ok_d, default=0)
        met = got >= 60_000 or (direct < 60_000 and got >= 0.9 * direct)
        print(f"| ≥ 60 kpps with < 1% loss, `empty`, iperf3 (or ≥ 90% of the direct rate) | "
              f"{'yes' if met else 'no'} | {got / 1000:.0f} kpps via proxy; "
              f"direct {direct / 1000:.0f} kpps |")  # fmt: skip
    else:
        print("| ≥ 60 kpps with < 1% loss, `empty`, iperf3 | not measured | iperf3 or socat missing |")
    print(f"\nLoad average at the end: {os.getloadavg()[0]:.2f}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
