"""`wiremote report RUN_DIR…`: the metrics table and figures of run and sweep directories."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any

from wiremote.analysis.report import (
    ReportError,
    RunData,
    SweepData,
    load,
    make_figures,
    sweep_cells,
    sweep_figures,
)
from wiremote.analysis.summary import format_table
from wiremote.analysis.sweep import SweepError, check_metrics, format_cells
from wiremote.cli.args import DURATION_S, SEED, out_dir
from wiremote.runs.lock import lock_run_directory
from wiremote.runs.writer import json_text


def register(subparsers) -> None:
    """The `report` command: its options are its own (no --print-config: a report runs nothing)."""
    p = subparsers.add_parser(
        "report",
        help="metrics table and plots of run or sweep directories",
        description="For each run directory (from `wiremote sim --out`, `wiremote run` or `wiremote soak`): "
        "print its metrics (result.json, or recomputed from the CSVs when it is missing, with --recompute, "
        "or when --config/--set change the run's config) and write path.png, deviation.png, link_delay.png "
        "and wheels.png into it; with several, also overlay_path.png and overlay_deviation.png (into --out, "
        "else the first directory). For a sweep directory (results.csv): per-cell mean and 95% CI, and each "
        "metric against each swept value, one line per architecture, with confidence bands.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run or sweep directories")
    p.add_argument(
        "--config",
        metavar="FILE.toml",
        help="runs: recompute with this configuration instead of each run's config.toml",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="runs: recompute with this key of the run's config changed (e.g. warmup_s=5); repeatable",
    )
    p.add_argument("--seed", type=SEED, help="runs: recompute with this seed in the run's config")
    p.add_argument(
        "--duration",
        type=DURATION_S,
        metavar="SECONDS",
        help="runs: recompute with duration_s set to this (the measured window ends there)",
    )
    p.add_argument(
        "--out",
        type=out_dir,
        metavar="DIR",
        help="where the overlays of several runs, or the figures of one sweep, go "
        "(default: the first run's directory, the sweep's own)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (each directory's metrics, the figures written) and nothing else",
    )
    p.add_argument(
        "--metric",
        dest="metrics",
        action="append",
        metavar="NAME",
        help="sweeps: column to summarise and plot (default deviation_mm.rms); repeatable",
    )
    p.add_argument(
        "--x",
        dest="x_keys",
        action="append",
        metavar="KEY",
        help="sweeps: grid key on the x axis (default: each one but placement.architecture); repeatable",
    )
    p.add_argument("--no-plots", action="store_true", help="print the metrics only")
    p.add_argument(
        "--recompute",
        action="store_true",
        help="recompute the metrics from the run's CSVs even where result.json is there",
    )
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    """Print the metrics of each directory and write its figures; 2 for a bad directory."""
    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.duration is not None:
        overrides.append(f"duration_s={args.duration}")
    metrics = args.metrics or ["deviation_mm.rms"]
    try:
        loaded = [load(d, overrides, args.config, recompute=args.recompute) for d in args.run_dirs]
    except ReportError as e:
        print(f"wiremote report: {e}", file=sys.stderr)
        return 2
    runs = [x for x in loaded if isinstance(x, RunData)]
    sweeps = [x for x in loaded if isinstance(x, SweepData)]
    for s in sweeps:
        try:
            check_metrics(metrics, s.columns)
        except SweepError as e:
            print(f"wiremote report: {s.directory}: {e}", file=sys.stderr)
            return 2
    out = Path(args.out) if args.out else None
    figures: list[Path] = []
    if not args.no_plots:
        with contextlib.ExitStack() as held:
            # Every directory a figure goes to is held (wiremote.runs.lock), as any writer's; one
            # in use is refused in one line (wiremote.cli.main).
            for directory in _written(runs, sweeps, out):
                held.enter_context(lock_run_directory(directory, "report"))
            if runs:
                figures += make_figures(runs, out)
            try:
                for s in sweeps:
                    figures += sweep_figures(s, metrics, out if len(sweeps) == 1 else None, args.x_keys)
            except ReportError as e:
                print(f"wiremote report: {e}", file=sys.stderr)
                return 2
    summaries: dict[str, dict[str, Any]] = {}
    result: dict[str, Any] = {"runs": summaries, "figures": [str(f) for f in figures]}
    for run in runs:
        summaries[str(run.directory)] = (run.summary or {}) | {"summary_source": run.summary_source}
    for s in sweeps:
        summaries[str(s.directory)] = {
            "mode": "sweep",
            "runs": len(s.rows),
            "cells": sweep_cells(s, metrics),
        }
    if args.json:
        print(json_text(result))
        return 0
    for run in runs:
        print(f"== {run.directory} ({run.summary_source})")
        summary = dict(run.summary or {})
        summary["wall_s"] = summary.get("wall_s") or 0.0
        print(format_table(summary))
    for s in sweeps:
        print(f"== {s.directory} (sweep, {len(s.rows)} runs)")
        print(format_cells(summaries[str(s.directory)]["cells"]))
    for f in figures:
        print(f"figure             {f}")
    return 0


def _written(runs: list[RunData], sweeps: list[SweepData], out: Path | None) -> list[Path]:
    """The directories the figures go to: each run's own, the overlays' (--out, else the first
    run's), each sweep's (--out for a single sweep); each once, in a fixed order."""
    found: list[Path] = [r.directory for r in runs if r.directory is not None]
    if len(runs) > 1 and out is not None:
        found.append(out)
    found += [out if out is not None and len(sweeps) == 1 else s.directory for s in sweeps]
    unique = {os.path.realpath(d): Path(d) for d in found}
    return [unique[k] for k in sorted(unique)]
