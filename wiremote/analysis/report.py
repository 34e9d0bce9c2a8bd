"""What `wiremote report` shows of run and sweep directories: the summary (result.json, or
recomputed from the CSVs by the one summary builder) and the figures.

The directories are read by wiremote.runs.reader, the one reader of every mode; the command line
itself is wiremote.cli.report.
"""

from __future__ import annotations

from pathlib import Path

from wiremote.analysis import figures as fg
from wiremote.analysis.summary import deviation_of, format_table, summarise
from wiremote.analysis.sweep import cell_summaries
from wiremote.config.resolution import resolve
from wiremote.runs import layout
from wiremote.runs.reader import (
    MAX_JSON_BYTES,
    RunData,
    RunDirectoryError,
    SweepData,
    is_sweep,
    read_json,
    read_run,
    read_sweep,
)
from wiremote.runs.writer import finite
from wiremote.topology import REVERSE_OF

__all__ = [
    "RUN_FIGURES",
    "ReportError",
    "RunData",
    "SweepData",
    "deviation_of",
    "label_of",
    "load",
    "make_figures",
    "sweep_cells",
    "sweep_figures",
]

# Not a run directory, or one missing what a report needs; the CLI prints it and exits with 2.
ReportError = RunDirectoryError


def load(
    directory: str | Path,
    overrides: list[str] | None = None,
    config_file: str | None = None,
    recompute: bool = False,
) -> RunData | SweepData:
    """A RunData (with its summary) for a run directory, a SweepData for a sweep directory.

    The summary is the run's result.json, or recomputed from the CSVs when it is missing or
    torn, when `recompute` is set, or when --config/--set change the run's config."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ReportError(f"{directory}: not a directory")
    if is_sweep(directory):
        return read_sweep(directory)
    config = None
    if overrides or config_file:
        config_path = Path(config_file) if config_file else directory / layout.CONFIG
        if not config_path.exists():
            raise ReportError(f"{directory}: no {layout.CONFIG} (not a run directory)")
        config = resolve(config_path, overrides or [])
    run = read_run(directory, config)
    if not len(run.truth["t_s"]):  # a header alone: no metric or figure to show, only nulls
        raise ReportError(f"{directory}: no ground truth rows in the measured window: nothing to report")
    summary = None if recompute or config is not None else _result_json(directory)
    if summary is None:
        run.summary, run.summary_source = summarise(run), "recomputed"
    else:
        run.summary, run.summary_source = summary, "result.json"
    return run


def _result_json(directory: Path) -> dict | None:
    """result.json; None when missing or torn (killed while writing it: recompute)."""
    path = directory / layout.RESULT
    if not path.exists():
        return None
    summary = read_json(path, MAX_JSON_BYTES)
    if summary is not None:
        summary = finite(summary)  # Python's json reads NaN and Infinity: shown as null, as written now
        try:
            format_table({**summary, "wall_s": summary.get("wall_s") or 0.0})  # what report shows
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise ReportError(f"{path}: not a run summary ({type(e).__name__}: {e})") from None
    return summary


def label_of(run: RunData, others: list[RunData]) -> str:
    """A short legend label: the architecture, plus whatever config keys differ between the runs."""
    parts = [f"{(run.summary or {}).get('architecture', '?')} ({run.mode})"]
    if len(others) > 1:
        base = run.config.as_dict()
        differing = sorted(
            k
            for k in base
            if k not in ("placement.architecture", "seed")
            and not any(k.startswith(f"links.{reverse}") for reverse in REVERSE_OF.values())
            and any(o.config.as_dict().get(k) != base[k] for o in others)
        )
        parts += [f"{k.split('.')[-1]}={base[k]}" for k in differing[:2]]
        if len({o.config["seed"] for o in others}) > 1:
            parts.append(f"seed {run.config['seed']}")
    return ", ".join(parts)


# --- figures -----------------------------------------------------------------------------------

RUN_FIGURES = ("path.png", "deviation.png", "link_delay.png", "wheels.png")


def _directory_of(run: RunData) -> Path:
    if run.directory is None:  # a simulation held in memory only
        raise ReportError("figures need a run directory (sim --out DIR)")
    return run.directory


def make_figures(runs: list[RunData], out: Path | None = None) -> list[Path]:
    """Each run's figures in its directory; with several runs, the overlays in `out` (or the first dir)."""
    written = []
    for run in runs:
        directory = _directory_of(run)
        label = [label_of(run, [run])]
        written.append(fg.path_figure([run], label, directory / "path.png"))
        written.append(fg.deviation_figure([run], label, directory / "deviation.png"))
        written.append(fg.link_delay_figure(run, directory / "link_delay.png"))
        written.append(fg.wheels_figure(run, directory / "wheels.png"))
    if len(runs) > 1:
        target = Path(out) if out else _directory_of(runs[0])
        labels = [label_of(r, runs) for r in runs]
        written.append(fg.path_figure(runs, labels, target / "overlay_path.png"))
        written.append(fg.deviation_figure(runs, labels, target / "overlay_deviation.png"))
    return written


def sweep_figures(
    sweep: SweepData, metrics: list[str], out: Path | None = None, x_keys: list[str] | None = None
) -> list[Path]:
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
    grids = []
    for k in sweep.grid_keys:
        values = sweep.meta.get("grid", {}).get(k) or list(
            dict.fromkeys(r.get(f"grid.{k}", "") for r in sweep.rows)
        )
        grids.append((k, values))
    return cell_summaries(sweep.rows, grids, metrics)
