"""Run the sweeps of EXPERIMENTS.md and print its tables from their results.

    python bench/experiments.py run [NAME ...]      # simulate (resumes: finished runs are skipped)
    python bench/experiments.py tables [NAME ...]   # print the Markdown tables from runs/exp/*/results.csv
    python bench/experiments.py list                # the sweeps, with the command line of each

Every sweep is a `wiremote sweep --paired` under runs/exp/NAME; the command line `list` prints is
the one EXPERIMENTS.md shows. Extending a sweep's repeats keeps its first runs (paired seeds depend
on the repeat index only). Run it niced on a shared machine: `nice -n 10 python bench/experiments.py run`.
"""

from __future__ import annotations

import csv
import math
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "runs" / "exp"
TRACES = ROOT.parent / "shared" / "traces"
FLAG_RATIO = 0.9  # progress.ratio below this is flagged (docs/metrics.md)

SQUARE = [
    "--set", "trajectory.kind=polyline",
    "--set", "trajectory.waypoints_mm=[[0,0],[400,0],[400,400],[0,400]]",
    "--set", "trajectory.closed=true",
    "--set", "control.lookahead_mm=15",
    "--set", "control.theta_threshold_deg=20",
]  # fmt: skip
FIXED_20MS = [
    "--set", "controller.delay_predictor=fixed",
    "--set", "controller.predicted_delay_ms=20",
    "--set", "controller.applied_feedback=false",
]  # fmt: skip
AGE_400MS = ["--set", "control.max_observation_age_ms=400"]
AB_DELAYS_MS = (10, 20, 30, 40, 60, 80, 100)
AB_LINKS = [f"delay {d}ms order fifo" for d in AB_DELAYS_MS]
TRACE_LINKS = [
    f"trace {TRACES}/moving-robot-wifi-rtt/tyrell_roundtrip036.csv scale 0.5 order fifo",
    f"trace {TRACES}/shipyard-wifi-owd/log_ax_high_ax_160mhz_6ghz_loc1_robot_control.json order fifo",
    f"trace {TRACES}/shipyard-wifi-owd/log_perama_site_ax_160mhz_6ghz_run1_loc4.json order fifo",
]
TRACE_NAMES = ["moving robot RTT / 2", "shipyard loc1 (6 GHz ax)", "shipyard Perama loc4"]
CUT_LINKS = [
    "delay 3ms 1ms order fifo",
    "delay 20ms 15ms order fifo",
    "delay 10ms 30ms distribution pareto order fifo",
]
CAPPED_LINK = "service exp 8ms limit 5"  # a queue of 5 on an 8 ms exponential server
STRATEGIES = ["fixed", "optimal", "acp"]


def toml_list(values: list[str]) -> str:
    """A TOML list of strings, as `--grid KEY=[...]` takes values with spaces or commas."""
    return "[" + ",".join(f'"{v}"' for v in values) + "]"


@dataclass(frozen=True)
class Sweep:
    """One `wiremote sweep --paired` of the document: its grids, base overrides and repeats."""

    name: str
    grids: tuple[str, ...]
    sets: tuple[str, ...] = ()
    repeats: int = 5

    def argv(self) -> list[str]:
        """The sweep's command line after `wiremote`."""
        args = ["sweep"]
        for g in self.grids:
            args += ["--grid", g]
        args += [*self.sets, "--repeats", str(self.repeats), "--duration", "30", "--jobs", "2", "--paired"]
        return [*args, "--out", f"runs/exp/{self.name}"]


ARCH = "placement.architecture=controller,robot"
SWEEPS = {
    s.name: s
    for s in [
        Sweep("ab-figure8", (ARCH, f"links.controller_robot={toml_list(AB_LINKS)}"), tuple(FIXED_20MS), 10),
        Sweep(
            "ab-square", (ARCH, f"links.controller_robot={toml_list(AB_LINKS)}"), (*FIXED_20MS, *SQUARE), 10
        ),
        # The robot's sensing watchdog (250 ms by default) trips once camera + wireless delay near it.
        Sweep(
            "ab-figure8-age400",
            (ARCH, f"links.controller_robot={toml_list(AB_LINKS[-2:])}"),
            (*FIXED_20MS, *AGE_400MS),
            10,
        ),
        Sweep(
            "ab-square-age400",
            (ARCH, f"links.controller_robot={toml_list(AB_LINKS[-2:])}"),
            (*FIXED_20MS, *SQUARE, *AGE_400MS),
            10,
        ),
        Sweep("ab-figure8-measured", (ARCH, f"links.controller_robot={toml_list(AB_LINKS)}")),
        Sweep(
            "c-traces-square",
            (
                ARCH,
                f"links.controller_robot={toml_list(TRACE_LINKS)}",
                "controller.applied_feedback=false,true",
            ),
            ("--set", "controller.delay_predictor=ewma", *SQUARE),
            10,
        ),
        Sweep(
            "c-traces-figure8",
            (
                ARCH,
                f"links.controller_robot={toml_list(TRACE_LINKS)}",
                "controller.applied_feedback=false,true",
            ),
            ("--set", "controller.delay_predictor=ewma"),
        ),
        Sweep(
            "cuts-square",
            ("placement.architecture=0,1,2,3,4,5", f"links.controller_robot={toml_list(CUT_LINKS)}"),
            tuple(SQUARE),
            10,
        ),
        # The playout buffer (control.act_at): the controller-side cuts, held until planned or not,
        # with cut 0 (the robot architecture, which the setting does not change) beside them.
        Sweep(
            "playout-square",
            (
                "placement.architecture=0,3,4,5",
                "control.act_at=arrival,planned",
                f"links.controller_robot={toml_list(CUT_LINKS)}",
            ),
            tuple(SQUARE),
            10,
        ),
        Sweep(
            "playout-figure8",
            (
                "placement.architecture=0,3,4,5",
                "control.act_at=arrival,planned",
                f"links.controller_robot={toml_list(CUT_LINKS)}",
            ),
            (),
            10,
        ),
        # The playout buffer under the measured delays of (c): the two architectures only.
        Sweep(
            "playout-traces-square",
            (
                "placement.architecture=0,5",
                "control.act_at=arrival,planned",
                f"links.controller_robot={toml_list(TRACE_LINKS)}",
            ),
            tuple(SQUARE),
            10,
        ),
        Sweep(
            "playout-traces-figure8",
            (
                "placement.architecture=0,5",
                "control.act_at=arrival,planned",
                f"links.controller_robot={toml_list(TRACE_LINKS)}",
            ),
            (),
            10,
        ),
        # Send strategies on a capacity-limited wireless link, each stream in turn, both architectures.
        Sweep(
            "strategies-stage",
            (ARCH, "sender.strategy=fixed,optimal,acp"),
            (
                "--set",
                f"links.controller_robot={CAPPED_LINK}",
                "--set",
                "links.robot_controller=delay 3ms 1ms order fifo",
            ),
        ),
        Sweep(
            "strategies-status",
            (ARCH, "status_sender.strategy=fixed,optimal,acp"),
            (
                "--set",
                "links.controller_robot=delay 3ms 1ms order fifo",
                "--set",
                f"links.robot_controller={CAPPED_LINK}",
            ),
        ),
    ]
}


def read_rows(name: str) -> list[dict[str, str]]:
    """The runs of one sweep (results.csv), or [] if it has not been run."""
    path = OUT / name / "results.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def number(text: str | None) -> float | None:
    """A float of a results.csv field; None for an empty or non-numeric one."""
    try:
        x = float(text or "")
    except ValueError:
        return None
    return x if math.isfinite(x) else None


def ci95(values: list[float]) -> tuple[float, float, float]:
    """Mean and 95% confidence interval of the mean (Student's t)."""
    a = np.asarray(values, dtype=float)
    m = float(a.mean())
    if len(a) < 2:
        return m, math.nan, math.nan
    half = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return m, m - half, m + half


def select(rows: list[dict[str, str]], **grid: str) -> list[dict[str, str]]:
    """The runs whose grid values match (keyword: config key with '.' written '__')."""
    want = {"grid." + k.replace("__", "."): v for k, v in grid.items()}
    return sorted(
        (r for r in rows if all(r.get(k) == v for k, v in want.items())), key=lambda r: int(r["repeat"])
    )


def metric(runs: list[dict[str, str]], name: str) -> list[float]:
    """One metric of every run (runs without it left out)."""
    return [x for x in (number(r.get(name)) for r in runs) if x is not None]


def cell(runs: list[dict[str, str]]) -> str:
    """'RMS mean [95% CI] · ratio' for a table cell; bold and '!' when the mean ratio is below 0.9."""
    if not runs:
        return "—"
    m, lo, hi = ci95(metric(runs, "deviation_mm.rms"))
    ratio = float(np.mean(metric(runs, "progress.ratio")))
    text = f"{m:.2f} [{lo:.2f}, {hi:.2f}] · {ratio:.2f}"
    return f"**{text} !**" if ratio < FLAG_RATIO else text


def paired_difference(
    a: list[dict[str, str]], b: list[dict[str, str]], name: str = "deviation_mm.rms"
) -> str:
    """Mean and 95% CI of the run-by-run difference a − b (same repeat = same seed); '*' if it excludes 0."""
    by_repeat = {r["repeat"]: number(r.get(name)) for r in b}
    diffs = [
        x - by_repeat[r["repeat"]]
        for r in a
        if (x := number(r.get(name))) is not None and by_repeat.get(r["repeat"]) is not None
    ]
    if len(diffs) < 2:
        return "—"
    m, lo, hi = ci95(diffs)
    mark = "*" if lo > 0 or hi < 0 else ""
    return f"{m:+.2f} [{lo:+.2f}, {hi:+.2f}]{mark}"


def overlap(a: list[dict[str, str]], b: list[dict[str, str]]) -> bool:
    """Whether the two cells' 95% intervals of the deviation RMS overlap."""
    _, alo, ahi = ci95(metric(a, "deviation_mm.rms"))
    _, blo, bhi = ci95(metric(b, "deviation_mm.rms"))
    return alo <= bhi and blo <= ahi


def first(runs: list[dict[str, str]], n: int) -> list[dict[str, str]]:
    """The first n repeats of a cell (the runs a shorter sweep would have made)."""
    return [r for r in runs if int(r["repeat"]) < n]


def table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join([*lines, *("| " + " | ".join(r) + " |" for r in rows)])


def overlap_note(pairs: list[tuple[str, list, list]]) -> str:
    """Which compared cells overlapped at 5 repeats, and whether 10 separate them (intervals, paired test)."""
    out = []
    for label, a, b in pairs:
        if len(a) < 10 or not overlap(first(a, 5), first(b, 5)):
            continue
        verdict = "still overlap" if overlap(a, b) else "separate"
        out.append(f"{label}: 10 repeats {verdict}; paired difference {paired_difference(a, b)}")
    return "\n".join(f"- {line}" for line in out) if out else "- (none overlapped at 5 repeats)"


def ab_tables(name: str, path_name: str, delays_ms: tuple[int, ...] = AB_DELAYS_MS) -> str:
    """Tables (a)/(b): both architectures against the wireless delay."""
    links = [f"delay {d}ms order fifo" for d in delays_ms]
    rows = read_rows(name)
    if not rows:
        return f"({name}: not run)"
    body, pairs = [], []
    for arch in ("controller", "robot"):
        body.append(
            [f"{arch}, {path_name}"]
            + [
                cell(select(rows, placement__architecture=arch, links__controller_robot=link))
                for link in links
            ]
        )
    diff = ["controller − robot (paired)"]
    for d, link in zip(delays_ms, links, strict=True):
        a = select(rows, placement__architecture="controller", links__controller_robot=link)
        b = select(rows, placement__architecture="robot", links__controller_robot=link)
        diff.append(paired_difference(a, b))
        pairs.append((f"{path_name}, {d} ms", a, b))
    body.append(diff)
    header = ["wireless delay (predicted: 20 ms)", *(f"{d} ms" for d in delays_ms)]
    return table(header, body) + "\n\n" + overlap_note(pairs)


def measured_table() -> str:
    """The measuring controller against robot-side control, figure-eight."""
    rows = read_rows("ab-figure8-measured")
    if not rows:
        return "(ab-figure8-measured: not run)"
    body = [
        [arch]
        + [
            cell(select(rows, placement__architecture=arch, links__controller_robot=link))
            for link in AB_LINKS
        ]
        for arch in ("controller", "robot")
    ]
    return table(["measured delay (ewma, feedback)", *(f"{d} ms" for d in AB_DELAYS_MS)], body)


def traces_table(name: str) -> str:
    """Table (c): replayed traces × controller variant / robot."""
    rows = read_rows(name)
    if not rows:
        return f"({name}: not run)"
    body, pairs = [], []
    for tname, link in zip(TRACE_NAMES, TRACE_LINKS, strict=True):
        c1 = select(
            rows,
            placement__architecture="controller",
            links__controller_robot=link,
            controller__applied_feedback="false",
        )
        cf = select(
            rows,
            placement__architecture="controller",
            links__controller_robot=link,
            controller__applied_feedback="true",
        )
        rb = select(
            rows,
            placement__architecture="robot",
            links__controller_robot=link,
            controller__applied_feedback="true",
        )
        body.append(
            [tname, cell(c1), cell(cf), cell(rb), paired_difference(c1, rb), paired_difference(cf, rb)]
        )
        pairs += [(f"{tname}, arch. 1 vs robot", c1, rb), (f"{tname}, feedback vs robot", cf, rb)]
    header = [
        "trace",
        "controller, arch. 1",
        "controller, with feedback",
        "robot",
        "arch. 1 − robot",
        "feedback − robot",
    ]
    return table(header, body) + "\n\n" + overlap_note(pairs)


def cuts_table() -> str:
    """Every cut on the square, for three links."""
    rows = read_rows("cuts-square")
    if not rows:
        return "(cuts-square: not run)"
    body, pairs = [], []
    for link in CUT_LINKS:
        cuts = [select(rows, placement__architecture=str(k), links__controller_robot=link) for k in range(6)]
        body.append([link.removesuffix(" order fifo")] + [cell(c) for c in cuts])
        pairs += [
            (f"{link.removesuffix(' order fifo')}, cut {k} vs cut 0", cuts[k], cuts[0]) for k in (3, 4, 5)
        ]
        pairs.append((f"{link.removesuffix(' order fifo')}, cut 5 vs cut 4", cuts[5], cuts[4]))
    header = ["cut k (controller runs 1..k)", "0 (robot)", "1", "2", "3", "4", "5 (controller)"]
    return table(header, body) + "\n\n" + overlap_note(pairs)


def playout_table(
    name: str,
    links: list[str] = CUT_LINKS,
    link_names: list[str] | None = None,
    cuts: tuple[int, ...] = (0, 3, 4, 5),
) -> str:
    """Cut 0 and the controller-side cuts per link, acting on arrival and as planned (the playout buffer)."""
    rows = read_rows(name)
    if not rows:
        return f"({name}: not run)"
    body, pairs = [], []
    for link, short in zip(
        links, link_names or [link.removesuffix(" order fifo") for link in links], strict=True
    ):
        for act_at in ("arrival", "planned"):
            cells = [
                select(
                    rows, placement__architecture=str(k), control__act_at=act_at, links__controller_robot=link
                )
                for k in cuts
            ]
            body.append([f"{short}, {act_at}"] + [cell(c) for c in cells])
        robot = select(
            rows, placement__architecture="0", control__act_at="arrival", links__controller_robot=link
        )
        for k in sorted({cuts[1], cuts[-1]}):
            planned, arrival = (
                select(rows, placement__architecture=str(k), control__act_at=a, links__controller_robot=link)
                for a in ("planned", "arrival")
            )
            pairs.append((f"{short}, cut {k}: planned − arrival", planned, arrival))
            pairs.append((f"{short}, cut {k} planned − cut 0", planned, robot))
    names = {0: "0 (robot)", 5: "5 (controller)"}
    header = ["link, control.act_at", *(names.get(k, str(k)) for k in cuts)]
    differences = "\n".join(f"- {label}: {paired_difference(a, b)}" for label, a, b in pairs)
    return table(header, body) + "\n\nPaired differences of the deviation RMS (mm, 95% CI):\n\n" + differences


def strategies_table(name: str, stream: str, key: str) -> str:
    """One stream's send strategies, both architectures: its age figures beside deviation and progress."""
    rows = read_rows(name)
    if not rows:
        return f"({name}: not run)"
    body = []
    for arch in ("controller", "robot"):
        for st in STRATEGIES:
            runs = select(rows, placement__architecture=arch, **{key.replace(".", "__"): st})
            if not runs:
                continue

            def mean(m: str, runs: list = runs) -> str:
                v = metric(runs, m)
                return f"{np.mean(v):.1f}" if v else "—"

            body.append(
                [arch, st]
                + [
                    mean(f"streams.{stream}.{m}")
                    for m in ("mean_interval_ms", "mean_delay_ms", "mean_age_ms", "mean_peak_age_ms")
                ]
                + [mean(f"streams.{stream}.lost"), cell(runs)]
            )
    header = [
        "architecture",
        key,
        "interval ms",
        "delay ms",
        "mean age ms",
        "mean peak age ms",
        "lost",
        "deviation rms mm [95% CI] · ratio",
    ]
    return table(header, body)


def tables(names: set[str]) -> None:
    """Print every table (or those of the named sweeps)."""
    parts = [
        ("ab-figure8", lambda: ab_tables("ab-figure8", "figure-eight")),
        ("ab-square", lambda: ab_tables("ab-square", "square")),
        ("ab-figure8-age400", lambda: ab_tables("ab-figure8-age400", "figure-eight, 400 ms", (80, 100))),
        ("ab-square-age400", lambda: ab_tables("ab-square-age400", "square, 400 ms", (80, 100))),
        ("ab-figure8-measured", measured_table),
        ("c-traces-square", lambda: traces_table("c-traces-square")),
        ("c-traces-figure8", lambda: traces_table("c-traces-figure8")),
        ("cuts-square", cuts_table),
        ("playout-square", lambda: playout_table("playout-square")),
        ("playout-figure8", lambda: playout_table("playout-figure8")),
        (
            "playout-traces-square",
            lambda: playout_table("playout-traces-square", TRACE_LINKS, TRACE_NAMES, (0, 5)),
        ),
        (
            "playout-traces-figure8",
            lambda: playout_table("playout-traces-figure8", TRACE_LINKS, TRACE_NAMES, (0, 5)),
        ),
        ("strategies-stage", lambda: strategies_table("strategies-stage", "stage", "sender.strategy")),
        (
            "strategies-status",
            lambda: strategies_table("strategies-status", "status", "status_sender.strategy"),
        ),
    ]
    for name, make in parts:
        if not names or name in names:
            print(f"### {name}\n\n{make()}\n")


def main() -> int:
    """Dispatch `run`, `tables` or `list`."""
    if len(sys.argv) < 2 or sys.argv[1] not in ("run", "tables", "list"):
        print("usage: python bench/experiments.py run|tables|list [NAME ...]", file=sys.stderr)
        return 2
    what, names = sys.argv[1], set(sys.argv[2:])
    unknown = names - set(SWEEPS)
    if unknown:
        print(f"unknown sweep(s): {', '.join(sorted(unknown))}; known: {', '.join(SWEEPS)}", file=sys.stderr)
        return 2
    if what == "tables":
        tables(names)
        return 0
    for sweep in SWEEPS.values():
        if names and sweep.name not in names:
            continue
        argv = sweep.argv()
        if what == "list":
            print(f"{sweep.name}:\n    wiremote {shlex.join(argv)}")
            continue
        print(f"== {sweep.name}", file=sys.stderr, flush=True)
        done = subprocess.run(
            [sys.executable, "-m", "wiremote", *argv, "--no-progress"], cwd=ROOT, stdout=subprocess.DEVNULL
        )
        if done.returncode != 0:
            return done.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())
