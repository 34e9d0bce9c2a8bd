"""A signal ends `wiremote run` as a failure, not as a finished run: exit status 128 + N, result.json's
`failure` says `interrupted by SIGTERM`, and everything logged until then is kept and summarised."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wiremote.runs import layout
from wiremote.runs.reader import read_table

pytestmark = pytest.mark.realtime

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
START_TIMEOUT_S = 20.0  # five processes started one after the other on a loaded host
RAN_S = 1.0  # logged before the signal


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"ended with {proc.returncode} before {path.name}: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {path.name} after {timeout_s:g} s: {proc.communicate()}")
        time.sleep(0.05)


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_ends_run_as_interrupted_with_128_plus_n(tmp_path, signum, status):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*WIREMOTE, "run", "--duration", "60", "--set", "warmup_s=0.5", "--out", str(out), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for(out / layout.RUN_FACTS, proc, START_TIMEOUT_S)  # written once every process is ready
        time.sleep(RAN_S)
        proc.send_signal(signum)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    name = signal.Signals(signum).name
    assert proc.returncode == status, stderr
    assert "Traceback" not in stderr
    assert f"run interrupted by {name}" in stderr.strip().splitlines()[-1]
    result = json.loads((out / layout.RESULT).read_text())
    failure = result["failure"]
    assert failure["how"] == f"interrupted by {name}" and failure["signal"] == name
    assert failure["node"] == "run" and failure["status"] is None
    assert result["interrupted"] is True
    # Everything logged until the signal is kept and measured, not the configured 60 s.
    assert RAN_S * 0.5 < result["measured_s"] < 30
    assert len(list(read_table(out / layout.GROUND_TRUTH).dicts())) > 10
    assert json.loads(stdout)["failure"] == failure  # --json prints the same object
    assert not (out / layout.RUN_LOCK).exists()


def test_sigterm_ends_soak_as_interrupted_with_143(tmp_path):
    out = tmp_path / "soak"
    schedule = Path(__file__).resolve().parents[2] / "wiremote" / "services" / "soak-default.toml"
    proc = subprocess.Popen(
        [*WIREMOTE, "soak", "--duration", "60", "--schedule", str(schedule), "--out", str(out), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for(out / layout.RUN_FACTS, proc, START_TIMEOUT_S)
        time.sleep(RAN_S)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "soak interrupted by SIGTERM" in stderr
    for name in (layout.RESULT, layout.SOAK_REPORT):
        failure = json.loads((out / name).read_text())["failure"]
        assert failure["how"] == "interrupted by SIGTERM" and failure["node"] == "soak", name
    assert json.loads(stdout)["failure"]["signal"] == "SIGTERM"
    assert len(list(read_table(out / layout.GROUND_TRUTH).dicts())) > 10
