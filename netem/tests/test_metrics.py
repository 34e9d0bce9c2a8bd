"""The proxy's /metrics (Prometheus text format) against its /stats, on a running proxy."""

from __future__ import annotations

import contextlib
import http.client
import time

import pytest

from netem.buckets import DELAY_BUCKETS_S, le
from netem.proxy import DELAY_BIN_EDGES_MS
from netem.tests.test_proxy import LOCALHOST, ProxyProcess, Reflector, client_socket

parser = pytest.importorskip("prometheus_client.parser")
pytestmark = pytest.mark.realtime


def scrape(port: int, headers: dict | None = None) -> tuple[int, str, dict]:
    """GET /metrics: (status, content type, {(name, labels...): value} of every sample)."""
    conn = http.client.HTTPConnection(LOCALHOST, port, timeout=5)
    try:
        conn.request("GET", "/metrics", headers=headers or {})
        response = conn.getresponse()
        text = response.read().decode()
    finally:
        conn.close()
    if response.status != 200:
        return response.status, response.getheader("Content-Type", ""), {}
    samples = {}
    for family in parser.text_string_to_metric_families(text):
        for s in family.samples:
            samples[(s.name, *sorted(s.labels.items()))] = s.value
    return response.status, response.getheader("Content-Type", ""), samples


def test_metrics_during_a_run_and_equal_to_stats_at_the_end():
    profile = "delay 3ms 1ms loss 20% duplicate 10% corrupt 5%"
    with (
        Reflector() as upstream,
        ProxyProcess(upstream.port, "--netem", profile, "--netem-down", "delay 1ms", "--seed", "3") as proxy,
    ):
        mid = {}
        with contextlib.closing(client_socket()) as sock:
            # Plain datagrams, replies ignored: a corrupted copy must not break the sender.
            for seq in range(300):
                sock.sendto(seq.to_bytes(4, "big") * 16, (LOCALHOST, proxy.port))
                if seq == 150:
                    mid.update(scrape(proxy.control_port)[2])
                time.sleep(0.002)
            time.sleep(0.5)  # every copy released both ways: queue depth 0
        status, content_type, m = scrape(proxy.control_port)
        stats = proxy.stats()

    assert status == 200 and content_type.startswith("text/plain; version=0.0.4")
    up = ("proxy", "proxy"), ("direction", "up")

    def value(name, *labels, direction="up"):
        return m[(name, *sorted([("proxy", "proxy"), ("direction", direction), *labels]))]

    # Scraped mid-run: counting, and not yet at the end.
    assert 0 < mid[("wiremote_proxy_received_datagrams_total", *sorted(up))] < 300
    for direction in ("up", "down"):
        s = stats[direction]
        assert value("wiremote_proxy_received_datagrams_total", direction=direction) == s["received"]
        outcomes = (
            ("forwarded", "sent"),
            ("duplicated", "duplicated"),
            ("corrupted", "corrupted"),
            ("late", "late"),
        )
        for outcome, key in outcomes:
            assert (
                value("wiremote_proxy_datagrams_total", ("outcome", outcome), direction=direction) == s[key]
            )
        assert value("wiremote_proxy_queue_depth", direction=direction) == s["queue_depth"] == 0
        assert value("wiremote_proxy_delay_seconds_count", direction=direction) == s["sent"]
        assert value("wiremote_proxy_delay_seconds_sum", direction=direction) == pytest.approx(
            s["delay_sum_ms"] / 1e3
        )
        # Every bucket: the /stats bins below its bound ([0, 62.5 µs), then one per bound).
        counts = s["delay_histogram_ms"]["counts"]
        assert s["delay_histogram_ms"]["edges"] == list(DELAY_BIN_EDGES_MS)
        for i, bound in enumerate(DELAY_BUCKETS_S):
            bucket = value("wiremote_proxy_delay_seconds_bucket", ("le", le(bound)), direction=direction)
            assert bucket == sum(counts[: i + 1]), bound
        assert value("wiremote_proxy_delay_seconds_bucket", ("le", "+Inf"), direction=direction) == s["sent"]
        assert value("wiremote_proxy_delay_seconds_bucket", ("le", "0.004"), direction=direction) == sum(
            n for edge, n in zip(DELAY_BIN_EDGES_MS, counts, strict=True) if edge < 4
        )
    assert stats["up"]["received"] == 300
    assert value("wiremote_proxy_datagrams_total", ("outcome", "lost")) == stats["up"]["dropped"]["loss"] > 0
    assert stats["up"]["duplicated"] > 0 and stats["up"]["corrupted"] > 0


def test_metrics_need_the_token_when_the_api_has_one(tmp_path):
    token = "t" * 32
    path = tmp_path / "token"
    path.write_text(token)
    with Reflector() as upstream, ProxyProcess(upstream.port, "--control-token-file", str(path)) as proxy:
        assert scrape(proxy.control_port)[0] == 401
        status, _, samples = scrape(proxy.control_port, {"Authorization": f"Bearer {token}"})
    assert status == 200 and samples
