"""Shared simulated scenarios: an ideal world, the square with sharp corners, and a `sim` fixture."""

import pytest

from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.sim.simulator import simulate

IDEAL = [
    "links.camera_controller=delay 0ms",
    "links.controller_robot=delay 0ms",
    "slip.world_mean_mm_s=[0.0, 0.0]",
    "slip.world_sd_mm_s=[0.0, 0.0]",
    "slip.prior_mean_mm_s=[0.0, 0.0]",
    "camera.position_noise_mm=0",
    "camera.heading_noise_deg=0",
]

# A square with sharp corners: the robot rotates in place at each, where a
# mis-timed command costs most.
SQUARE = [
    "trajectory.kind=polyline",
    "trajectory.waypoints_mm=[[0, 0], [400, 0], [400, 400], [0, 400]]",
    "trajectory.closed=true",
    "control.lookahead_mm=15",
    "control.theta_threshold_deg=20",
]


def run_sim(*overrides: str, seed: int = 1, duration_s: float = 20.0) -> dict:
    return sim_summary(simulate(resolve(overrides=overrides, seed=seed, duration_s=duration_s)))


@pytest.fixture
def sim():
    return run_sim
