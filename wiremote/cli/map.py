"""`wiremote map`: the placement map (the logic is wiremote.analysis.placement_map)."""

from __future__ import annotations

import argparse
import sys

from wiremote.analysis.metrics import PROGRESS_FLAG_RATIO
from wiremote.analysis.placement_map import (
    CUTS,
    DEFAULT_JITTERS_MS,
    DEFAULT_MEANS_MS,
    DEFAULT_PROFILE,
    DEFAULT_REPEATS,
    LINK_KEY,
    MIN_REPEATS,
    format_map,
    parse_axis,
    parse_cuts,
    parse_times_ms,
    run_map,
)
from wiremote.analysis.sweep import RESULTS, SweepError
from wiremote.cli.args import REPEATS
from wiremote.cli.sweep import add_batch_options, add_batch_output_options
from wiremote.runs import layout
from wiremote.runs.lock import lock_run_directory
from wiremote.runs.writer import json_text


def _csv(values) -> str:
    return ",".join(f"{v:g}" for v in values)


DESCRIPTION = f"""\
Which cut of the control pipeline wins where: simulate every cut (0-5; cut k: the controller runs
steps 1..k, the robot the rest; 0 = robot-side, 5 = controller-side control) over a grid of
wireless-link conditions, --repeats paired runs each (run r of every cell and cut has the same
seed, so the cuts see the same slip and link draws).

Axes: the wireless delay mean (--means, across) × its jitter (--jitters, up), as the profile
--profile of {LINK_KEY} (default '{DEFAULT_PROFILE}': netem's uniform ±jitter, a draw below 0 sent
at once, delivered in order; the reverse link copies it unless the config sets one); and optionally
a third axis, --axis KEY=V1,V2 (any config key, e.g. trajectory.kind=figure8,polyline or
'slip.world_sd_mm_s=[[0,0],[5.71,33.6]]'): one heatmap per value.

Reading a cell: robot side (cuts 0-2, the robot predicts) or controller side (cuts 3-5). Cuts
whose runs are identical are one group ('4=5'). A cut keeps up when its progress ratio's 95%
interval is at or above {PROGRESS_FLAG_RATIO:g} of the ideal run's ('?' when it contains the bar,
'!' when below); the contenders are the cuts at the best of these three levels present in the
cell; a side's best is its first cut by that, then by mean deviation rms. The verdict compares
the two bests by their paired difference robot − controller (run r against run r: 'R−C', with its
95% interval): 'robot only' or 'controller only' where one contends, the other does not, and
the progress difference puts the first ahead; otherwise the side with the lower deviation rms,
'tie' where that interval contains 0; '!' (grey) where every cut falls behind. Below it: each
side's best group and progress, and the best cut (the winning cut overall) with its margin (mm)
over the runner-up, the next group.

The runs are a `wiremote sweep` (OUT/results.csv, OUT/sweep.json; parallel processes or a Dask
cluster; a rerun with the same --out skips finished runs, so a killed map resumes). Writes
OUT/{layout.MAP_TABLE} (one row per cell and cut: mean and 95% CI of deviation rms and progress
ratio, its group and keeps-up, and the cell's verdict with the paired differences) and the heatmaps
(OUT/{layout.MAP_FIGURE}; with --axis, OUT/map-N-KEY=VALUE.png).
"""


def register(subparsers) -> None:
    """The `map` command."""
    p = subparsers.add_parser(
        "map",
        help="the placement map: which cut wins where, over a grid of link conditions",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--means",
        default=_csv(DEFAULT_MEANS_MS),
        metavar="MS,MS,…",
        help=f"wireless delay means (ms), the x axis (default {_csv(DEFAULT_MEANS_MS)})",
    )
    p.add_argument(
        "--jitters",
        default=_csv(DEFAULT_JITTERS_MS),
        metavar="MS,MS,…",
        help=f"wireless delay jitters (ms), the y axis (default {_csv(DEFAULT_JITTERS_MS)})",
    )
    p.add_argument(
        "--profile",
        default=DEFAULT_PROFILE,
        metavar="TEMPLATE",
        help="the wireless link's netem profile, with {mean_ms} and {jitter_ms} in it "
        f"(default '{DEFAULT_PROFILE}')",
    )
    p.add_argument(
        "--axis",
        metavar="KEY=V1,V2,…",
        help="a third axis: values of one config key, as `sweep --grid`; one heatmap per value",
    )
    p.add_argument(
        "--cuts", default=_csv(CUTS), metavar="K,K,…", help=f"the cuts to compare (default {_csv(CUTS)})"
    )
    p.add_argument(
        "--repeats",
        type=REPEATS,
        default=DEFAULT_REPEATS,
        metavar="N",
        help=f"paired runs per cell and cut, at least {MIN_REPEATS} (default {DEFAULT_REPEATS})",
    )
    add_batch_options(p)
    add_batch_output_options(p, "map directory (map.csv, heatmaps, results.csv)")
    p.set_defaults(func=cmd_map)


def cmd_map(args) -> int:
    """Run (or resume) the map, write its table and heatmaps, print the verdicts; 2 for bad input."""
    from wiremote.analysis.figures import placement_map_figures

    try:
        means_ms = parse_times_ms("--means", args.means)
        jitters_ms = parse_times_ms("--jitters", args.jitters)
        axis = parse_axis(args.axis) if args.axis is not None else None
        cuts = parse_cuts(args.cuts)
    except SweepError as e:
        print(f"wiremote map: {e}", file=sys.stderr)
        return 2
    # Held here, in the parent, over the runs, the table and the figures: the worker processes
    # write nothing there. A directory in use is refused in one line (wiremote.cli.main).
    with lock_run_directory(args.out, "map"):
        try:
            outcome = run_map(
                args.out,
                means_ms=means_ms,
                jitters_ms=jitters_ms,
                axis=axis,
                cuts=cuts,
                repeats=args.repeats,
                template=args.profile,
                config_file=args.config,
                overrides=args.overrides,
                seed=args.seed,
                duration_s=args.duration,
                jobs=args.jobs,
                scheduler=args.scheduler,
                progress=args.progress,
            )
        except SweepError as e:
            print(f"wiremote map: {e}", file=sys.stderr)
            return 2
        outcome.files += placement_map_figures(outcome)
    if args.json:
        print(
            json_text(
                {
                    "out": str(outcome.out),
                    "runs": outcome.runs,
                    "executed": outcome.executed,
                    "skipped": outcome.skipped,
                    "repeats": outcome.repeats,
                    "wall_s": outcome.wall_s,
                    "axis": outcome.axis_key,
                    "cells": [c.as_json(outcome.axis_key) for c in outcome.cells],
                    "files": [str(f) for f in outcome.files],
                }
            )
        )
    else:
        print(format_map(outcome.cells, outcome.axis_key))
        print(
            f"ran {outcome.executed}, skipped {outcome.skipped} already in {outcome.out / RESULTS} "
            f"({outcome.wall_s:.1f} s)"
        )
        for f in outcome.files:
            print(f"wrote {f}")
    return 0
