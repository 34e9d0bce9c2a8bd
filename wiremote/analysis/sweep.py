"""`wiremote sweep`: every combination of some config values × repeats, simulated in parallel.

    wiremote sweep --grid placement.architecture=controller,robot \\
                   --grid 'links.controller_robot=["delay 5ms", "delay 50ms 40ms"]' \\
                   --repeats 5 --duration 30 --jobs 2 --out sweeps/demo

Each run is exactly `wiremote sim --json` for its config and seed; its flattened
JSON is appended to `DIR/results.csv` as soon as it finishes, one whole line per
run, so a killed sweep keeps every finished run and a rerun with the same
`--out` skips them. `DIR/sweep.json` records the base configuration; a rerun
with a different base is refused (a new `--out` is needed), while a rerun with
more grid values or repeats only runs what is new.

Seeds: run r of a cell gets a seed drawn from `numpy.random.SeedSequence(seed,
spawn_key=(hash of the cell's values), r)`, so a run's seed depends only on the
base seed, its own grid values and r — not on the grid's order or on the
other values — and stays the same when a sweep is extended. `--paired` keys the
seed by r alone (common random numbers: run r of every cell sees the same slip
and link draws, which removes most of the noise from differences between cells).

This module is orchestration, not the pure core: the process pool (or the Dask
cluster of `--scheduler`), the progress bar and the sweep's wall-clock time live
here. Each run itself is the deterministic simulator.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import sys
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from netem.traces import InputFileError, one_line, read_bounded_bytes, read_bounded_text
from wiremote.analysis.metrics import FLAG_MARK, PROGRESS_FLAG_RATIO
from wiremote.config.resolution import resolve
from wiremote.config.schema import _toml_value, parse_override, read_toml
from wiremote.runs import layout
from wiremote.runs.reader import RunDirectoryError, check_sweep_meta
from wiremote.runs.writer import json_text

__all__ = [
    "DEFAULT_METRICS",
    "check_metrics",
    "FIXED_COLUMNS",
    "GRID_PREFIX",
    "META",
    "RESULTS",
    "ResultsTable",
    "RunSpec",
    "SweepError",
    "SweepOutcome",
    "cell_summaries",
    "cells",
    "flatten_summary",
    "format_cells",
    "mean_ci95",
    "parse_grid",
    "plan",
    "row_of",
    "run_key",
    "run_one",
    "run_seed",
    "run_sweep",
    "value_text",
]

RESULTS = layout.SWEEP_RESULTS
META = layout.SWEEP_META
FIXED_COLUMNS = ("repeat", "seed")
GRID_PREFIX = "grid."
DEFAULT_METRICS = ("deviation_mm.rms", "deviation_mm.p95", "progress.ratio")
# The column a cell's flag reads: its runs' mean progress ratio to the ideal run.
PROGRESS_RATIO = "progress.ratio"
# Limits of one sweep: every run is planned (and its RunSpec held) before the first one starts.
MAX_REPEATS = 10_000
MAX_RUNS = 100_000
DASK_CONNECT_TIMEOUT_S = 10.0
# results.csv and sweep.json: MAX_RUNS rows of 2.5 kB (a row is about 1.6 kB) fit. Held as text
# cells, about ten times the file in memory, so no larger: 1 GiB would have taken 10 GB.
MAX_RESULTS_BYTES = 256 << 20


class SweepError(ValueError):
    """Bad sweep input; the CLI prints the one line and exits with status 2."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


# --- the grid -----------------------------------------------------------------------------------


def parse_grid(item: str) -> tuple[str, list]:
    """KEY=V1,V2,… (each value a TOML literal, else a string) or KEY=[TOML list] for values with commas."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise SweepError(f"--grid {item!r}: expected KEY=V1,V2,… or KEY=[V1, V2, …]")
    if key == "seed":
        raise SweepError("--grid seed: seeds come from --seed and --repeats, not from a grid")
    if any(ord(c) < 0x20 and c != "\t" or ord(c) == 0x7F for c in raw):
        raise SweepError(f"--grid {key}: a control character in the values, expected one line")
    raw = raw.strip()
    values = None
    if raw.startswith("["):
        try:
            values = tomllib.loads(f"v = {raw}")["v"]
        except ValueError:  # TOMLDecodeError, or an integer beyond Python's digit limit
            values = None  # e.g. [1,2],[3,4]: fall back to comma splitting below (which says why)
    if values is None:
        values = [parse_override(f"{key}={part.strip()}")[1] for part in _split_top_level(raw)]
    if not values or any(v == "" for v in values):
        raise SweepError(f"--grid {item!r}: expected at least one value and no empty ones")
    if len({value_text(v) for v in values}) != len(values):
        raise SweepError(f"--grid {item!r}: a value is repeated")
    return key, values


def _split_top_level(raw: str) -> list[str]:
    """Split on commas outside brackets and quotes, so `[1,2],[3,4]` is two values."""
    parts, depth, quote, start = [], 0, None, 0
    for i, c in enumerate(raw):
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == "," and depth == 0:
            parts.append(raw[start:i])
            start = i + 1
    parts.append(raw[start:])
    return parts


def value_text(value: Any) -> str:
    """How a grid value is written in results.csv (and matched on resume): strings as is, else JSON."""
    return value if isinstance(value, str) else json.dumps(value)


def cells(grids: list[tuple[str, list]]) -> list[dict[str, Any]]:
    """Every combination of the grid values, first grid outermost."""
    keys = [k for k, _ in grids]
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in grids))]


def run_seed(base_seed: int, cell: dict[str, Any], repeat: int, paired: bool = False) -> int:
    """The seed of run `repeat` of `cell`: stable under reordering and extension of the grid."""
    if paired:
        key: tuple[int, ...] = (repeat,)
    else:
        canon = json.dumps(sorted((k, value_text(v)) for k, v in cell.items())).encode()
        digest = hashlib.sha256(canon).digest()
        key = (*np.frombuffer(digest[:16], dtype=np.uint32).tolist(), repeat)
    state = np.random.SeedSequence(base_seed, spawn_key=key).generate_state(1, np.uint32)
    return int(state[0]) & 0x7FFF_FFFF  # 31 bits: every consumer of `seed` takes it


@dataclass(frozen=True)
class RunSpec:
    """One run, everything a worker (local or on a cluster) needs: picklable, no file access."""

    base_tree: dict  # the --config file's contents (read once, by the submitting process)
    overrides: tuple[str, ...]  # --set, then the cell's values, as KEY=TOML
    seed: int
    duration_s: float | None
    cell: dict = field(default_factory=dict)
    repeat: int = 0

    def config(self):
        return resolve(None, self.overrides, seed=self.seed, duration_s=self.duration_s, base=self.base_tree)


def run_one(spec: RunSpec) -> dict:
    """Simulate one run and return its `--json` object (the same as `wiremote sim --json`)."""
    from wiremote.analysis.summary import sim_summary
    from wiremote.sim.simulator import simulate

    return sim_summary(simulate(spec.config(), keep_events=True, wall_clock=time.perf_counter))


# --- results.csv ------------------------------------------------------------------------------


def flatten_summary(summary: dict, prefix: str = "") -> dict[str, Any]:
    """{"deviation_mm": {"rms": 1.0}} → {"deviation_mm.rms": 1.0}."""
    flat: dict[str, Any] = {}
    for name, value in summary.items():
        key = f"{prefix}{name}"
        if isinstance(value, dict):
            flat.update(flatten_summary(value, key + "."))
        else:
            flat[key] = value
    return flat


def _cell_text(value: Any) -> str:
    if isinstance(value, np.generic):
        value = value.item()  # numpy scalars as the Python numbers JSON shows
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(float(value))  # exact round trip
    if isinstance(value, (list, dict)):
        return json_text(value)
    return str(value)


def row_of(spec: RunSpec, summary: dict) -> dict[str, str]:
    row = {"repeat": str(spec.repeat), "seed": str(spec.seed)}
    row.update({GRID_PREFIX + k: value_text(v) for k, v in spec.cell.items()})
    for key, value in flatten_summary(summary).items():
        if key != "seed":
            row[key] = _cell_text(value)
    return row


def run_key(cell_texts: dict[str, str], repeat: int | str) -> tuple:
    return (tuple(sorted(cell_texts.items())), int(repeat))


class ResultsTable:
    """results.csv: a whole line appended per run; the header grows (rewritten) when a run has new keys."""

    def __init__(self, path: Path):
        self.path = path
        self.columns: list[str] = []
        self.rows: list[dict[str, str]] = []
        if path.exists():
            self._load()

    def _load(self) -> None:
        try:
            data = read_bounded_bytes(str(self.path), MAX_RESULTS_BYTES)
            text = data.decode()
            if "\0" in text:
                raise ValueError("binary content")
        except InputFileError as e:
            raise SweepError(str(e)) from None
        except ValueError as e:  # UnicodeDecodeError too
            raise SweepError(f"{self.path}: not a results table ({e})") from None
        complete = text if text.endswith("\n") else text[: text.rfind("\n") + 1]  # drop a torn last line
        try:
            records = list(csv.reader(io.StringIO(complete)))
        except csv.Error as e:
            raise SweepError(f"{self.path}: not CSV ({e})") from None
        if not records:
            return
        header = records[0]
        if "repeat" not in header:
            raise SweepError(f"{self.path}: no column 'repeat', not a sweep's results table")
        self.columns = header
        self.rows = [dict(zip(header, r, strict=True)) for r in records[1:] if len(r) == len(header)]
        for n, r in enumerate(self.rows):
            if not (r["repeat"].isascii() and r["repeat"].isdigit()):
                raise SweepError(f"{self.path}: row {n + 1}: repeat {r['repeat']!r}, expected an integer")
        if complete != text:
            self._rewrite()

    def grid_keys(self) -> list[str]:
        return [c[len(GRID_PREFIX) :] for c in self.columns if c.startswith(GRID_PREFIX)]

    def keys_done(self) -> set[tuple]:
        done = set()
        for r in self.rows:
            texts = {c[len(GRID_PREFIX) :]: v for c, v in r.items() if c.startswith(GRID_PREFIX) and v != ""}
            done.add(run_key(texts, r["repeat"]))
        return done

    def _line(self, row: dict[str, str]) -> str:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([row.get(c, "") for c in self.columns])
        return buf.getvalue()

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".csv.tmp")
        header = io.StringIO()
        csv.writer(header, lineterminator="\n").writerow(self.columns)
        tmp.write_text(header.getvalue() + "".join(self._line(r) for r in self.rows))
        os.replace(tmp, self.path)  # atomic: a reader sees the old table or the new one

    def append(self, row: dict[str, str]) -> None:
        new = [c for c in row if c not in self.columns]
        self.rows.append(row)
        if new or not self.path.exists():
            # Fixed and grid columns first, then metrics in order of first appearance.
            grid = [c for c in new if c.startswith(GRID_PREFIX)]
            rest = [c for c in new if c not in grid and c not in FIXED_COLUMNS]
            old_grid = [c for c in self.columns if c.startswith(GRID_PREFIX)]
            old_rest = [c for c in self.columns if c not in old_grid and c not in FIXED_COLUMNS]
            self.columns = [*FIXED_COLUMNS, *old_grid, *grid, *old_rest, *rest]
            self._rewrite()
            return
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            data = self._line(row).encode()
            while data:
                data = data[os.write(fd, data) :]
        finally:
            os.close(fd)


# --- the sweep --------------------------------------------------------------------------------


@dataclass
class SweepOutcome:
    out: Path
    executed: int  # runs simulated by this invocation
    skipped: int  # runs already in results.csv
    wall_s: float
    cells: list[dict]  # per cell: grid values, n, mean and 95% CI of each metric


def plan(
    grids: list[tuple[str, list]],
    repeats: int,
    *,
    config_file: str | None = None,
    overrides: Iterable[str] = (),
    seed: int | None = None,
    duration_s: float | None = None,
    paired: bool = False,
) -> tuple[dict, list[RunSpec]]:
    """The base configuration and every run of the sweep, validated (a bad value fails before any run)."""
    if not 1 <= repeats <= MAX_REPEATS:
        raise SweepError(f"--repeats {repeats}: expected 1 to {MAX_REPEATS}")
    if not grids:
        raise SweepError("expected at least one --grid KEY=V1,V2,…")
    keys = [k for k, _ in grids]
    if len(set(keys)) != len(keys):
        raise SweepError(f"--grid: a key is given twice ({', '.join(k for k in keys if keys.count(k) > 1)})")
    total = repeats * math.prod(len(values) for _, values in grids)
    if total > MAX_RUNS:
        raise SweepError(f"{total} runs ({repeats} per cell): expected at most {MAX_RUNS}")
    base_tree = read_toml(config_file) if config_file is not None else {}
    overrides = tuple(overrides)
    base = resolve(None, overrides, seed=seed, duration_s=duration_s, base=base_tree)
    specs = []
    for cell in cells(grids):
        cell_overrides = tuple(f"{k}={_toml_value(v)}" for k, v in cell.items())
        for r in range(repeats):
            spec = RunSpec(
                base_tree,
                overrides + cell_overrides,
                run_seed(base["seed"], cell, r, paired),
                base["duration_s"],
                cell,
                r,
            )
            if r == 0:
                spec.config()  # validate the cell once
            specs.append(spec)
    meta = {
        "base": base.as_dict(),
        "grid": {k: [value_text(v) for v in vs] for k, vs in grids},
        "repeats": repeats,
        "paired": paired,
    }
    return meta, specs


def _check_meta(out: Path, meta: dict) -> None:
    path = out / META
    if path.exists():
        old = _read_meta(path)
        if old.get("base") != meta["base"] or old.get("paired") != meta["paired"]:
            changed = sorted(
                k
                for k in set(old.get("base", {})) | set(meta["base"])
                if old["base"].get(k) != meta["base"].get(k)
            )
            what = ", ".join(changed) if changed else "paired"
            raise SweepError(
                f"{out}: its results were made with a different base configuration ({what}); use a new --out"
            )
        grid = old.get("grid", {})
        for k, vs in meta["grid"].items():
            grid[k] = list(dict.fromkeys([*grid.get(k, []), *vs]))
        meta = dict(meta, grid=grid, repeats=max(meta["repeats"], old.get("repeats", 0)))
    path.write_text(json_text(meta, indent=2) + "\n")


def _read_meta(path: Path) -> dict:
    """A sweep.json as written by _check_meta; SweepError with one line for anything else."""
    try:
        meta = json.loads(read_bounded_text(str(path), MAX_RESULTS_BYTES))
    except InputFileError as e:
        raise SweepError(str(e)) from None
    except ValueError as e:  # JSONDecodeError, or a number beyond Python's digit limit
        raise SweepError(f"{path}: not JSON ({e})") from None
    except RecursionError:
        raise SweepError(f"{path}: JSON nested too deeply, not a sweep's metadata") from None
    if not isinstance(meta, dict):
        raise SweepError(f"{path}: not a sweep's metadata (base, grid, repeats, paired)")
    try:
        # resuming compares the base and hashes the grid's values: a missing base raised KeyError,
        # a list among the values TypeError
        check_sweep_meta(path, meta, require_base=True)
    except RunDirectoryError as e:
        raise SweepError(str(e)) from None
    return meta


def run_sweep(
    grids: list[tuple[str, list]],
    repeats: int,
    out: str | Path,
    *,
    config_file: str | None = None,
    overrides: Iterable[str] = (),
    seed: int | None = None,
    duration_s: float | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    paired: bool = False,
    metrics: Iterable[str] = DEFAULT_METRICS,
    progress: bool | None = None,
    on_row: Callable[[dict], None] | None = None,
    label: str = "sweep: runs",
) -> SweepOutcome:
    wall_start = time.perf_counter()
    meta, specs = plan(
        grids,
        repeats,
        config_file=config_file,
        overrides=overrides,
        seed=seed,
        duration_s=duration_s,
        paired=paired,
    )
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SweepError(f"--out {out}: cannot create the directory: {e.strerror}") from None
    _check_meta(out, meta)
    table = ResultsTable(out / RESULTS)
    done = table.keys_done()
    pending = [
        s for s in specs if run_key({k: value_text(v) for k, v in s.cell.items()}, s.repeat) not in done
    ]

    metrics = tuple(metrics)
    if table.columns:
        check_metrics(metrics, table.columns)  # a resumed sweep: its table says what it records

    def finished(spec: RunSpec, summary: dict) -> None:
        row = row_of(spec, summary)
        table.append(row)  # written now: a killed sweep keeps this run
        # The first run tells which columns a run records; a name that is none of them is a
        # typo, said now (the run is kept), not a column of dashes at the end.
        check_metrics(metrics, list(row))
        if on_row:
            on_row(row)

    if pending:
        if scheduler:
            _run_dask(pending, scheduler, finished, progress, label)
        else:
            _run_local(pending, jobs, finished, progress, label)
    return SweepOutcome(
        out,
        len(pending),
        len(specs) - len(pending),
        time.perf_counter() - wall_start,
        cell_summaries(table.rows, grids, metrics),
    )


def check_metrics(metrics: Iterable[str], columns: list[str]) -> None:
    """SweepError naming a metric that is not a column of the results table (with the nearest ones)."""
    import difflib

    known = [c for c in columns if c not in FIXED_COLUMNS and not c.startswith(GRID_PREFIX)]
    for name in metrics:
        if name not in columns:
            near = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(near)}?" if near else f"; e.g. {', '.join(DEFAULT_METRICS)}"
            raise SweepError(f"--metric {name}: not a column of a run's results{hint}")


def _bar(total: int, progress: bool | None, label: str):
    """The progress bar of `total` runs, labelled by the command and what it counts ("map: runs")."""
    from tqdm import tqdm

    # On stderr, so `--json` keeps stdout clean; None: only when stderr is a terminal.
    return tqdm(
        total=total,
        file=sys.stderr,
        unit="run",
        desc=label,
        disable=None if progress is None else not progress,
    )


def _run_local(pending: list[RunSpec], jobs: int | None, finished, progress, label: str) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    jobs = jobs or os.cpu_count() or 1
    with (
        ProcessPoolExecutor(max_workers=min(jobs, len(pending))) as pool,
        _bar(len(pending), progress, label) as bar,
    ):
        futures = {pool.submit(run_one, s): s for s in pending}
        try:
            for future in as_completed(futures):
                finished(futures[future], future.result())
                bar.update()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _run_dask(pending: list[RunSpec], address: str, finished, progress, label: str) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise SweepError("--scheduler needs Dask: pip install 'wiremote[cluster]'") from None
    try:
        client = Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
    except (OSError, ValueError, TypeError) as e:  # unreachable, or not an address
        raise SweepError(f"--scheduler {address}: cannot connect ({e})") from None
    with client, _bar(len(pending), progress, label) as bar:
        # pure=False: two specs never share a result, even if Dask would hash them alike.
        futures = {client.submit(run_one, s, pure=False): s for s in pending}
        for future in as_completed(list(futures)):
            finished(futures[future], future.result())
            bar.update()


# --- per-cell summary -------------------------------------------------------------------------


def mean_ci95(values: Iterable[float | None]) -> tuple[float | None, float | None, float | None]:
    """Mean and the 95% confidence interval of the mean (Student's t); (mean, None, None) for one value."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if len(a) == 0:
        return None, None, None
    mean = float(a.mean())
    if len(a) < 2:
        return mean, None, None
    from scipy import stats

    half = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return mean, mean - half, mean + half


def _number(text: str) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def cell_summaries(
    rows: list[dict[str, str]], grids: list[tuple[str, list]], metrics: Iterable[str]
) -> list[dict]:
    """One entry per cell of `grids` (in grid order): its values, run count, mean and CI of each metric."""
    metrics = list(metrics)
    by_cell: dict[tuple, list[dict]] = {}
    for r in rows:
        by_cell.setdefault(tuple(r.get(GRID_PREFIX + k, "") for k, _ in grids), []).append(r)
    out = []
    for cell in cells(grids):
        texts = tuple(value_text(v) for v in cell.values())
        runs = by_cell.get(texts, [])
        entry: dict[str, Any] = {"grid": dict(zip(cell, texts, strict=True)), "n": len(runs), "metrics": {}}
        for name in metrics:
            mean, lo, hi = mean_ci95([_number(r.get(name, "")) for r in runs])
            entry["metrics"][name] = {"mean": mean, "ci95": [lo, hi]}
        ratio, _, _ = mean_ci95([_number(r.get(PROGRESS_RATIO, "")) for r in runs])
        entry["progress_ratio"] = ratio
        entry["flagged"] = ratio is not None and ratio < PROGRESS_FLAG_RATIO
        out.append(entry)
    return out


def format_cells(summaries: list[dict]) -> str:
    if not summaries:
        return "(no cells)"
    keys = list(summaries[0]["grid"])
    metrics = list(summaries[0]["metrics"])
    header = [*keys, "n", *(f"{m} (mean [95% CI])" for m in metrics)]

    def f(x):
        return "—" if x is None else f"{x:.2f}"

    flagged = any(s.get("flagged") for s in summaries)
    if flagged:
        header.append("")
    body = []
    for s in summaries:
        cols = [*s["grid"].values(), str(s["n"])]
        for m in metrics:
            v = s["metrics"][m]
            lo, hi = v["ci95"]
            cols.append(f"{f(v['mean'])} [{f(lo)}, {f(hi)}]" if lo is not None else f(v["mean"]))
        if flagged:
            cols.append(FLAG_MARK if s.get("flagged") else "")
        body.append(cols)
    widths = [max(len(str(row[i])) for row in [header, *body]) for i in range(len(header))]
    lines = [
        "  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
        for row in [header, *body]
    ]
    if flagged:
        lines.append(FLAG_LEGEND)
    return "\n".join(lines)


FLAG_LEGEND = (
    f"{FLAG_MARK} mean progress below {PROGRESS_FLAG_RATIO:g} of the ideal run's (no slip, noise or delay): "
    "a low deviation there does not mean good tracking"
)
