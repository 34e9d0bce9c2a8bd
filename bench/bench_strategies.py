"""Send-strategy precision: true mean peak age against the optimum, and the time to converge.

The optimiser (`optimal`) and ACP (`acp`) from a 10 ms start on three wireless links,
(1) in the pure strategy/link loop (`wiremote.sim.strategy_loop.drive`: the stream and
its echoes alone) and (2) in the whole simulator (60 s, reverse link `delay 0ms`).
The figure is the receiver's true mean peak age (`metrics.age_summary`) of the
messages sent in the second half of 60 s, averaged over seeds; the references are
the queue's theory (D/M/1 closed form; finite buffers by a long run of the link
model at fixed periods, see tests/nodes/test_strategies.py) and, in the simulator,
the best fixed period in the same simulator (for reference: the bounds are the
theory's; the stage link carries the stream alone, the controller measuring the
robot's clock on its echoes). Converged: the end of the first 5 s window after which 80% of
the later windows' period + delay are within 10% of the optimum (median over seeds;
inf: never).

    python bench/bench_strategies.py
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from netem import LinkModel, parse_profile  # noqa: E402
from wiremote.analysis import metrics as m  # noqa: E402
from wiremote.config.resolution import resolve  # noqa: E402
from wiremote.nodes.strategies import make_strategy  # noqa: E402
from wiremote.sim.simulator import simulate  # noqa: E402
from wiremote.sim.strategy_loop import drive  # noqa: E402

# profile: (theory's optimum of the mean peak age, ms; bound for `optimal`)
LINKS = {
    "service const 10ms limit 2": (20.0, 0.05),
    "service exp 10ms limit 5": (31.368, 0.05),
    "service exp 10ms": (31.46, 0.03),
}
ACP_BOUND = 0.10
# The best fixed period in the simulator, same measure (seeds 1-4): tests/nodes/test_strategies.py.
SIM_FIXED_MS = {
    "service const 10ms limit 2": 20.00,
    "service exp 10ms limit 5": 31.70,
    "service exp 10ms": 31.93,
}
PURE_SEEDS = range(1, 13)
SIM_SEEDS = (1, 2, 3, 4)
DURATION_MS = 60_000.0
WINDOW_S = 5.0  # one window's cost is within ±10% of its expectation near the optimum


def _second_half(sent, released) -> float:
    sent, released = np.asarray(sent), np.asarray(released)
    keep = sent >= DURATION_MS * 1e6 / 2
    return float(m.age_summary(sent[keep], released[keep])["mean_peak_age_ms"])


def _converged_s(sent, released, target_ms: float) -> float:
    sent, released = np.asarray(sent), np.asarray(released)
    edges = np.arange(0, DURATION_MS * 1e6 + 1, WINDOW_S * 1e9)
    ok = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (sent >= a) & (sent < b)
        got = sel & (released >= 0)
        if sel.sum() < 3 or not got.any():
            ok.append(False)
            continue
        cost = np.diff(sent[sel]).mean() * 1e-6 + (released[got] - sent[got]).mean() * 1e-6
        ok.append(abs(cost / target_ms - 1) <= 0.10)
    flags = np.asarray(ok)
    for i in range(len(flags)):
        if flags[i:].mean() >= 0.8:
            return float((i + 1) * WINDOW_S)
    return math.inf


def pure(name: str, profile: str, target_ms: float) -> tuple[float, float, float]:
    peaks, conv = [], []
    for seed in PURE_SEEDS:
        link = LinkModel(parse_profile(profile), np.random.default_rng(seed))
        rec = drive(make_strategy(name, 10.0), link, DURATION_MS)
        peaks.append(_second_half(rec.sent_ns, rec.released_ns))
        conv.append(_converged_s(rec.sent_ns, rec.released_ns, target_ms))
    return float(np.mean(peaks)), float(np.max(peaks)), float(np.median(conv))


def in_simulator(name: str, profile: str, target_ms: float) -> tuple[float, float, float]:
    peaks, conv = [], []
    for seed in SIM_SEEDS:
        c = resolve(
            overrides=[
                f"sender.strategy={name}",
                f"links.controller_robot={profile}",
                "links.robot_controller=delay 0ms",
            ],
            seed=seed,
            duration_s=DURATION_MS / 1e3,
        )
        rec = simulate(c, keep_events=False).links["controller_robot"]
        stage = np.isin(np.asarray(rec.kind), list(m.STAGE_NAMES))
        sent, released = np.asarray(rec.sent_ns)[stage], np.asarray(rec.released_ns)[stage]
        peaks.append(_second_half(sent, released))
        conv.append(_converged_s(sent, released, target_ms))
    return float(np.mean(peaks)), float(np.max(peaks)), float(np.median(conv))


def _pct(x: float, ref: float) -> str:
    return f"{(x / ref - 1) * 100:+.1f}%"


def main() -> None:
    t0 = time.perf_counter()
    rows = []
    for name in ("optimal", "acp"):
        for profile, (theory_ms, bound) in LINKS.items():
            bound = bound if name == "optimal" else ACP_BOUND
            mean_ms, worst_ms, conv_s = pure(name, profile, theory_ms)
            rows.append(
                f"| pure loop | `{name}` | `{profile}` | {mean_ms:.2f} (worst seed {worst_ms:.2f}) | "
                f"{theory_ms} | {_pct(mean_ms, theory_ms)} | ±{bound:.0%}: "
                f"{'met' if mean_ms <= theory_ms * (1 + bound) else 'not met'} | {conv_s:.1f} s |"
            )
        for profile, (theory_ms, bound) in LINKS.items():
            bound = bound if name == "optimal" else ACP_BOUND
            fixed_ms = SIM_FIXED_MS[profile]
            mean_ms, worst_ms, conv_s = in_simulator(name, profile, fixed_ms)
            rows.append(
                f"| simulator | `{name}` | `{profile}` | {mean_ms:.2f} (worst seed {worst_ms:.2f}) | "
                f"{theory_ms}; best fixed {fixed_ms} | "
                f"{_pct(mean_ms, theory_ms)}; {_pct(mean_ms, fixed_ms)} | "
                f"±{bound:.0%}: {'met' if mean_ms <= theory_ms * (1 + bound) else 'not met'} | "
                f"{conv_s:.1f} s |"
            )
    took_s = time.perf_counter() - t0
    print("<!-- bench: bench_strategies -->")
    print("## Send-strategy precision\n")
    command = "`python bench/bench_strategies.py` (or `python bench/run_all.py strategies`)"
    print(f"Command: {command}. Took {took_s:.0f} s.\n")
    print(__doc__.split("\n\n")[1].replace("\n", " ") + "\n")
    print(
        f"Pure loop: mean of seeds {PURE_SEEDS.start}-{PURE_SEEDS.stop - 1}; simulator: mean of seeds "
        f"{SIM_SEEDS[0]}-{SIM_SEEDS[-1]}. Bounds: the optimiser 3% (D/M/1) / 5% (finite buffers), ACP 10%.\n"
    )
    print(
        "| where | strategy | wireless link | mean peak age ms | optimum ms | above it | bound | converged |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
