"""The simulator sizes datagrams only for links whose model uses sizes (`rate`, a slot's byte budget).

That shortcut is exact only while no other part of a link profile depends on the size:
these tests fail if one starts to.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import wiremote.sim.simulator as simulator
from netem import LinkModel, parse_profile
from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve

UNSIZED = [
    "delay 3ms 1ms order fifo",
    "delay 20ms 5ms 25% distribution normal loss gemodel 1% 10% limit 100",
    "delay 10ms 8ms distribution pareto loss 5% 25% duplicate 3% corrupt 2% reorder 10% 50% gap 3",
    "service exp 4ms limit 20 delay 2ms",
    "slot 5ms 9ms packets 3 delay 1ms",
    "loss state 1% 30% 5% 40% 1% corrupt 5%",
]
SIZED = ["rate 256kbit", "delay 5ms rate 1mbit 28 limit 50", "slot 5ms bytes 300"]


def verdicts(profile: str, sizes) -> list[tuple]:
    model = LinkModel(parse_profile(profile), np.random.default_rng(7))
    out = []
    for i, size in enumerate(sizes):
        v = model.submit(i * 4_000_000, int(size))
        out.append((v.dropped, tuple((r.at_ns, r.corrupt_bit is not None) for r in v.releases)))
    return out


SIZES = np.random.default_rng(1).integers(60, 1400, size=3000)


@pytest.mark.parametrize("profile", UNSIZED)
def test_links_without_rate_or_byte_slots_ignore_sizes(profile):
    assert not simulator._uses_sizes(parse_profile(profile))
    assert verdicts(profile, SIZES) == verdicts(profile, [simulator.UNSIZED_BYTES] * len(SIZES))


@pytest.mark.parametrize("profile", SIZED)
def test_links_with_rate_or_byte_slots_depend_on_sizes(profile):
    assert simulator._uses_sizes(parse_profile(profile))
    assert verdicts(profile, SIZES) != verdicts(profile, [simulator.UNSIZED_BYTES] * len(SIZES))


@pytest.mark.parametrize("architecture", ["controller", "robot"])
def test_a_run_is_the_same_with_every_datagram_sized(monkeypatch, architecture):
    config = resolve(overrides=[f"placement.architecture={architecture}", "warmup_s=1"], duration_s=5)
    shortcut = sim_summary(simulator.simulate(config))
    monkeypatch.setattr(simulator, "_uses_sizes", lambda profile: True)
    sized = sim_summary(simulator.simulate(config))
    shortcut.pop("wall_s"), sized.pop("wall_s")
    assert json.dumps(shortcut, sort_keys=True) == json.dumps(sized, sort_keys=True)
