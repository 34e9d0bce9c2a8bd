"""A send strategy through the real proxy: the whole system on loopback with a D/M/1 wireless hop."""

import pytest

from tests.nodes.test_strategies import optimum

pytestmark = pytest.mark.realtime

CONGESTED = [
    'links.controller_robot="service exp 8ms"',
    'links.robot_controller="delay 3ms 1ms order fifo"',
]


def test_optimal_sender_beats_fixed_and_nears_the_optimum_through_the_proxy(run_system):
    _, cost_opt = optimum("exp", 8.0, 0.0)  # D/M/1: T* = 13.4 ms, period + delay 25.2 ms
    fixed, _ = run_system([*CONGESTED, "sender.strategy=fixed"], duration_s=15.0, name="fixed")
    optimal, _ = run_system([*CONGESTED, "sender.strategy=optimal"], duration_s=15.0, name="optimal")
    f, o = fixed["sender"], optimal["sender"]
    print(f"fixed: {f}\noptimal: {o}\noptimum period+delay {cost_opt:.1f} ms")
    # Whole-run means, the start-up search included; delays are clock-synchronised estimates.
    # (The fixed sender's mean period is not asserted: a host that stalls the process for
    # longer than a period makes it skip slots — measured 10.4 to 11.7 ms here.) It moved off
    # the queue-building 10 ms towards T*: a whole-run mean of 10.7 ms was seen once (the search
    # spends its first seconds at and below 10 ms), so that mean is compared with the fixed
    # sender's, and the cost says how far it got.
    assert o["mean_period_ms"] > f["mean_period_ms"]
    assert o["period_plus_delay_ms"] < f["period_plus_delay_ms"]
    assert o["period_plus_delay_ms"] == pytest.approx(cost_opt, rel=0.35)  # measured +15%
    # Its longest period (sender.max_period_ms, 50 ms) is a quarter of the watchdog's 200 ms;
    # a stop here means the host stalled a process for that long (seen once in many runs).
    assert optimal["robot"]["watchdog_stops"] <= 1
