"""`late` in /stats and the metrics: the copies a proxy sent more than LATE_BOUND_MS after their due
time, so that a run beside other work says when its delays did not hold."""

import pytest

from netem.metrics import exposition, proxy_families
from netem.proxy import LATE_BOUND_MS, DirectionStats


def test_copies_sent_beyond_the_bound_are_counted_late():
    stats = DirectionStats()
    for seq, lateness_ms in enumerate((0.0, -0.02, 0.4, LATE_BOUND_MS, LATE_BOUND_MS + 0.001, 37.0)):
        stats.record_sent(seq, 20.0 + lateness_ms, lateness_ms)
    snapshot = stats.snapshot()
    assert snapshot["late"] == 2  # beyond the bound, strictly
    assert snapshot["lateness_ms"]["max"] == 37.0
    stats.reset()
    assert stats.snapshot()["late"] == 0


def test_the_metrics_count_them_as_the_late_outcome():
    pytest.importorskip("prometheus_client")
    from prometheus_client.parser import text_string_to_metric_families

    up, down = DirectionStats(), DirectionStats()
    for seq in range(3):
        up.record_sent(seq, 25.0, 5.0)  # 5 ms late: the proxy fell behind
    down.record_sent(0, 20.0, 0.01)
    stats = {"p": {"mappings": 1, "release_errors": 0, "up": up.snapshot(), "down": down.snapshot()}}
    text = exposition(lambda: proxy_families(stats)).decode()
    late = {
        sample.labels["direction"]: sample.value
        for family in text_string_to_metric_families(text)
        for sample in family.samples
        if sample.name == "wiremote_proxy_datagrams_total" and sample.labels.get("outcome") == "late"
    }
    assert late == {"up": 3.0, "down": 0.0}
