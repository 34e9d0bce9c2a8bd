"""The one summary builder: a run (read from its directory or converted from a SimResult) to its
`--json` object (`result.json`), and that object as a printed table.

Every mode and command goes through `summarise`: `sim` and `sweep` from memory, `run`, `collect`,
`soak` and `report` from the run directory. Same inputs, same code: a directory's recomputed
summary equals the one its run wrote, field by field.
"""

from __future__ import annotations

import numpy as np

from wiremote.analysis import metrics as m
from wiremote.config import build
from wiremote.nodes import events as ev
from wiremote.nodes.pipeline import Placement
from wiremote.runs.reader import RunData, from_sim
from wiremote.runs.writer import finite
from wiremote.sim.simulator import SimResult
from wiremote.topology import NODES, WIRELESS_LINK

_STAGE = list(m.STAGE_NAMES)


def deviation_of(run: RunData) -> np.ndarray:
    """Cross-track deviation of the run's true path at every robot tick (mm)."""
    return m.deviation_series(build.path(run.config), run.truth["x_mm"], run.truth["y_mm"])


def summarise(run: RunData) -> dict:
    """The run's `--json` object.

    Link figures count the datagrams sent in the measured window, less those still in flight
    when a real-time run stopped (its last second). The sender's period and delay are what the
    sender measured: the true ones in the simulator, its own clock and clock-synchronised delay
    estimate in a real-time run; the age of information is in true time."""
    c = run.config
    placement = Placement.parse(c["placement.architecture"])
    truth = run.truth
    measured = {name: _measured(run, s) for name, s in run.links.items()}
    links = {}
    for name, s in run.links.items():
        keep = measured[name]
        if keep is None:
            sent, released = s.sent_ns, s.released_ns
        else:
            sent, released = s.sent_ns[keep], s.released_ns[keep]
        links[name] = m.link_summary(sent, released, s.dropped)
    sender = m.sender_summary(c["sender.strategy"], [], []) | m.age_summary([], [])
    stream = run.links.get(WIRELESS_LINK)
    if stream is not None:
        is_stage = np.isin(stream.kind, _STAGE) if len(stream.kind) else np.zeros(0, bool)
        in_window = measured[WIRELESS_LINK]
        if in_window is not None:
            is_stage &= in_window
        sent, released = stream.sent_ns[is_stage], stream.released_ns[is_stage]
        if run.sender_estimate is None:
            delivered = released >= 0
            delay_ms = (released[delivered] - sent[delivered]) * 1e-6
            own_sent = sent
        else:
            own_sent = run.sender_estimate.sent_ns[is_stage]
            estimate = run.sender_estimate.delay_ms[is_stage]
            delay_ms = estimate[~np.isnan(estimate)]
        sender = m.sender_summary(c["sender.strategy"], own_sent, delay_ms) | m.age_summary(sent, released)
    summary = {
        "architecture": placement.name,
        "cut": placement.cut,
        "seed": c["seed"],
        "duration_s": c["duration_s"],
        "wall_s": run.wall_s,
        "mode": run.mode,
        "deviation_mm": m.deviation_summary(truth["t_s"], deviation_of(run), c["warmup_s"]),
        "links": links,
        "sender": sender,
        "robot": m.robot_summary(_windowed(run, "robot", ev.Tick) + _windowed(run, "robot", ev.Watchdog)),
        "rejected": m.rejected_summary({node: run.events(node, ev.Rejected) for node in NODES}),
    }
    if run.mode != "sim" and run.directory is not None:
        summary["run_dir"] = str(run.directory)
    for fact in ("measured_s", "interrupted"):
        if run.facts.get(fact) is not None:
            summary[fact] = run.facts[fact]
    return finite(summary)  # an overflowed figure is null, so every printer writes valid JSON


def _measured(run: RunData, s) -> np.ndarray | None:
    """Which datagrams a link's figures count; None: all of them."""
    if run.end_ns is None:
        return None
    return s.sent_ns <= run.end_ns - run.in_flight_ns


def _windowed(run: RunData, node: str, kind: type) -> list:
    events = run.events(node, kind)
    if run.end_ns is None or not events:
        return events
    inside = run.in_window(node, [e.t_ns for e in events])
    return [e for e, ok in zip(events, inside.tolist(), strict=True) if ok]


def sim_summary(result: SimResult) -> dict:
    """The `--json` object of a simulated run, from memory (`wiremote sim`, each run of a sweep)."""
    return summarise(from_sim(result))


def format_table(summary: dict) -> str:
    d = summary["deviation_mm"]
    s = summary["sender"]
    r = summary["robot"]["tick_lateness_ms"]

    def f(x, spec=".2f"):
        return "—" if x is None else format(x, spec)

    lines = [
        f"architecture       {summary['architecture']} (cut {summary['cut']}), seed {summary['seed']}, "
        f"{summary['duration_s']:g} s ({summary['mode']}, {summary['wall_s']:.2f} s wall)",
        f"deviation (mm)     mean {f(d['mean'])}  rms {f(d['rms'])}  p95 {f(d['p95'])}  max {f(d['max'])}",
        f"sender             {s['strategy']}: period {f(s['mean_period_ms'])} ms + delay "
        f"{f(s['mean_delay_ms'])} ms = {f(s['period_plus_delay_ms'])} ms",
        f"robot ticks        {summary['robot']['ticks']}, lateness p50 {f(r['p50'], '.3f')} "
        f"p99 {f(r['p99'], '.3f')} ms, watchdog stops {summary['robot']['watchdog_stops']}",
    ]
    for name, link in summary["links"].items():
        q = link["delay_ms"]
        lines.append(
            f"link {name:<17} delay p50 {f(q['p50'])} p99 {f(q['p99'])} ms, "
            f"loss {f(None if link['loss'] is None else link['loss'] * 100, '.1f')}% of {link['datagrams']}"
        )
    rejected = {k: v for k, v in summary["rejected"].items() if v}
    lines.append(f"rejected           {rejected or 'none'}")
    return "\n".join(lines)
