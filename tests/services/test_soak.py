"""A 60-second soak with the default schedule: every kind of fault, then the system must recover."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.soak import Schedule, soak
from wiremote.config.resolution import resolve

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 60

pytestmark = [pytest.mark.realtime, pytest.mark.slow]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    config = resolve(None, [], duration_s=DURATION_S)
    schedule = Schedule.load(str(ROOT / "deploy" / "soak-default.toml"), DURATION_S)
    return soak(config, schedule, tmp_path_factory.mktemp("soak"))


def _phases(report, kind):
    return [p for p in report["phases"] if p["fault"] and p["fault"]["kind"] == kind]


def test_every_link_fault_is_recovered_from(report):
    assert not report["unexpected_exits"]
    links = _phases(report, "link")
    assert {p["fault"]["netem"].split()[0] for p in links} == {"delay", "loss"}
    for p in links:
        assert p["recovered"], p
        assert p["recovery_s"] < 3.0, p
    baseline = report["phases"][0]
    # At most one stop without a fault: a host stall of 200 ms (seen on this shared VM).
    assert baseline["deviation_mm"]["p95"] < 40.0 and baseline["watchdog_stops"] <= 1


def test_losses_are_what_the_links_dropped(report):
    by_name = {p["name"]: p for p in report["phases"]}
    burst = by_name["loss burst 30%"]["links"]["controller_robot"]
    # 30 % of the stream for 4 s, every drop the proxy's; nothing else lost on the link.
    assert 0.15 * burst["sent"] < burst["proxy_dropped"] < 0.45 * burst["sent"]
    assert burst["lost"] == burst["proxy_dropped"]
    partition = by_name["partition 2 s"]
    assert partition["watchdog_stops"] >= 1  # the robot stops by itself without commands
    assert (
        partition["links"]["controller_robot"]["lost"]
        >= partition["links"]["controller_robot"]["proxy_dropped"]
        > 0
    )
    assert by_name["baseline"]["links"]["controller_robot"]["lost"] == 0


def test_memory_stays_flat(report):
    assert set(report["memory_growth"]) >= {"robot", "controller", "camera"}
    for proc, g in report["memory_growth"].items():
        assert abs(g["growth_mb"]) < 5.0, (proc, g)


def test_every_restart_is_recovered_from(report):
    for p in _phases(report, "kill"):
        assert p["recovered"], p
