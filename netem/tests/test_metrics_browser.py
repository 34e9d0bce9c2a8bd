"""The metrics endpoint (netem.metrics.MetricsServer, what `--metrics-base-port` serves) answers
no web page, as the control API does not: a request that shows a browser is a 403."""

from __future__ import annotations

import asyncio

import pytest

from netem.metrics import MetricsServer
from netem.proxy import Address
from netem.tests.test_control_safety import _request


def _scrape(headers: dict) -> tuple[int, bytes]:
    """(status, body) of one GET /metrics with `headers`."""

    async def main():
        server = MetricsServer(Address("127.0.0.1", 0), lambda: b"netem_up 1\n")
        await server.start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.bound_address.port)
            writer.write(_request("GET", "/metrics", "", headers))
            await writer.drain()
            reply = await asyncio.wait_for(reader.read(), 5)
            writer.close()
            head, _, body = reply.partition(b"\r\n\r\n")
            return int(head.split()[1]), body
        finally:
            await server.stop()

    return asyncio.run(main())


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Sec-Fetch-Site": "cross-site"},
        {"User-Agent": "Mozilla/5.0 (X11; Linux x86_64)"},
    ],
)
def test_a_browsers_request_is_refused(headers):
    status, body = _scrape(headers)
    assert status == 403 and b"browser" in body


def test_a_scraper_is_served():
    status, body = _scrape({"User-Agent": "Prometheus/2.42.0", "Accept": "text/plain"})
    assert status == 200 and body == b"netem_up 1\n"
