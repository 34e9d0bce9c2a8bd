"""Clock synchronisation's bookkeeping: a request waits for its reply as long as a sync
exchange lives (SYNC_LIFESPAN_NS), whatever the interval and the round trip."""

from __future__ import annotations

import wiremote.sim.simulator as simulator
from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.nodes.messages import SYNC_LIFESPAN_NS


def _summary(*overrides: str) -> dict:
    config = resolve(overrides=[*overrides, "warmup_s=1"], duration_s=8.0)
    return sim_summary(simulator.simulate(config))


def test_a_fast_sync_interval_below_the_round_trip_over_16_still_syncs():
    """10 ms between requests and the camera link's 266 ms round trip: 16 kept requests all
    expired before their replies came ("unexpected"), the controller never knew the camera's
    clock and sent no stage message (progress 0)."""
    summary = _summary("sync.fast_interval_ms=10")
    assert summary["rejected"].get("unexpected", 0) == 0
    assert summary["progress"]["ratio"] > 0.95  # the default interval gives 0.99 here


def test_requests_without_replies_are_kept_one_lifespan_and_no_longer():
    """A peer that never answers: what waits is one lifespan's worth of requests, not more."""
    from wiremote.config import build

    config = resolve()
    controller = build.controller_node(config, 0)  # it syncs with the camera and the robot
    interval_ns = int(config["sync.fast_interval_ms"] * 1e6)
    now = 0
    for _ in range(200):  # 10 s at 50 ms: five lifespans
        controller.handle_timer(now)
        controller.take_outgoing()
        now = controller.next_timer_ns()
    pending = controller._sync_requests["camera"]
    assert len(pending) == SYNC_LIFESPAN_NS // interval_ns + 1
    assert now - min(pending.values()) <= SYNC_LIFESPAN_NS + interval_ns
