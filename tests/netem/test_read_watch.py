"""The proxy's read path (`netem.proxy.ReadWatch`) under uvloop: error-queue stamps and busy polling."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
import uvloop

from netem.proxy import RateLimitedLog, ReadWatch, log
from netem.send_path import TX_STAMP_REQUEST, enable_tx_stamps

MS = 1_000_000


def _pair() -> tuple[socket.socket, socket.socket]:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
    return a, b


async def _until(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        await asyncio.sleep(0.002)
    return predicate()


def test_a_stamp_nobody_picked_up_is_handed_over_and_reading_goes_on():
    # uvloop (libuv) stops polling a socket for good when it polls as an error, which a
    # transmit stamp in its error queue makes it: the watch must keep reading all the same.
    proxy_sock, peer = _pair()
    if not enable_tx_stamps(proxy_sock):
        pytest.skip("this kernel refuses SO_TIMESTAMPING")
    fd = proxy_sock.fileno()
    got: list[bytes] = []

    async def main() -> tuple[dict[int, int], int]:
        watch = ReadWatch(asyncio.get_running_loop(), RateLimitedLog(log))
        watch.watch(proxy_sock, lambda: got.append(proxy_sock.recv(64)))
        proxy_sock.sendmsg([b"stamped"], TX_STAMP_REQUEST, 0, peer.getsockname())
        await _until(lambda: watch.stray_stamps > 0, 0.5)
        peer.sendto(b"after", proxy_sock.getsockname())
        await _until(lambda: got == [b"after"])
        watch.close()
        return dict(watch.stray), watch.stray_stamps

    try:
        stray, count = uvloop.run(main())
    finally:
        proxy_sock.close()
        peer.close()
    assert got == [b"after"]
    # The loop drained the stamp (else it would poll as an error for ever) and keeps it for
    # the send that asked (netem.send_path.SendPath.send looks there).
    assert count == 1 and list(stray) == [fd] and stray[fd] > 0


def test_busy_polling_reads_without_the_loops_wake_up_and_stops_after_its_window():
    proxy_sock, peer = _pair()
    got: list[bytes] = []

    async def main() -> tuple[bool, bool]:
        watch = ReadWatch(asyncio.get_running_loop(), RateLimitedLog(log), busy_poll_ns=30 * MS)
        watch.watch(proxy_sock, lambda: got.append(proxy_sock.recv(64)))
        peer.sendto(b"first", proxy_sock.getsockname())
        await _until(lambda: len(got) == 1)
        polling = watch._busy  # the first datagram starts the window
        for i in range(5):  # each one within the window extends it
            peer.sendto(b"next%d" % i, proxy_sock.getsockname())
            await _until(lambda n=i + 2: len(got) == n)
        await asyncio.sleep(0.1)  # > 30 ms without a datagram
        stopped = not watch._busy
        watch.close()
        return polling, stopped

    try:
        polling, stopped = uvloop.run(main())
    finally:
        proxy_sock.close()
        peer.close()
    assert got == [b"first"] + [b"next%d" % i for i in range(5)]
    assert polling and stopped
