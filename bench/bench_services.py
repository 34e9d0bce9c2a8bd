"""Services benchmark: robot tick lateness with the whole system running, CPU per process, clock-sync error.

Runs `wiremote run`'s System (five processes on loopback) for DURATION_S with
injected clock offsets (±10 s) and drifts (±100 ppm) and a jittery wireless link,
then reads the run's logs. For context it first measures the floor of this
machine: the robot's sleep-then-spin wait alone, in a bare process.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from netem.scheduler import lower_timer_slack  # noqa: E402
from services.run import System, realtime_summary  # noqa: E402
from wiremote.config.resolution import resolve  # noqa: E402
from wiremote.nodes.clock import ClockSpec  # noqa: E402
from wiremote.runs.reader import read_table  # noqa: E402

DURATION_S = 20.0
OVERRIDES = [
    "clocks.camera.offset_s=10.0",
    "clocks.controller.offset_s=-10.0",
    "clocks.controller.drift_ppm=100.0",
    "clocks.robot.offset_s=10.0",
    "clocks.robot.drift_ppm=-100.0",
    "links.controller_robot=delay 5ms 3ms order fifo",
]
COMMAND = "python bench/run_all.py services"


def floor_lateness_ms(ticks: int = 400, early_ns: int = 300_000) -> np.ndarray:
    """The same wait as the robot's tick thread (sleep to 300 us before, spin), nothing else running."""
    lower_timer_slack()
    halt = threading.Event()
    late, due = [], time.monotonic_ns() + 10_000_000
    for _ in range(ticks):
        remaining = due - early_ns - time.monotonic_ns()
        if remaining > 0:
            halt.wait(remaining * 1e-9)
        while time.monotonic_ns() < due:
            pass
        late.append(time.monotonic_ns() - due)
        due += 10_000_000
    return np.asarray(late) * 1e-6


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    floor = floor_lateness_ms()
    config = resolve(overrides=OVERRIDES, duration_s=DURATION_S)
    with tempfile.TemporaryDirectory() as tmp:
        system = System(config, Path(tmp) / "run")
        with system:
            before = {n: cpu_s(p.pid) for n, p in system.procs.items()}
            t0 = time.monotonic()
            time.sleep(DURATION_S)
            wall = time.monotonic() - t0
            cpu = {n: (cpu_s(p.pid) - before[n]) / wall * 100 for n, p in system.procs.items()}
            system.end_ns = time.monotonic_ns()
        summary = realtime_summary(config, system.out, system.go_ns, system.end_ns, wall)
        specs = {
            n: ClockSpec(config[f"clocks.{n}.offset_s"], config[f"clocks.{n}.drift_ppm"])
            for n in ("camera", "controller", "robot")
        }
        sync = {}
        for peer in ("camera", "robot"):
            rows = [
                (int(r["t_ns"]), int(r["offset_ns"]))
                for r in read_table(system.out / "controller.ClockSample.csv").dicts()
                if r["peer"] == peer
            ]
            errors = []
            for t_local, estimate in rows:
                true = specs["controller"].true_ns(t_local)
                errors.append((t_local, abs(estimate - (specs[peer].local_ns(true) - t_local)) * 1e-6))
            t_end = errors[-1][0]
            late = [e for t, e in errors if t >= t_end - 10_000_000_000]
            sync[peer] = (errors[0][1], float(np.median(late)), max(late), len(rows))
    lat = summary["robot"]["tick_lateness_ms"]
    dev = summary["deviation_mm"]
    ncpu = os.cpu_count()
    print("<!-- bench: bench_services -->")
    print("## Services\n")
    print(
        f"`{COMMAND}` — the whole system (`wiremote run`: camera, controller, robot, two proxies) for "
        f"{DURATION_S:g} s on {ncpu} cores,\narchitecture `{summary['architecture']}`, clock offsets "
        "±10 s and drifts ±100 ppm injected, wireless link `delay 5ms 3ms order fifo`.\n"
    )
    print("| robot tick lateness (10 ms tick) | p50 | p99 | max |")
    print("|---|---|---|---|")
    print(
        f"| whole system running, {summary['robot']['ticks']} ticks | {lat['p50']:.3f} ms | "
        f"{lat['p99']:.3f} ms | {lat['max']:.3f} ms |"
    )
    print(
        f"| floor: the same wait alone in a bare process, {len(floor)} ticks | "
        f"{np.percentile(floor, 50):.3f} ms | {np.percentile(floor, 99):.3f} ms | {floor.max():.3f} ms |"
    )
    print(
        "\nGoal: p99 ≤ 0.2 ms. The floor row is what this machine allows any process: where it is far above "
        "the goal, the host (a shared VM) deschedules the vCPU: no process meets it.\n"
    )
    print("| process | CPU (% of one core) |")
    print("|---|---|")
    for name, value in cpu.items():
        print(f"| {name} | {value:.1f} |")
    print(
        "\n| clock sync (controller's estimate vs injected truth) | first sample | median, last 10 s "
        "| max, last 10 s | samples |"
    )
    print("|---|---|---|---|---|")
    for peer, (first, med, worst, n) in sync.items():
        link = "133 ms wired" if peer == "camera" else "5 ms ± 3 ms wireless"
        print(f"| {peer} ({link}) | {first:.3f} ms | {med:.3f} ms | {worst:.3f} ms | {n} |")
    print(
        f"\nDeviation in this run: mean {dev['mean']:.2f} mm, rms {dev['rms']:.2f} mm, "
        f"max {dev['max']:.2f} mm; rejected datagrams {summary['rejected']}."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
