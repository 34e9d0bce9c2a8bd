"""A flood of spoofed sources cannot cut a real client off (a full NAT table evicts in O(1)).

Spoofed IPv4 sources need a raw socket (root); loopback routes all of 127.0.0.0/8, so each
datagram can come from its own 127.x.y.z address and port, a new client to the proxy."""

from __future__ import annotations

import os
import random
import socket
import struct
import threading
import time

import pytest

from netem.tests.test_proxy import LOCALHOST, ProxyProcess, Reflector

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(os.geteuid() != 0, reason="spoofing sources needs a raw socket (root)"),
]

SOURCES = 20_000  # five times the default table of 4096 mappings
FLOOD_S = 2.0
PERIOD_S = 0.01  # the real client: 100 datagrams a second, as a node sends


def _spoofed(raw: socket.socket, port: int, rng: random.Random, ident: int) -> None:
    src = bytes([127, rng.randrange(1, 255), rng.randrange(256), rng.randrange(1, 255)])
    payload = b"spoofed-source-flood"
    udp = struct.pack("!HHHH", rng.randrange(1024, 65535), port, 8 + len(payload), 0) + payload
    ip = struct.pack(
        "!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), ident & 0xFFFF, 0, 64, 17, 0, src, bytes([127, 0, 0, 1])
    )
    raw.sendto(ip + udp, (LOCALHOST, 0))


def test_a_flood_of_spoofed_sources_leaves_the_real_client_served():
    with Reflector() as upstream, ProxyProcess(upstream.port) as proxy:
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind((LOCALHOST, 0))
        client.settimeout(0.05)
        replies: set[int] = set()
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                try:
                    replies.add(int(client.recv(64)))
                except (TimeoutError, ValueError):
                    continue

        raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)

        def flood() -> None:
            rng, start = random.Random(1), time.monotonic()
            for i in range(SOURCES):
                _spoofed(raw, proxy.port, rng, i)
                ahead_s = start + FLOOD_S * (i + 1) / SOURCES - time.monotonic()
                if ahead_s > 0.001:
                    time.sleep(ahead_s)

        receiver = threading.Thread(target=receive, daemon=True)
        receiver.start()
        sent: list[tuple[int, float]] = []
        flooder = threading.Thread(target=flood, daemon=True)
        start = time.monotonic()
        for seq in range(int(6.0 / PERIOD_S)):  # 1 s before, the flood, 3 s after: bounded
            now = time.monotonic()
            if seq == int(1.0 / PERIOD_S):
                flood_start = now
                flooder.start()
            client.sendto(str(seq).encode(), (LOCALHOST, proxy.port))
            sent.append((seq, now))
            time.sleep(max(0.0, start + (seq + 1) * PERIOD_S - time.monotonic()))
        flooder.join(timeout=30)
        time.sleep(0.3)
        stop.set()
        receiver.join(timeout=2)
        raw.close()
        client.close()
        assert proxy.stop() == 0, proxy.stderr

    def lost(first_s: float, last_s: float) -> float:
        window = [seq for seq, t in sent if flood_start + first_s <= t < flood_start + last_s]
        return sum(seq not in replies for seq in window) / len(window)

    during, after = lost(0.0, FLOOD_S), lost(FLOOD_S + 0.5, FLOOD_S + 2.5)
    print(f"real client's loss: {during:.1%} during the flood of {SOURCES} sources, {after:.1%} after it")
    # Before: every new source scanned the whole table, the proxy fell seconds behind and the
    # real client lost everything for ~10 s after the flood.
    assert during < 0.25 and after < 0.02
