"""Load a run directory — simulated (`wiremote sim --out`), real-time (`wiremote run`), soak, or a sweep —
into arrays for the report's table and figures.

Everything here reads the CSV and JSON files a run leaves behind, nothing else,
so a report works on a run made on another machine, or killed half-way (a torn
last line of a CSV is skipped). Times in the returned arrays are true times in
seconds from the run's start: the simulator's virtual time, or for a real-time
run the host's monotonic clock from `run.json`'s `go_ns`; events logged in a
node's own clock are converted with the clock offset and drift the run injected.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wiremote.analysis import metrics as m
from wiremote.config import build
from wiremote.config.schema import Config, resolve
from wiremote.nodes import events as ev
from wiremote.topology import LINK_OF, NODES


class ReportError(ValueError):
    """Not a run directory, or one missing what a report needs; the CLI prints it and exits with 2."""


@dataclass
class LinkSeries:
    kind: np.ndarray  # message type of each datagram
    sent_s: np.ndarray  # true send time, s from the run's start
    delay_ms: np.ndarray  # true one-way delay; NaN: lost


@dataclass
class RunData:
    directory: Path
    mode: str  # sim | realtime | soak
    config: Config
    truth: dict[str, np.ndarray]  # per robot tick: t_s, x_mm, y_mm, theta_rad, cmd_*/actual wheel speeds
    links: dict[str, LinkSeries]
    slip: dict[str, np.ndarray] | None  # the learned slip model: node's events, times in true s
    slip_node: str | None
    summary: dict
    summary_source: str  # result.json | recomputed
    label: str = ""


@dataclass
class SweepData:
    directory: Path
    meta: dict
    columns: list[str]
    rows: list[dict[str, str]] = field(default_factory=list)

    @property
    def grid_keys(self) -> list[str]:
        return list(self.meta.get("grid", {})) or [c[5:] for c in self.columns if c.startswith("grid.")]


def read_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a CSV; a missing file has none, a torn last line is skipped."""
    if not path.exists():
        return [], []
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return [], []
    header = rows[0]
    return header, [r for r in rows[1:] if len(r) == len(header)]


def _columns(path: Path, dtype=float) -> dict[str, np.ndarray]:
    header, rows = read_rows(path)
    if not header:
        return {}
    if not rows:
        return {h: np.zeros(0) for h in header}
    out = {}
    for i, h in enumerate(header):
        try:
            out[h] = np.array([dtype(r[i]) for r in rows])
        except ValueError:
            out[h] = np.array([r[i] for r in rows])
    return out


def is_sweep(directory: Path) -> bool:
    return (Path(directory) / "results.csv").exists()


def load(directory: str | Path, overrides: list[str] | None = None, config_file: str | None = None):
    """A RunData for a run directory, a SweepData for a sweep directory."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ReportError(f"{directory}: not a directory")
    if is_sweep(directory):
        return load_sweep(directory)
    config_path = Path(config_file) if config_file else directory / "config.toml"
    if not config_path.exists():
        raise ReportError(f"{directory}: no config.toml (not a run directory)")
    config = resolve(config_path, overrides or [])
    if (directory / "ground_truth.csv").exists():
        return _load_sim(directory, config, recompute=bool(overrides or config_file))
    if (directory / "robot.ground_truth.csv").exists():
        return _load_realtime(directory, config, recompute=bool(overrides or config_file))
    raise ReportError(f"{directory}: no ground_truth.csv or robot.ground_truth.csv (not a run directory)")


def load_sweep(directory: Path) -> SweepData:
    meta_path = directory / "sweep.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    header, rows = read_rows(directory / "results.csv")
    return SweepData(directory, meta, header, [dict(zip(header, r, strict=True)) for r in rows])


def _result_json(directory: Path) -> dict | None:
    path = directory / "result.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # killed while writing it: recompute


def _to_true_ns(config: Config, node: str, local_ns: np.ndarray) -> np.ndarray:
    spec = build.clock_spec(config, node)
    local = np.asarray(local_ns, dtype=np.float64)
    return (local - spec.offset_s * 1e9) / (1.0 + spec.drift_ppm * 1e-6)


def _slip(directory: Path, config: Config, origin_ns: float) -> tuple[dict | None, str | None]:
    for node in ("controller", "robot"):
        cols = _columns(directory / f"{node}.SlipLearned.csv")
        if cols and len(cols["t_ns"]):
            cols["t_s"] = (_to_true_ns(config, node, cols.pop("t_ns")) - origin_ns) * 1e-9
            return cols, node
    return None, None


def _load_sim(directory: Path, config: Config, recompute: bool) -> RunData:
    truth = _columns(directory / "ground_truth.csv")
    links: dict[str, LinkSeries] = {}
    header, rows = read_rows(directory / "links.csv")
    by_link: dict[str, list] = {}
    for r in rows:
        by_link.setdefault(r[0], []).append(r)
    for name, rs in by_link.items():
        sent = np.array([int(r[2]) for r in rs], dtype=np.int64)
        released = np.array([int(r[3]) for r in rs], dtype=np.int64)
        delay = np.where(released >= 0, (released - sent) * 1e-6, np.nan)
        links[name] = LinkSeries(np.array([r[1] for r in rs]), sent * 1e-9, delay)
    slip, slip_node = _slip(directory, config, 0.0)
    summary = None if recompute else _result_json(directory)
    source = "result.json"
    if summary is None:
        summary, source = _recompute(directory, config, "sim", truth, links, {}), "recomputed"
    return RunData(directory, "sim", config, truth, links, slip, slip_node, summary, source)


def _load_realtime(directory: Path, config: Config, recompute: bool) -> RunData:
    raw = _columns(directory / "robot.ground_truth.csv")
    run_json = directory / "run.json"
    origin_ns = (
        float(json.loads(run_json.read_text())["go_ns"]) if run_json.exists() else float(raw["t_ns"][0])
    )
    keep = raw["t_ns"] >= origin_ns
    truth = {k: v[keep] for k, v in raw.items() if k not in ("t_ns", "local_ns")}
    truth["t_s"] = (raw["t_ns"][keep] - origin_ns) * 1e-9
    # Each datagram sent matched with its arrival by (stream, seq); true times from the injected clocks.
    links: dict[str, LinkSeries] = {}
    tx = {n: read_rows(directory / f"{n}.tx.csv")[1] for n in NODES}
    rx = {n: read_rows(directory / f"{n}.rx.csv")[1] for n in NODES}
    for (sender, receiver), link in LINK_OF.items():
        sent_rows = [r for r in tx[sender] if r[1] == receiver]
        if not sent_rows:
            continue
        arrived: dict[tuple[str, int], int] = {}
        for r in rx[receiver]:
            if r[1] == sender:
                arrived.setdefault((r[2], int(r[3])), int(r[0]))
        sent_true = _to_true_ns(config, sender, np.array([int(r[4]) for r in sent_rows]))
        local_rx = np.array([arrived.get((r[2], int(r[3])), -1) for r in sent_rows], dtype=np.int64)
        rx_true = np.where(local_rx >= 0, _to_true_ns(config, receiver, local_rx), np.nan)
        links[link] = LinkSeries(
            np.array([r[2] for r in sent_rows]), (sent_true - origin_ns) * 1e-9, (rx_true - sent_true) * 1e-6
        )
    slip, slip_node = _slip(directory, config, origin_ns)
    summary = None if recompute else _result_json(directory)
    mode = (summary or {}).get("mode") or ("soak" if any(directory.glob("soak*")) else "realtime")
    source = "result.json"
    if summary is None:
        # Datagrams of the last second may still have been in flight at the stop: leave them out.
        end_s = truth["t_s"][-1] if len(truth["t_s"]) else 0.0
        trimmed = {}
        for name, s in links.items():
            ok = s.sent_s >= 0
            ok &= (s.sent_s <= end_s - 1.0) | ~np.isnan(s.delay_ms)
            trimmed[name] = LinkSeries(s.kind[ok], s.sent_s[ok], s.delay_ms[ok])
        summary = _recompute(directory, config, mode, truth, trimmed, {"robot": origin_ns})
        source = "recomputed"
    return RunData(directory, mode, config, truth, links, slip, slip_node, summary, source)


def _recompute(directory: Path, config: Config, mode: str, truth, links, origins) -> dict:
    """The metrics of a run from its CSVs (as `sim --json` / `run --json` compute them from memory).

    Differences from a run's own result.json: a link's drops are counted, not classified by
    reason (links.csv records only that a datagram was lost), and a real-time run's sender delay
    is the true one-way delay rather than the controller's clock-synchronised estimate."""
    deviation = m.deviation_series(build.path(config), truth["x_mm"], truth["y_mm"])
    link_out = {}
    for name, s in links.items():
        ok = ~np.isnan(s.delay_ms)
        sent_ns = np.round(s.sent_s * 1e9).astype(np.int64)
        released_ns = np.where(ok, sent_ns + np.round(np.nan_to_num(s.delay_ms) * 1e6).astype(np.int64), -1)
        lost = int((~ok).sum())
        link_out[name] = (sent_ns, released_ns, {"lost": lost} if lost else {})
    summaries = {name: m.link_summary(*v) for name, v in link_out.items()}
    stage = links.get("controller_robot")
    sender = m.sender_summary(config["sender.strategy"], [], [])
    if stage is not None:
        is_stage = np.isin(stage.kind, list(m.STAGE_NAMES))
        sent_ns, released_ns, _ = link_out["controller_robot"]
        sent, released = sent_ns[is_stage], released_ns[is_stage]
        delivered = released >= 0
        sender = m.sender_summary(
            config["sender.strategy"], sent, (released[delivered] - sent[delivered]) * 1e-6
        ) | m.age_summary(sent, released)
    origin = origins.get("robot", 0.0)
    robot_events: list = []
    for r in read_rows(directory / "robot.Tick.csv")[1]:
        if _to_true_ns(config, "robot", np.array([int(r[0])]))[0] >= origin:
            robot_events.append(ev.Tick(int(r[0]), int(r[1]), float(r[2]), float(r[3])))
    for r in read_rows(directory / "robot.Watchdog.csv")[1]:
        robot_events.append(ev.Watchdog(int(r[0]), int(r[1]), int(r[2])))
    rejected = {
        node: [ev.Rejected(int(r[0]), r[1], r[2]) for r in read_rows(directory / f"{node}.Rejected.csv")[1]]
        for node in NODES
    }
    from wiremote.nodes.pipeline import Placement

    placement = Placement.parse(config["placement.architecture"])
    return {
        "architecture": placement.name,
        "cut": placement.cut,
        "seed": config["seed"],
        "duration_s": config["duration_s"],
        "wall_s": None,
        "mode": mode,
        "deviation_mm": m.deviation_summary(truth["t_s"], deviation, config["warmup_s"]),
        "links": summaries,
        "sender": sender,
        "robot": m.robot_summary(robot_events),
        "rejected": m.rejected_summary(rejected),
    }


def deviation_of(run: RunData) -> np.ndarray:
    return m.deviation_series(build.path(run.config), run.truth["x_mm"], run.truth["y_mm"])


def label_of(run: RunData, others: list[RunData]) -> str:
    """A short legend label: the architecture, plus whatever config keys differ between the runs."""
    parts = [f"{run.summary.get('architecture', '?')} ({run.mode})"]
    if len(others) > 1:
        base = run.config.as_dict()
        differing = sorted(
            k
            for k in base
            if k not in ("placement.architecture", "seed")
            and not k.startswith("links.controller_camera")
            and not k.startswith("links.robot_controller")
            and any(o.config.as_dict().get(k) != base[k] for o in others)
        )
        parts += [f"{k.split('.')[-1]}={base[k]}" for k in differing[:2]]
        if len({o.config["seed"] for o in others}) > 1:
            parts.append(f"seed {run.config['seed']}")
    return ", ".join(parts)


# --- the `wiremote report` command ------------------------------------------------------------

RUN_FIGURES = ("path.png", "deviation.png", "link_delay.png", "wheels.png")


def make_figures(runs: list[RunData], out: Path | None = None) -> list[Path]:
    """Each run's figures in its directory; with several runs, the overlays in `out` (or the first dir)."""
    from wiremote.analysis import figures as fg

    written = []
    for run in runs:
        label = [label_of(run, [run])]
        written.append(fg.path_figure([run], label, run.directory / "path.png"))
        written.append(fg.deviation_figure([run], label, run.directory / "deviation.png"))
        written.append(fg.link_delay_figure(run, run.directory / "link_delay.png"))
        written.append(fg.wheels_figure(run, run.directory / "wheels.png"))
    if len(runs) > 1:
        target = Path(out) if out else runs[0].directory
        labels = [label_of(r, runs) for r in runs]
        written.append(fg.path_figure(runs, labels, target / "overlay_path.png"))
        written.append(fg.deviation_figure(runs, labels, target / "overlay_deviation.png"))
    return written


def sweep_figures(
    sweep: SweepData, metrics: list[str], out: Path | None = None, x_keys: list[str] | None = None
) -> list[Path]:
    from wiremote.analysis import figures as fg

    target = Path(out) if out else sweep.directory
    written = []
    others = x_keys or [k for k in sweep.grid_keys if k != "placement.architecture"] or sweep.grid_keys[:1]
    unknown = [k for k in others if k not in sweep.grid_keys]
    if unknown:
        raise ReportError(
            f"--x {unknown[0]}: not a grid key of {sweep.directory} ({', '.join(sweep.grid_keys)})"
        )
    for metric in metrics:
        for x_key in others:
            name = f"{metric.replace('.', '_')}_vs_{x_key.replace('.', '_')}.png"
            written.append(fg.sweep_figure(sweep, target / name, metric, x_key))
    return written


def sweep_cells(sweep: SweepData, metrics: list[str]) -> list[dict]:
    from wiremote.analysis.sweep import cell_summaries

    grids = []
    for k in sweep.grid_keys:
        values = sweep.meta.get("grid", {}).get(k) or list(
            dict.fromkeys(r.get(f"grid.{k}", "") for r in sweep.rows)
        )
        grids.append((k, values))
    return cell_summaries(sweep.rows, grids, metrics)


def register(subparsers, add_run_options) -> None:
    p = subparsers.add_parser(
        "report",
        help="metrics table and plots of run or sweep directories",
        description="For each run directory (from `wiremote sim --out`, `wiremote run` or `wiremote soak`): "
        "print its metrics (result.json, or recomputed from the CSVs when it is missing or when --config/"
        "--set change the run's config) and write path.png, deviation.png, link_delay.png and wheels.png "
        "into it; with several, also overlay_path.png and overlay_deviation.png (into --out, else the first "
        "directory). For a sweep directory (results.csv): per-cell mean and 95% CI, and each metric against "
        "each swept value, one line per architecture, with confidence bands.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run or sweep directories")
    add_run_options(p)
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
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    import sys

    from wiremote.analysis.summary import format_table
    from wiremote.analysis.sweep import format_cells

    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.duration is not None:
        overrides.append(f"duration_s={args.duration}")
    metrics = args.metrics or ["deviation_mm.rms"]
    try:
        loaded = [load(d, overrides, args.config) for d in args.run_dirs]
    except ReportError as e:
        print(f"wiremote report: {e}", file=sys.stderr)
        return 2
    runs = [x for x in loaded if isinstance(x, RunData)]
    sweeps = [x for x in loaded if isinstance(x, SweepData)]
    out = Path(args.out) if args.out else None
    figures: list[Path] = []
    if not args.no_plots:
        if runs:
            figures += make_figures(runs, out)
        try:
            for s in sweeps:
                figures += sweep_figures(s, metrics, out if len(sweeps) == 1 else None, args.x_keys)
        except ReportError as e:
            print(f"wiremote report: {e}", file=sys.stderr)
            return 2
    result: dict[str, Any] = {"runs": {}, "figures": [str(f) for f in figures]}
    for run in runs:
        result["runs"][str(run.directory)] = run.summary | {"summary_source": run.summary_source}
    for s in sweeps:
        result["runs"][str(s.directory)] = {
            "mode": "sweep",
            "runs": len(s.rows),
            "cells": sweep_cells(s, metrics),
        }
    if args.json:
        print(json.dumps(result))
        return 0
    for run in runs:
        print(f"== {run.directory} ({run.summary_source})")
        summary = dict(run.summary)
        summary["wall_s"] = summary.get("wall_s") or 0.0
        print(format_table(summary))
    for s in sweeps:
        print(f"== {s.directory} (sweep, {len(s.rows)} runs)")
        print(format_cells(result["runs"][str(s.directory)]["cells"]))
    for f in figures:
        print(f"figure             {f}")
    return 0
