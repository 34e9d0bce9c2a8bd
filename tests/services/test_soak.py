"""A 60-second soak with the default schedule: every kind of fault, then the system must recover."""

from __future__ import annotations

from pathlib import Path

import pytest

from wiremote.config.resolution import resolve
from wiremote.services.soak import Schedule, soak

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 60

pytestmark = [pytest.mark.realtime, pytest.mark.slow]


def _phases(report, kind):
    return [p for p in report["phases"] if p["fault"] and p["fault"]["kind"] == kind]


def test_the_default_soak_recovers_from_every_fault_and_loses_only_what_the_links_dropped(tmp_path):
    # One test for the one soak run (not four sharing a module's): a rerun after a host stall
    # then gets a fresh run instead of the failed one's report. Every check is made and the
    # failures are reported together.
    config = resolve(None, [], duration_s=DURATION_S)
    schedule = Schedule.load(str(ROOT / "wiremote" / "services" / "soak-default.toml"), DURATION_S)
    report = soak(config, schedule, tmp_path / "soak")
    failures = []
    for check in (_link_faults_recovered, _losses_are_the_links_drops, _memory_flat, _restarts_recovered):
        try:
            check(report)
        except AssertionError as exc:
            failures.append(f"{check.__name__}: {exc}")
    assert not failures, "\n".join(failures)


def _link_faults_recovered(report):
    assert not report["unexpected_exits"], report["unexpected_exits"]
    links = _phases(report, "link")
    assert {p["fault"]["netem"].split()[0] for p in links} == {"delay", "loss"}
    for p in links:
        assert p["recovered"], p
        assert p["recovery_s"] < 3.0, p
    baseline = report["phases"][0]
    # At most one stop without a fault: a host stall of 200 ms (seen on this shared VM).
    assert baseline["deviation_mm"]["p95"] < 40.0 and baseline["watchdog_stops"] <= 1, baseline


def _losses_are_the_links_drops(report):
    by_name = {p["name"]: p for p in report["phases"]}
    burst = by_name["loss burst 30%"]["links"]["controller_robot"]
    # 30 % of the stream for 4 s, every drop the proxy's; nothing else lost on the link.
    assert 0.15 * burst["sent"] < burst["proxy_dropped"] < 0.45 * burst["sent"], burst
    assert burst["lost"] == burst["proxy_dropped"], burst
    partition = by_name["partition 2 s"]
    assert partition["watchdog_stops"] >= 1  # the robot stops by itself without commands
    assert (
        partition["links"]["controller_robot"]["lost"]
        >= partition["links"]["controller_robot"]["proxy_dropped"]
        > 0
    ), partition["links"]
    assert by_name["baseline"]["links"]["controller_robot"]["lost"] == 0, by_name["baseline"]["links"]


def _memory_flat(report):
    assert set(report["memory_growth"]) >= {"robot", "controller", "camera"}
    for proc, g in report["memory_growth"].items():
        assert abs(g["growth_mb"]) < 5.0, (proc, g)


def _restarts_recovered(report):
    for p in _phases(report, "kill"):
        assert p["recovered"], p


def test_the_default_schedule_is_installed_with_the_package_and_loads():
    """`wiremote soak` without --schedule reads the schedule shipped inside the package (it
    pointed at a path that exists in no install), and a wheel carries it."""
    from wiremote.services import soak as soak_module

    assert soak_module.DEFAULT_SCHEDULE.is_file()
    assert len(Schedule.load(str(soak_module.DEFAULT_SCHEDULE), 600.0).faults) > 10
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert '"wiremote.services" = ["soak-default.toml"]' in pyproject
