"""Every config check runs at resolve time: per key, across keys, and by building the run.

A bad value must give one line on stderr naming its key, exit status 2, no
traceback, and nothing run.
"""

import json
import subprocess
import sys
import time

import pytest

from wiremote.cli.main import main
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.config.schema import SCHEMA, ConfigError

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
OPTIMAL_TOO_SLOW = ["--set", "sender.strategy=optimal", "--set", "sender.max_period_ms=150"]

# (extra arguments of `wiremote sim`, the key the one line must name)
BAD = [
    (OPTIMAL_TOO_SLOW, "sender.max_period_ms"),
    (["--set", "sender.strategy=acp", "--set", "sender.max_period_ms=120"], "sender.max_period_ms"),
    (["--set", "sender.strategy=optimal", "--set", "sender.min_period_ms=60"], "sender.min_period_ms"),
    (
        ["--set", "sender.strategy=acp", "--set", "sender.min_period_ms=40"]
        + ["--set", "sender.max_period_ms=20"],
        "sender.min_period_ms",
    ),
    # The robot's status must reach the controller at least twice per watchdog timeout.
    (["--set", "status_sender.period_ms=150"], "status_sender.period_ms"),
    (
        ["--set", "status_sender.strategy=optimal", "--set", "status_sender.max_period_ms=101"],
        "status_sender.max_period_ms",
    ),
    (
        ["--set", "status_sender.strategy=acp", "--set", "status_sender.min_period_ms=60"],
        "status_sender.min_period_ms",
    ),
    (["--set", "status_sender.strategy=tick"], "status_sender.strategy"),
    (["--set", "trajectory.size_mm=1e308"], "trajectory.size_mm"),
    (
        ["--set", "trajectory.kind=polyline", "--set", "trajectory.waypoints_mm=[[0, 0], [1e308, 0]]"],
        "trajectory.waypoints_mm",
    ),
    (["--set", "trajectory.kind=csv", "--set", "trajectory.file=/nonexistent/path.csv"], "trajectory.file"),
    (["--set", "learner.interval_s=1e300"], "learner.interval_s"),
    (["--set", "sync.interval_ms=1e308"], "sync.interval_ms"),
    (["--set", "sync.fast_interval_ms=1e308"], "sync.fast_interval_ms"),
    (["--set", "controller.predicted_delay_ms=1e308"], "controller.predicted_delay_ms"),
    (["--set", "duration_s=1e300"], "duration_s"),
    (["--set", "warmup_s=40"], "warmup_s"),
    (["--set", "slip.interval_s=1e-300"], "slip.interval_s"),
    (["--set", "slip.edges_mm_s=[1e308]"], "slip.edges_mm_s"),
    (["--set", "slip.world_mean_mm_s=[-1e308, 0]"], "slip.world_mean_mm_s"),
    (["--set", "camera.fps=1e-300"], "camera.fps"),
    (["--set", "robot.command_timeout_ms=1e308"], "robot.command_timeout_ms"),
    (["--set", "robot.alpha_mm_s=1e308"], "robot.alpha_mm_s"),
    (["--set", "control.lookahead_mm=1e308"], "control.lookahead_mm"),
    (["--set", "sender.optimal.max_probe_ms=1e308"], "sender.optimal.max_probe_ms"),
    (["--set", "sender.acp.min_epoch_ms=1e308"], "sender.acp.min_epoch_ms"),
    (["--set", "sender.acp.step_backlog=1e308"], "sender.acp.step_backlog"),
    (["--set", "learner.prior_weight=1e308"], "learner.prior_weight"),
    (["--set", "seed=1e30"], "seed"),
    (["--set", "links.controller_robot=delay 1e300ms"], "links.controller_robot"),
    (["--set", "links.controller_robot=delay 5ms 1e300ms"], "links.controller_robot"),
    (["--set", "links.robot_controller=rate 0.001bit"], "links.robot_controller"),
    (["--set", "links.camera_controller=limit 99999999999999"], "links.camera_controller"),
    (["--set", "links.controller_robot=service exp 1e300ms"], "links.controller_robot"),
    (["--set", "links.controller_robot=rate 1mbit 99999999999"], "links.controller_robot"),
]


@pytest.mark.parametrize("args, key", BAD, ids=[key + ":" + args[-1][:30] for args, key in BAD])
def test_bad_value_is_one_line_naming_the_key_and_status_2(args, key, capsys, monkeypatch):
    def must_not_run(*a, **k):
        raise AssertionError("the simulation started")

    monkeypatch.setattr("wiremote.sim.simulator.simulate", must_not_run)
    assert main(["sim", "--json", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"wiremote: config: {key}: expected"), lines[0]
    assert "Traceback" not in captured.err


def test_every_numeric_key_has_a_finite_range():
    for key, spec in SCHEMA.items():
        bound = getattr(spec.check, "range", None)
        if bound is not None:
            assert bound.startswith("in "), f"{key}: {bound} has no upper bound"


def test_valid_edges_of_the_ranges_still_resolve():
    config = resolve(
        overrides=[
            "sender.strategy=optimal",
            "sender.min_period_ms=100",
            "sender.max_period_ms=100",  # equal bounds, exactly half the watchdog
            "duration_s=86400",
            "slip.interval_s=0.001",
            "links.controller_robot=rate 1kbit limit 1000000",
        ]
    )
    assert config["duration_s"] == 86400.0 and config["sender.max_period_ms"] == 100.0
    # The status stream's bounds: exactly half the watchdog resolves.
    status = resolve(overrides=["status_sender.strategy=optimal", "status_sender.max_period_ms=100"])
    assert status["status_sender.max_period_ms"] == 100.0
    assert build.status_strategy(resolve(overrides=[])) is None  # default: a status every robot tick
    assert build.status_strategy(resolve(overrides=["status_sender.period_ms=20"])).period_ms == 20.0
    # A fixed sender ignores the variable strategies' bounds, as before.
    assert resolve(overrides=["sender.min_period_ms=60"])["sender.min_period_ms"] == 60.0


@pytest.mark.parametrize(
    "target, error, key",
    [
        ("make_strategy", ValueError("no strategy"), "sender.strategy"),
        ("TrajectorySpec", OverflowError("cannot convert float infinity to integer"), "trajectory.size_mm"),
        ("LinkModel", TypeError("bad profile"), "links.camera_controller"),
        ("WorldSlip", ValueError("no slip"), "slip.world_mean_mm_s"),
    ],
)
def test_a_failing_build_step_names_its_key(monkeypatch, target, error, key):
    """What no check catches still fails at resolve time, as a ConfigError of the step's key."""

    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr(build, target, fail)
    with pytest.raises(ConfigError) as caught:
        resolve()
    assert caught.value.key == key
    assert str(caught.value) == f"{key}: expected a value the run can be built from ({error})"


def _bad_exit(args: list[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    start = time.monotonic()
    result = subprocess.run([*WIREMOTE, *args], capture_output=True, text=True, timeout=timeout_s)
    elapsed_s = time.monotonic() - start
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith("wiremote: config: sender.max_period_ms: expected"), lines[0]
    assert elapsed_s < 10.0  # refused at once, not after a run
    return result


@pytest.mark.parametrize("command", ["run", "soak"])
def test_realtime_commands_refuse_before_starting(command, tmp_path):
    out = tmp_path / "run"
    _bad_exit([command, "--duration", "5", "--out", str(out), *OPTIMAL_TOO_SLOW])
    assert not out.exists()  # no run directory: nothing was started


def test_sweep_refuses_a_bad_grid_cell_before_any_run(tmp_path):
    out = tmp_path / "sweep"
    grid = ["--grid", "sender.max_period_ms=50,150", "--set", "sender.strategy=optimal"]
    _bad_exit(["sweep", *grid, "--duration", "5", "--repeats", "1", "--out", str(out), "--no-progress"])
    assert not (out / "results.csv").exists()


def test_report_refuses_a_bad_override(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["sim", "--duration", "2", "--set", "warmup_s=1", "--out", str(run), "--json"]) == 0
    json.loads(capsys.readouterr().out)
    before = sorted(p.name for p in run.iterdir())
    _bad_exit(["report", str(run), *OPTIMAL_TOO_SLOW])
    assert sorted(p.name for p in run.iterdir()) == before  # no plots written
