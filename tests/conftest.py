"""Suite-wide test policy."""

import pytest

from tests.scenarios import sim  # noqa: F401  (the `sim` fixture, for every test package)


def pytest_collection_modifyitems(items):
    # Real sockets and timers on a shared VM whose host deschedules its vCPUs for tens of
    # milliseconds (BENCHMARKS.md: a bare wait loop's p99 is 8-47 ms): a real-time test may
    # fail on a stall that is not ours. Two reruns tell the two apart — a bug fails all three.
    for item in items:
        if item.get_closest_marker("realtime") and not item.get_closest_marker("flaky"):
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))
