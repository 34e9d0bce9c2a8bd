"""The proxy as a packet capture on loopback sees it: delay, added latency, and `/stats` agreeing.

tcpdump timestamps each datagram as it crosses `lo`, with the kernel's clock for the
datagram going in and its copy coming out; unique payloads pair the two. The proxy's
`/stats` time from its kernel receive timestamp, so both must agree: exactly in the
counts, within 20 µs in the median delay. p50s only here; the p99s are in the benchmark
(bench/bench_proxy.py), which this loaded host makes noisy.

The goals (added latency p50 ≤ 50 µs; a 20 ms delay's p50 error ≤ 20 µs) hold beyond
the machine's floor measured just before and after (the larger): how late a bare loop wakes for a deadline. A
process woken by a datagram waits for the CPU like that loop does, so on a host whose
other work delays every wake-up by 100 µs no proxy could do better.
"""

from __future__ import annotations

import os
import socket
import statistics
import time

import pytest

from netem.capture import Capture, match_delays, unavailable_reason, wait_floor_ms
from tests.netem.test_proxy import LOCALHOST, ProxyProcess

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(unavailable_reason() is not None, reason=str(unavailable_reason())),
]

COUNT = 1000
RATE_HZ = 1000.0


def send_unique(port: int, count: int = COUNT, rate_hz: float = RATE_HZ, size: int = 64) -> list[bytes]:
    """Send `count` datagrams of distinct payloads to `port`, paced at `rate_hz`."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tag = os.urandom(8)
    payloads = [tag + i.to_bytes(8, "big") + bytes(size - 16) for i in range(count)]
    start = time.monotonic()
    for i, payload in enumerate(payloads):
        wait_s = start + i / rate_hz - time.monotonic()
        if wait_s > 0:
            time.sleep(wait_s)
        sock.sendto(payload, (LOCALHOST, port))
    sock.close()
    return payloads


def captured_trial(profile: str) -> tuple[list[float], dict, int, int]:
    """Delays (ms) seen by the capture, the proxy's up stats, and the captured in/out counts."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((LOCALHOST, 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    upstream_port = sink.getsockname()[1]
    try:
        with ProxyProcess(upstream_port, "--netem", profile) as proxy:
            send_unique(proxy.port, 10, 1000)  # the mapping opens before the capture counts
            time.sleep(0.2)
            status, _ = proxy.request("POST", "/reset")
            assert status == 200
            capture = Capture([proxy.port, upstream_port])
            with capture:
                payloads = send_unique(proxy.port)
                time.sleep(0.3)  # the last delayed copies leave
            stats = proxy.stats()["up"]
        datagrams = capture.datagrams()
        capture.close()
    finally:
        sink.close()
    sent = set(payloads)
    into = sum(1 for d in datagrams if d.dst_port == proxy.port and d.payload in sent)
    out = sum(1 for d in datagrams if d.dst_port == upstream_port and d.payload in sent)
    delays = match_delays(datagrams, proxy.port, upstream_port)
    return [delays[p] / 1e6 for p in payloads if p in delays], stats, into, out


@pytest.mark.parametrize(
    ("profile", "target_ms", "p50_limit_ms"),
    [("", 0.0, 0.050), ("delay 20ms", 20.0, 0.020)],
    ids=["empty", "delay20ms"],
)
def test_capture_sees_the_delay_and_stats_agree_with_it(profile, target_ms, p50_limit_ms):
    floor_before_ms = statistics.median(wait_floor_ms())
    delays_ms, stats, into, out = captured_trial(profile)
    floor_p50_ms = max(floor_before_ms, statistics.median(wait_floor_ms()))  # the load may change
    assert into == COUNT  # the capture saw every datagram go in
    # The proxy counted exactly what crossed the wire, both ways.
    assert stats["received"] == into
    assert stats["sent"] == out == len(delays_ms)
    assert stats["dropped_total"] == into - out
    assert out >= 0.99 * COUNT
    captured_p50_ms = statistics.median(delays_ms)
    assert abs(captured_p50_ms - target_ms) <= p50_limit_ms + floor_p50_ms, (captured_p50_ms, floor_p50_ms)
    assert abs(stats["delay_ms"]["p50"] - captured_p50_ms) <= 0.020, (stats["delay_ms"], captured_p50_ms)
