"""The summary's sensing block and its table line, from hand-written SensingWatchdog events."""

from __future__ import annotations

from wiremote.analysis.metrics import sensing_summary
from wiremote.analysis.summary import sensing_line
from wiremote.nodes import events as ev

MS = 1_000_000


def test_stops_and_the_longest_stop_that_ended():
    events = [
        ev.SensingWatchdog(1000 * MS, 1, 251 * MS),
        ev.SensingWatchdog(1400 * MS, 0, 140 * MS),  # 400 ms stopped
        ev.Tick(1500 * MS, 0, 0.0, 0.0),  # not the watchdog's: ignored
        ev.SensingWatchdog(2000 * MS, 1, 255 * MS),
        ev.SensingWatchdog(2100 * MS, 0, 133 * MS),  # 100 ms
        ev.SensingWatchdog(3000 * MS, 1, 252 * MS),  # still stopped at the end: not a completed stop
    ]
    s = sensing_summary("controller", 250.0, events)
    assert s == {"node": "controller", "max_observation_age_ms": 250.0, "stops": 3, "longest_stop_ms": 400.0}
    assert sensing_line(s) == "sensing watchdog   controller: stop beyond 250 ms, stops 3, longest 400 ms"


def test_no_stop_an_off_watchdog_and_an_old_summary():
    s = sensing_summary("robot", 0.0, [])
    assert s == {"node": "robot", "max_observation_age_ms": 0.0, "stops": 0, "longest_stop_ms": None}
    assert sensing_line(s) == "sensing watchdog   robot: off, stops 0"
    assert sensing_line(None) == "sensing watchdog   —"  # a result.json written before the block
