"""The `wiremote sim` command line: JSON output, run directories, and bad input."""

import csv
import json
import os
import subprocess
import sys
import tomllib

import pytest

from wiremote.cli.main import main

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]


def test_sim_json_has_the_documented_keys(capsys):
    assert main(["sim", "--duration", "5", "--json", "--set", "warmup_s=1"]) == 0
    out = json.loads(capsys.readouterr().out)  # one JSON object and nothing else
    for key in (
        "architecture",
        "duration_s",
        "wall_s",
        "deviation_mm",
        "links",
        "sender",
        "robot",
        "rejected",
    ):
        assert key in out
    assert set(out["deviation_mm"]) >= {"mean", "rms", "p95", "max"}
    assert set(out["links"]["controller_robot"]) >= {"delay_ms", "loss"}
    assert set(out["sender"]) >= {"strategy", "mean_period_ms", "period_plus_delay_ms"}
    assert set(out["robot"]["tick_lateness_ms"]) == {"p50", "p99", "max"}
    assert set(out["rejected"]) >= {"malformed", "auth", "replay", "stale"}
    assert out["duration_s"] == 5.0 and out["architecture"] == "controller"
    assert out["sender"]["mean_period_ms"] == pytest.approx(10.0, abs=0.01)
    assert set(out["progress"]) >= {"distance_mm", "rate_mm_s", "laps", "ratio", "flagged"}
    stream_keys = {"sent", "delivered", "lost", "mean_interval_ms", "mean_delay_ms", "mean_age_ms"}
    for name in ("stage", "status"):
        assert set(out["streams"][name]) >= stream_keys | {"mean_peak_age_ms", "period_plus_delay_ms"}


def test_sim_writes_a_readable_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["sim", "--duration", "4", "--set", "warmup_s=1", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    config = tomllib.loads((out / "config.toml").read_text())
    assert config["duration_s"] == 4.0 and config["placement"]["architecture"] == "controller"
    with open(out / "ground_truth.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["robot"]["ticks"]
    assert float(rows[-1]["t_s"]) == pytest.approx(4.0, abs=0.011)
    with open(out / "robot.Tick.csv") as f:
        assert sum(1 for _ in csv.DictReader(f)) == summary["robot"]["ticks"]
    assert json.loads((out / "result.json").read_text())["deviation_mm"] == summary["deviation_mm"]


def test_config_file_and_overrides_compose(tmp_path, capsys):
    file = tmp_path / "c.toml"
    file.write_text('duration_s = 3.0\nwarmup_s = 1.0\n[placement]\narchitecture = "robot"\n')
    assert main(["sim", "--config", str(file), "--set", "placement.architecture=2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cut"] == 2 and out["duration_s"] == 3.0


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--set", "bogus.key=1"], "bogus.key: unknown key"),
        (["--set", "robot.tick_ms=0"], "robot.tick_ms: expected a number in [1, 1000]"),
        (["--set", "placement.architecture=sideways"], "placement.architecture: expected 'controller'"),
        (["--set", "links.controller_robot=delay 5ms wobble"], "wobble"),
        (["--set", "camera.fps=fast"], "camera.fps: expected a number"),
        (["--set", "noequals"], "expected KEY=VALUE"),
        (["--config", "/nonexistent/x.toml"], "cannot read"),
    ],
)
def test_bad_input_is_one_line_and_status_2(args, fragment):
    result = subprocess.run([*WIREMOTE, "sim", "--duration", "1", *args], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in result.stderr


def test_print_config_is_valid_toml_of_the_defaults(capsys):
    assert main(["sim", "--print-config"]) == 0
    defaults = tomllib.loads(capsys.readouterr().out)
    assert (
        defaults["robot"]["wheel_base_mm"] == 14.0 and defaults["links"]["camera_controller"] == "delay 133ms"
    )


def test_every_command_has_help():
    result = subprocess.run([*WIREMOTE, "sim", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "--set KEY=VALUE" in result.stdout


def test_reverse_link_takes_the_forward_profile_when_not_given(capsys):
    assert (
        main(
            [
                "sim",
                "--duration",
                "3",
                "--set",
                "warmup_s=1",
                "--set",
                "links.controller_robot=delay 7ms",
                "--json",
            ]
        )
        == 0
    )
    links = json.loads(capsys.readouterr().out)["links"]
    assert links["robot_controller"]["delay_ms"]["p50"] == pytest.approx(7.0, abs=0.01)


def test_sim_imports_only_what_it_runs():
    # `wiremote sim` parses with its own parser alone: its start imports none of the other
    # commands' modules (asyncio, the proxy, the services, the sweep, the figures).
    others = (
        "asyncio",
        "netem.proxy",
        "wiremote.services",
        "wiremote.analysis.sweep",
        "wiremote.analysis.figures",
    )
    code = (
        "import sys\nfrom wiremote.cli.main import main\n"
        "main(['sim', '--duration', '1', '--set', 'warmup_s=0.5', '--json'])\n"
        f"print(sorted(m for m in {others!r} if m in sys.modules))"
    )
    env = {**os.environ, "WIREMOTE_CACHE_DIR": "off"}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    lines = result.stdout.splitlines()
    assert json.loads(lines[0])["duration_s"] == 1.0, result
    assert lines[1:] == ["[]"], result


def test_sim_keeps_only_its_latest_run(capsys):
    # The last run's records outlive `cmd_sim` (freeing them costs more than the process's end
    # does), but a caller that runs `main` again and again holds one run, not all of them.
    module = sys.modules["wiremote.cli.main"]
    for seed in ("1", "2"):
        assert main(["sim", "--duration", "2", "--set", "warmup_s=1", "--seed", seed, "--json"]) == 0
    (kept,) = module._last_run
    assert kept.config["seed"] == 2
    capsys.readouterr()
