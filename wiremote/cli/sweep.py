"""`wiremote sweep`: a grid of simulated runs in parallel (the logic is wiremote.analysis.sweep)."""

from __future__ import annotations

import argparse
import sys

from wiremote.analysis.sweep import DEFAULT_METRICS, RESULTS, SweepError, format_cells, parse_grid, run_sweep
from wiremote.cli.args import DURATION_S, JOBS, MAX_JOBS, MAX_JOBS_PER_CPU, REPEATS, SEED, out_dir
from wiremote.runs.lock import lock_run_directory
from wiremote.runs.writer import json_text


def add_batch_options(p: argparse.ArgumentParser) -> None:
    """What every batch of simulated runs takes (`sweep`, `map`): the base config, seed and length,
    and where the runs go (local processes or a Dask scheduler)."""
    p.add_argument("--config", metavar="FILE.toml", help="base configuration file (TOML)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="base override; repeatable",
    )
    p.add_argument("--seed", type=SEED, help="base seed the runs' seeds are derived from")
    p.add_argument(
        "--duration", type=DURATION_S, metavar="SECONDS", help="length of each run (default the config's)"
    )
    p.add_argument(
        "--jobs",
        type=JOBS,
        metavar="J",
        help=f"parallel processes (default: one per CPU; at most {MAX_JOBS_PER_CPU} per CPU, "
        f"{MAX_JOBS} here)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on this Dask distributed scheduler (tcp://host:8786) instead; needs wiremote[cluster]",
    )


def add_batch_output_options(p: argparse.ArgumentParser, out_help: str) -> None:
    """--out (required), --json and --progress of a batch of runs."""
    p.add_argument("--out", type=out_dir, required=True, metavar="DIR", help=out_help)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: when stderr is a terminal)",
    )


def register(subparsers) -> None:
    """The `sweep` command."""
    p = subparsers.add_parser(
        "sweep",
        help="a grid of simulated runs in parallel, with a progress bar",
        description="Simulate every combination of the --grid values, --repeats times each (seeds derived "
        "from --seed), in parallel processes or on a Dask cluster (--scheduler). One row per run goes to "
        "OUT/results.csv as soon as it finishes (the grid values, the seed and every metric of "
        "`wiremote sim --json`, flattened with dotted names); a rerun with the same --out skips the runs "
        "already there. Prints the mean and 95% confidence interval (Student's t) of each cell.",
    )
    p.add_argument(
        "--grid",
        dest="grids",
        action="append",
        default=[],
        metavar="KEY=V1,V2,…",
        help="values of one config key, comma-separated TOML literals (else strings), or a TOML list "
        'for values with commas: \'links.controller_robot=["delay 5ms", "delay 50ms 40ms"]\'; repeatable',
    )
    p.add_argument("--repeats", type=REPEATS, default=3, metavar="N", help="runs per cell (default 3)")
    add_batch_options(p)
    p.add_argument(
        "--paired",
        action="store_true",
        help="run r of every cell gets the same seed (common random numbers, for comparing cells)",
    )
    p.add_argument(
        "--metric",
        dest="metrics",
        action="append",
        metavar="NAME",
        help=f"column to summarise per cell, dotted (default {', '.join(DEFAULT_METRICS)}); repeatable",
    )
    add_batch_output_options(p, "sweep directory (results.csv, sweep.json)")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    """Run (or resume) a sweep and print its cells; 2 for a bad grid or option, or a directory in
    use by another writer."""
    try:
        grids = [parse_grid(g) for g in args.grids]
        if args.jobs is not None and args.jobs < 1:
            raise SweepError(f"--jobs {args.jobs}: expected at least 1")
    except SweepError as e:
        print(f"wiremote sweep: {e}", file=sys.stderr)
        return 2
    try:
        # Held here, in the parent, for the whole sweep: the worker processes write nothing there.
        # A directory in use is refused in one line (wiremote.cli.main).
        with lock_run_directory(args.out, "sweep"):
            outcome = run_sweep(
                grids,
                args.repeats,
                args.out,
                config_file=args.config,
                overrides=args.overrides,
                seed=args.seed,
                duration_s=args.duration,
                jobs=args.jobs,
                scheduler=args.scheduler,
                paired=args.paired,
                metrics=args.metrics or DEFAULT_METRICS,
                progress=args.progress,
            )
    except SweepError as e:
        print(f"wiremote sweep: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(
            json_text(
                {
                    "out": str(outcome.out),
                    "executed": outcome.executed,
                    "skipped": outcome.skipped,
                    "wall_s": outcome.wall_s,
                    "cells": outcome.cells,
                }
            )
        )
    else:
        print(format_cells(outcome.cells))
        print(
            f"ran {outcome.executed}, skipped {outcome.skipped} already in {outcome.out / RESULTS} "
            f"({outcome.wall_s:.1f} s)"
        )
    return 0
