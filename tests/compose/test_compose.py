"""docker-compose.yml itself, run by podman-compose: build the image without a registry, run a
short experiment in six containers, read the run directory off the volume, check its numbers,
and leave no container, network or volume behind.

Images are cached in podman's store: the base (a Debian bookworm rootfs made by mmdebstrap from
this machine's apt sources, `podman import`-ed) once per machine; the project's image once per
content of the sources, Dockerfile and pyproject (its tag is their hash).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BASE_IMAGE = "localhost/wiremote-base:bookworm"
IMAGE_REPO = "localhost/wiremote-test"
PROJECT = "wiremote-test"
DURATION_S = 10
UPTIME_S = 24  # each service: the duration plus the containers' start-up (slow on a busy host)
UP_TIMEOUT_S = 180
COMPOSE = shutil.which("podman-compose") or str(Path(sys.executable).with_name("podman-compose"))


def _why_not() -> str | None:
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root (podman with runc and netavark networks, as on CI)"
    for tool in ("podman", "runc", "mmdebstrap"):
        if shutil.which(tool) is None:
            return f"{tool} not installed (.ci/run installs it: apt-get install podman runc mmdebstrap)"
    if not Path(COMPOSE).exists():
        return "podman-compose not installed (it is in the test extra: pip install -e '.[test]')"
    return None


pytestmark = [
    pytest.mark.skipif(_why_not() is not None, reason=_why_not() or ""),
    pytest.mark.realtime,
    pytest.mark.slow,
]


def _env(**extra) -> dict:
    return dict(os.environ, CONTAINERS_CONF=str(ROOT / "deploy" / "containers.conf"), **extra)


def _run(argv, timeout: float = 300, check: bool = True, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=_env(), **kwargs)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, argv))} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def _exists(image: str) -> bool:
    return _run(["podman", "image", "exists", image], check=False).returncode == 0


def _content_tag() -> str:
    h = hashlib.sha256()
    files = [ROOT / "Dockerfile", ROOT / "pyproject.toml", ROOT / "deploy" / "wheels.py"]
    for package in ("wiremote", "netem", "services"):
        files += sorted((ROOT / package).rglob("*.py"))
    for f in files:
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _base_image(tmp: Path) -> None:
    if _exists(BASE_IMAGE):
        return
    rootfs = tmp / "rootfs.tar"
    _run(
        ["mmdebstrap", "--quiet", "--variant=apt",
         "--include=python3,python3-venv,python3-pip,ca-certificates", "bookworm", str(rootfs)],
        timeout=600,
    )  # fmt: skip
    _run(["podman", "import", "--quiet", str(rootfs), BASE_IMAGE], timeout=300)
    rootfs.unlink()


def _project_image(tmp: Path) -> str:
    image = f"{IMAGE_REPO}:{_content_tag()}"
    if _exists(image):
        return image
    context = tmp / "context"
    context.mkdir()
    shutil.copy(ROOT / "Dockerfile", context)
    shutil.copy(ROOT / ".dockerignore", context)
    _run([sys.executable, str(ROOT / "deploy" / "wheels.py"), str(context / "wheels")], timeout=600)
    _run(
        ["podman", "build", "--quiet", "--build-arg", f"BASE={BASE_IMAGE}", "-t", image, str(context)],
        timeout=600,
    )
    shutil.rmtree(context)
    # Keep one project image: drop the ones built from older sources.
    listed = _run(["podman", "images", "--format", "{{.Repository}}:{{.Tag}}", IMAGE_REPO]).stdout.split()
    stale = [name for name in listed if name != image and name.startswith(IMAGE_REPO + ":")]
    if stale:
        _run(["podman", "rmi", "--force", *stale], check=False)
    return image


def _leftovers() -> dict[str, list[str]]:
    label = f"label=io.podman.compose.project={PROJECT}"
    return {
        "containers": _run(["podman", "ps", "-a", "-q", "--filter", label]).stdout.split(),
        "networks": [
            n
            for n in _run(["podman", "network", "ls", "--format", "{{.Name}}"]).stdout.split()
            if PROJECT in n
        ],
        "volumes": [
            v
            for v in _run(["podman", "volume", "ls", "--format", "{{.Name}}"]).stdout.split()
            if PROJECT in v
        ],
    }


def test_compose_runs_the_experiment_and_leaves_nothing(tmp_path):
    timings = {}
    t0 = time.monotonic()
    _base_image(tmp_path)
    timings["base_image_s"] = time.monotonic() - t0
    t1 = time.monotonic()
    image = _project_image(tmp_path)
    timings["project_image_s"] = time.monotonic() - t1

    key = tmp_path / "key"
    key.write_text(secrets.token_hex(32) + "\n")
    control_token = tmp_path / "control-token"
    control_token.write_text(secrets.token_hex(32) + "\n")
    env = _env(
        WIREMOTE_IMAGE=image,
        WIREMOTE_KEY_FILE=str(key),
        WIREMOTE_CONTROL_TOKEN_FILE=str(control_token),
        WIREMOTE_DURATION=str(DURATION_S),
        WIREMOTE_UPTIME=str(UPTIME_S),
        WIREMOTE_RUN="compose-test",
    )
    compose = [COMPOSE, "-f", str(ROOT / "docker-compose.yml"), "-p", PROJECT]
    down = [*compose, "down", "-v", "-t", "5"]
    subprocess.run(down, capture_output=True, env=env, timeout=120, cwd=ROOT)  # a killed earlier run's
    t2 = time.monotonic()
    try:
        up = subprocess.run(
            [*compose, "up", "--no-build"],
            capture_output=True,
            text=True,
            env=env,
            timeout=UP_TIMEOUT_S,
            cwd=ROOT,
        )
        timings["up_s"] = time.monotonic() - t2
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        mount = _run(["podman", "volume", "inspect", f"{PROJECT}_runs", "--format", "{{.Mountpoint}}"])
        run_dir = Path(mount.stdout.strip()) / "compose-test"
        if not (run_dir / "result.json").exists():
            # Say why: collect's own words (it exits 1 with a reason when it cannot compute).
            logs = _run(["podman", "logs", f"{PROJECT}_collect_1"], check=False)
            files = sorted(f.name for f in run_dir.iterdir()) if run_dir.exists() else []
            # ... and the tails of the nodes' own logs, which say where a stream stopped.
            tails = {
                name: _run(["podman", "logs", "--tail", "15", f"{PROJECT}_{name}_1"], check=False)
                for name in ("camera", "robot", "controller")
            }
            said = "".join(f"\n--- {n}:\n{p.stdout[-1500:]}{p.stderr[-1500:]}" for n, p in tails.items())
            pytest.fail(
                f"no result.json; collect said: {logs.stdout[-2000:]}{logs.stderr[-2000:]}; "
                f"files {files}{said}"
            )
        result = json.loads((run_dir / "result.json").read_text())
        # The robot's ground truth under the one name both modes use (robot.ground_truth.csv before).
        names = {f.name for f in run_dir.iterdir()}
        has_truth = "ground_truth.csv" in names and "robot.ground_truth.csv" not in names
        links = {
            n: json.loads((run_dir / f"link_{n}.stats.json").read_text())
            for n in ("camera_controller", "controller_robot")
        }
        exited = _run(["podman", "ps", "-a", "--filter", f"label=io.podman.compose.project={PROJECT}",
                       "--format", "{{.Names}} {{.ExitCode}}"]).stdout.split("\n")  # fmt: skip
        report = _run(
            ["podman", "run", "--rm", "-v", f"{PROJECT}_runs:/runs", image, "report", "/runs/compose-test"],
            check=False,
        )
    finally:
        t3 = time.monotonic()
        subprocess.run(down, capture_output=True, env=env, timeout=120, cwd=ROOT)
        timings["down_s"] = time.monotonic() - t3
    timings["total_s"] = time.monotonic() - t0
    print("compose test timings:", json.dumps({k: round(v, 1) for k, v in timings.items()}), file=sys.stderr)

    assert has_truth
    # Every container ran to its end and exited 0.
    codes = dict(line.rsplit(" ", 1) for line in exited if line.strip())
    assert len(codes) == 6 and set(codes.values()) == {"0"}, codes
    # The measured window is the full duration, with the robot ticking every 10 ms throughout;
    # a tick the host stalls past its successor is skipped, never burst (measured 937-1000).
    assert result["measured_s"] == pytest.approx(DURATION_S, abs=0.05)
    assert result["robot"]["ticks"] >= 0.85 * DURATION_S * 100
    # A host that stalls a container for the watchdog's 200 ms stops the wheels once (seen on
    # this shared VM); more than that would be ours.
    assert result["robot"]["watchdog_stops"] <= 1
    # The default experiment tracks its figure-eight: the same bound as a loopback `wiremote run`.
    assert result["deviation_mm"]["p95"] < 40.0
    assert result["deviation_mm"]["max"] < 80.0
    # Every link carried its stream through its proxy with the configured delay. A few datagrams
    # may miss the receiver's staleness bound when the host is busy (2 shared cores): under 5 %.
    cc = result["links"]["camera_controller"]
    assert cc["datagrams"] > 0.9 * DURATION_S * 30 and cc["loss"] < 0.05, cc
    assert 130.0 < cc["delay_ms"]["p50"] < 150.0
    cr = result["links"]["controller_robot"]
    assert cr["datagrams"] > 0.9 * DURATION_S * 80 and cr["loss"] < 0.05, cr
    assert cr["delay_ms"]["p50"] < 15.0
    # Every datagram authenticated: the key reached each container as a secret.
    assert result["rejected"]["auth"] == result["rejected"]["malformed"] == 0, result["rejected"]
    for name, stats in links.items():
        assert stats["up"]["received"] > 0 and not stats["up"]["dropped"], (name, stats["up"])
    # `wiremote report` reads the run directory, where that command exists.
    if "invalid choice" not in report.stderr:
        assert report.returncode == 0, report.stderr
    # Nothing left behind.
    assert _leftovers() == {"containers": [], "networks": [], "volumes": []}
