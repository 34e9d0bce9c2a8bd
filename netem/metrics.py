"""Prometheus metrics of the proxies, and a minimal `/metrics` server for any collector.

The metrics are read from the proxies' own counters at scrape time (a custom collector),
so a scrape and `GET /stats` taken together report the same numbers. Names follow the
Prometheus conventions: base units (seconds), `_total` counters, a histogram in seconds.

    wiremote_proxy_received_datagrams_total{proxy,direction}
    wiremote_proxy_datagrams_total{proxy,direction,outcome}
        outcome: forwarded (copies sent, duplicates included), duplicated, corrupted,
        reordered, late (sent more than netem.proxy.LATE_BOUND_MS, 1 ms, after its due time:
        the proxy fell behind), and each drop reason: lost (the profile's loss), dropped_limit (queue
        limit), socket_overflow (dropped by the kernel at the proxy's full receive
        queue, before the proxy could read them), and dropped_<reason> for the others
        (oversize, send_buffer_full, send_error, upstream_unreachable, ...). They are not exclusive: a
        duplicated or corrupted copy is also forwarded.
    wiremote_proxy_delay_seconds{proxy,direction}     histogram of the realised delay
    wiremote_proxy_queue_depth{proxy,direction}       copies scheduled and not yet sent
    wiremote_proxy_release_lateness_max_seconds{proxy,direction}
    wiremote_proxy_mappings{proxy}                    client mappings open
    wiremote_proxy_release_errors_total{proxy}

The delay histogram's buckets are the proxy's fixed bins (`DELAY_BIN_EDGES_MS`), whose bounds
are `netem.buckets.DELAY_BUCKETS_S`: geometric, 16 per doubling from 62.5 µs to 4.096 s, so
that `histogram_quantile` is within 5% of the true quantile (the reasoning is in netem.buckets).
A bin holds delays in [edge, next edge), so a delay exactly on an edge counts in the bucket
above it, where Prometheus's `le` would put it below; with delays measured in nanoseconds the
difference is immaterial. Each direction's histogram is 258 samples (about 25 kB of the text).

prometheus-client is optional (`pip install prometheus-client`; in wiremote, its `metrics`
extra): `available()` says whether it is installed, and nothing here imports it before it is
needed.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import itertools
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

from netem.buckets import DELAY_BUCKETS_S, le
from netem.http import REQUEST_TIMEOUT_S, HttpError, HttpServer, browser_mark, http_response, read_request
from netem.proxy import Address

log = logging.getLogger(__name__)

MISSING = "prometheus-client is not installed (pip install prometheus-client)"
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"  # Prometheus's text exposition format

# The delay histogram's `le` texts, made once; the proxy's bins are [0, first), then one per bound.
DELAY_LABELS = tuple(le(bound) for bound in DELAY_BUCKETS_S)
# Drop reasons under the names the outcome label gives them; the others become dropped_<reason>.
OUTCOME_OF_DROP = {"loss": "lost", "limit": "dropped_limit", "socket_overflow": "socket_overflow"}


def available() -> bool:
    """Whether prometheus-client can be imported."""
    return importlib.util.find_spec("prometheus_client") is not None


def exposition(collect: Callable[[], Iterable[Any]]) -> bytes:
    """The text exposition of the metric families that `collect()` yields."""
    from prometheus_client import CollectorRegistry, generate_latest

    class _Collector:
        def collect(self) -> Iterable[Any]:
            return collect()

    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Collector())
    data: bytes = generate_latest(registry)
    return data


def proxy_families(stats_by_name: Mapping[str, dict[str, Any]]) -> Iterator[Any]:
    """The metric families of proxies from their statistics (UdpProxy.stats(), by name): read
    where the proxies run, so that the text can be made on another thread."""
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

    labels = ["proxy", "direction"]
    received = CounterMetricFamily(
        "wiremote_proxy_received_datagrams", "Datagrams that reached the proxy, per direction", labels=labels
    )
    outcomes = CounterMetricFamily(
        "wiremote_proxy_datagrams",
        "Datagrams per outcome (not exclusive: duplicated and corrupted copies are also forwarded)",
        labels=[*labels, "outcome"],
    )
    delay = HistogramMetricFamily(
        "wiremote_proxy_delay_seconds", "Realised delay of each copy sent (release - arrival)", labels=labels
    )
    depth = GaugeMetricFamily(
        "wiremote_proxy_queue_depth", "Copies scheduled and not yet sent", labels=labels
    )
    lateness = GaugeMetricFamily(
        "wiremote_proxy_release_lateness_max_seconds",
        "Largest lateness of a release after its due time",
        labels=labels,
    )
    mappings = GaugeMetricFamily("wiremote_proxy_mappings", "Client mappings open", labels=["proxy"])
    errors = CounterMetricFamily(
        "wiremote_proxy_release_errors", "Errors of the release thread", labels=["proxy"]
    )
    for name, stats in sorted(stats_by_name.items()):
        mappings.add_metric([name], stats["mappings"])
        errors.add_metric([name], stats["release_errors"])
        for direction in ("up", "down"):
            s = stats[direction]
            key = [name, direction]
            received.add_metric(key, s["received"])
            for outcome, value in (
                ("forwarded", s["sent"]),
                ("duplicated", s["duplicated"]),
                ("corrupted", s["corrupted"]),
                ("reordered", s["reordered"]),
                ("late", s["late"]),
            ):
                outcomes.add_metric([*key, outcome], value)
            for reason, value in sorted(s["dropped"].items()):
                outcomes.add_metric([*key, OUTCOME_OF_DROP.get(reason, f"dropped_{reason}")], value)
            depth.add_metric(key, s["queue_depth"])
            lateness.add_metric(key, s["lateness_ms"]["max"] / 1e3)
            counts = s["delay_histogram_ms"]["counts"]  # a bin per bound, then the open-ended one
            delay.add_metric(key, cumulative_buckets(DELAY_LABELS, counts), sum_value=s["delay_sum_ms"] / 1e3)
    yield from (received, outcomes, delay, depth, lateness, mappings, errors)


def cumulative_buckets(labels: Sequence[str], counts: Sequence[int]) -> list[tuple[str, int]]:
    """A histogram's (le, cumulative count) pairs from per-bin counts: a bin per bound in `labels`
    (the `le` texts), then the open-ended one, which the +Inf bucket adds."""
    if len(counts) != len(labels) + 1:
        raise ValueError(f"{len(counts)} bins for {len(labels)} bounds: expected one more bin")
    buckets = list(zip(labels, itertools.accumulate(counts[:-1]), strict=True))
    buckets.append(("+Inf", sum(counts)))
    return buckets


class MetricsServer(HttpServer):
    """`GET /metrics` (and nothing else) over HTTP/1.1 on asyncio streams, one request per connection.

    `render()` returns the exposition; it runs on the event loop thread. Requests are read with
    the control API's bounds (`netem.http.read_request`), so a bad one gets a 4xx.
    """

    def __init__(self, address: Address, render: Callable[[], bytes]):
        super().__init__(address, "metrics")
        self.render = render
        self.scrapes = 0

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:

        try:
            try:
                method, path, headers, _ = await asyncio.wait_for(read_request(reader), REQUEST_TIMEOUT_S)
                mark = browser_mark(headers)
                if mark is not None:  # a web page's request: the counters are not its to read
                    raise HttpError(403, f"refused: {mark}; the metrics answer no web browser")
                if path.split("?", 1)[0] != "/metrics":
                    raise HttpError(404, "only /metrics here")
                if method != "GET":
                    raise HttpError(405, "use GET")
                self.scrapes += 1
                data = http_response(200, self.render(), CONTENT_TYPE)
            except HttpError as exc:
                data = http_response(exc.status, {"error": str(exc)})
            except TimeoutError:
                data = http_response(408, {"error": "request not complete in time"})
            except Exception as exc:  # a bug must not stop the service
                log.error("metrics request failed: %s: %s", type(exc).__name__, exc)
                data = http_response(500, {"error": f"internal error: {type(exc).__name__}"})
            writer.write(data)
            await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()
