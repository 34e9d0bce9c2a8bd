"""A 2 s camera outage in real time: the sensing watchdog stops the robot instead of letting it
drive blind on the last observation, and control resumes soon after the camera is back."""

from __future__ import annotations

import pytest

from services.soak import Schedule, soak
from wiremote.config.resolution import resolve

DURATION_S = 20
OUTAGE = {"name": "camera outage 2 s", "kind": "kill", "node": "camera", "at_s": 10, "for_s": 2}

pytestmark = [pytest.mark.realtime, pytest.mark.slow]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    config = resolve(None, [], duration_s=DURATION_S)
    schedule = Schedule.from_tree({"fault": [OUTAGE]}, DURATION_S)
    return soak(config, schedule, tmp_path_factory.mktemp("soak-sensing"))


def test_a_camera_outage_stops_the_robot_and_control_resumes_within_a_second(report):
    assert not report["unexpected_exits"]
    baseline, outage = report["phases"]
    assert baseline["name"] == "baseline" and outage["fault"]["node"] == "camera"
    # The controller decides the wheels (the default architecture): its watchdog stops them once.
    assert baseline["sensing_stops"] == 0
    assert outage["sensing_stops"] >= 1
    assert outage["sensing_resume_s"] is not None and outage["sensing_resume_s"] < 1.0, outage
    # Stopped, the robot stays where the last observation saw it: no blind deviation, during
    # the outage or after it (the phase runs to the end of the run).
    assert outage["deviation_mm"]["max"] < 2 * baseline["deviation_mm"]["p95"], (baseline, outage)
    assert outage["recovered"], outage
