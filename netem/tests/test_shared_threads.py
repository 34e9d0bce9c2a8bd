"""The proxies a control server creates share one read and one release thread: their number
does not grow with the proxies, and each still forwards (and delays) its own traffic."""

from __future__ import annotations

import http.client
import json
import os
import socket
import time

import pytest

from netem.tests.test_proxy import LOCALHOST, ProxyProcess, Reflector

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc"),
]


def _request(port: int, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
    connection = http.client.HTTPConnection(LOCALHOST, port, timeout=30)
    try:
        data = None if body is None else json.dumps(body)
        connection.request(method, path, body=data, headers={"Content-Type": "application/json"})
        response = connection.getresponse()
        text = response.read()
        return response.status, json.loads(text) if text else {}
    finally:
        connection.close()


def _round_trip_ms(port: int, count: int = 20) -> list[float]:
    """Round trips of `count` datagrams through the proxy at `port` (ms; inf where none came)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(1.0)
        out = []
        for i in range(count):
            start = time.monotonic()
            sock.sendto(i.to_bytes(4, "big"), (LOCALHOST, port))
            try:
                while int.from_bytes(sock.recv(64)[:4], "big") != i:
                    pass
                out.append((time.monotonic() - start) * 1e3)
            except TimeoutError:
                out.append(float("inf"))
        return out


def test_created_proxies_share_two_threads_and_each_forwards_its_own_traffic():
    with Reflector() as upstream, ProxyProcess(upstream.port) as server:
        control = server.control_port

        def threads() -> int:
            return len(os.listdir(f"/proc/{server.proc.pid}/task"))

        def create(name: str, latency_ms: int) -> int:
            body = {"name": name, "listen": f"{LOCALHOST}:0", "upstream": f"{LOCALHOST}:{upstream.port}"}
            status, proxy = _request(control, "POST", "/proxies", body)
            assert status == 201, proxy
            toxic = {"type": "latency", "stream": "upstream", "attributes": {"latency": latency_ms}}
            assert _request(control, "POST", f"/proxies/{name}/toxics", toxic)[0] in (200, 201)
            return int(proxy["listen"].rpartition(":")[2])

        first = create("p0", 20)
        with_one = threads()
        ports = [first] + [create(f"p{i}", 5 * i) for i in range(1, 32)]
        with_32 = threads()
        # Each forwards, delayed by its own toxic: p0 by 20 ms, p2 by 10 ms.
        slow, fast = min(_round_trip_ms(ports[0])), min(_round_trip_ms(ports[2]))
        # One proxy deleted while another has copies due: the other's are still released.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(1.0)
            sock.sendto(b"\0\0\0\7", (LOCALHOST, ports[0]))
            assert _request(control, "DELETE", "/proxies/p1")[0] == 204
            echoed = sock.recv(64)
        after_delete = min(_round_trip_ms(ports[3]))
        assert server.stop() == 0, server.stderr
    print(
        f"threads: {with_one} with one proxy, {with_32} with 32; round trips p0 {slow:.1f}, p2 {fast:.1f} ms"
    )
    assert with_32 == with_one  # before: two more for every proxy (64 proxies: 134 threads)
    assert 20 <= slow < 60 and 10 <= fast < slow
    assert echoed == b"\0\0\0\7" and 15 <= after_delete < 60
