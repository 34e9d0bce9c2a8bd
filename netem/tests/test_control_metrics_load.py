"""Scrapes of a control API hosting many proxies: one exposition made at a time, off the
event loop, and shared by the scrapes that wait for it, so the API answers meanwhile."""

from __future__ import annotations

import http.client
import json
import threading
import time

import pytest

from netem import metrics
from netem.tests.test_proxy import LOCALHOST, ProxyProcess, Reflector

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(not metrics.available(), reason=metrics.MISSING),
]

PROXIES = 16  # ~0.7 MB of exposition: 257 delay buckets a direction
SCRAPES = 32  # at once, below the API's 64 connections


def _request(port: int, method: str, path: str, body: dict | None = None) -> tuple[int, bytes]:
    connection = http.client.HTTPConnection(LOCALHOST, port, timeout=60)
    try:
        data = None if body is None else json.dumps(body)
        connection.request(method, path, body=data, headers={"Content-Type": "application/json"})
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


def test_concurrent_scrapes_share_one_exposition_and_the_api_answers_meanwhile():
    with Reflector() as upstream, ProxyProcess(upstream.port) as server:
        for i in range(PROXIES):
            status, _ = _request(
                server.control_port,
                "POST",
                "/proxies",
                {"name": f"p{i}", "listen": f"{LOCALHOST}:0", "upstream": f"{LOCALHOST}:{upstream.port}"},
            )
            assert status == 201
        results: list[tuple[int, bytes]] = []

        def scrape() -> None:
            results.append(_request(server.control_port, "GET", "/metrics"))

        scrapers = [threading.Thread(target=scrape) for _ in range(SCRAPES)]
        for thread in scrapers:
            thread.start()
        time.sleep(0.05)  # the exposition is being made
        start = time.monotonic()
        status, _ = _request(server.control_port, "GET", "/version")
        version_s = time.monotonic() - start
        for thread in scrapers:
            thread.join(timeout=60)
        assert server.stop() == 0, server.stderr
    assert status == 200 and [s for s, _ in results] == [200] * SCRAPES
    # One exposition for all of them (made once, shared): the same text, every proxy in it.
    assert len({body for _, body in results}) == 1
    assert all(f'proxy="p{i}"'.encode() in results[0][1] for i in range(PROXIES))
    print(
        f"/version answered in {version_s * 1e3:.0f} ms while {SCRAPES} scrapes of {PROXIES} proxies waited"
    )
    # Before: every scrape made its own exposition on the event loop, one after another, and
    # /version waited for all of them (~3 s here).
    assert version_s < 1.0
