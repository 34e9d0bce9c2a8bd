"""The one summary builder: a run (read from its directory or converted from a SimResult) to its
`--json` object (`result.json`), and that object as a printed table.

Every mode and command goes through `summarise`: `sim` and `sweep` from memory, `run`, `collect`,
`soak` and `report` from the run directory. Same inputs, same code: a directory's recomputed
summary equals the one its run wrote, field by field.
"""

from __future__ import annotations

import numpy as np

from wiremote.analysis import metrics as m
from wiremote.analysis.ideal import ideal_distance_mm
from wiremote.config import build
from wiremote.nodes import events as ev
from wiremote.nodes.messages import RobotStatus
from wiremote.nodes.pipeline import Placement
from wiremote.runs.reader import RunData, from_sim, unlogged_rejections
from wiremote.runs.writer import finite
from wiremote.sim.simulator import SimResult
from wiremote.topology import NODES, REVERSE_OF, WIRELESS_LINK

__all__ = [
    "STREAMS",
    "commanded_line",
    "deviation_of",
    "format_table",
    "sim_summary",
    "summarise",
    "tracking_of",
]

# The periodic streams over the wireless link whose age of information the summary reports:
# name → (link, message types).
STREAMS = {
    "stage": (WIRELESS_LINK, sorted(m.STAGE_NAMES)),
    "status": (REVERSE_OF[WIRELESS_LINK], [RobotStatus.__name__]),
}


def tracking_of(run: RunData) -> tuple[np.ndarray, np.ndarray]:
    """(along-path position, cross-track deviation) of the run's true path at every robot tick (mm),
    projected monotonically (metrics.tracking_series)."""
    c, truth = run.config, run.truth
    return m.tracking_series(
        build.path(c), truth["t_s"], truth["x_mm"], truth["y_mm"], c["robot.max_wheel_speed_mm_s"]
    )


def deviation_of(run: RunData) -> np.ndarray:
    """Cross-track deviation of the run's true path at every robot tick (mm), projected monotonically."""
    return tracking_of(run)[1]


def summarise(run: RunData) -> dict:
    """The run's `--json` object.

    Link and stream figures count every datagram sent in the measured window, each delivered,
    lost or in flight at the end as the reader decided (LinkSeries), the same datagrams run.mcap
    and the figures show. The sender's period and delay are what the sender measured: the true
    ones in the simulator, its own clock and clock-synchronised delay estimate in a real-time run;
    the age of information is in true time."""
    c = run.config
    placement = Placement.parse(c["placement.architecture"])
    truth = run.truth
    links = {
        name: m.link_summary(s.sent_ns, s.released_ns, s.dropped, s.in_flight)
        for name, s in run.links.items()
    }
    strategies = {"stage": c["sender.strategy"], "status": c["status_sender.strategy"]}
    senders = {name: m.sender_summary(strategies[name], [], []) | m.age_summary([], []) for name in STREAMS}
    streams = {}
    for name, (link, kinds) in STREAMS.items():
        series = run.links.get(link)
        if series is None:
            continue
        of_stream = np.isin(series.kind, kinds) if len(series.kind) else np.zeros(0, bool)
        sent, released = series.sent_ns[of_stream], series.released_ns[of_stream]
        streams[name] = {"link": link} | m.stream_summary(sent, released, series.in_flight[of_stream])
        # The stage stream's sender figures are its own estimate in a real-time run; the
        # status stream's are the true ones in every mode (the robot logs no estimate).
        if name != "stage" or run.sender_estimate is None:
            own_sent = sent
            delay_ms = np.where(released >= 0, (released - sent) * 1e-6, np.nan)
        else:
            own_sent = run.sender_estimate.sent_ns[of_stream]
            delay_ms = run.sender_estimate.delay_ms[of_stream]
        senders[name] = m.sender_summary(strategies[name], own_sent, delay_ms) | m.age_summary(sent, released)
    s_mm, deviation_mm = tracking_of(run)
    sensing_node = placement.row.checks_observation_age
    path = build.path(c)
    summary = {
        "architecture": placement.name,
        "cut": placement.cut,
        "seed": c["seed"],
        "duration_s": c["duration_s"],
        "wall_s": run.wall_s,
        "mode": run.mode,
        "deviation_mm": m.deviation_summary(truth["t_s"], deviation_mm, c["warmup_s"]),
        "progress": m.progress_summary(truth["t_s"], s_mm, c["warmup_s"], path, ideal_distance_mm(c)),
        "links": links,
        "sender": senders["stage"],
        "senders": senders,
        "streams": streams,
        "robot": m.robot_summary(_windowed(run, "robot", ev.Tick) + _windowed(run, "robot", ev.Watchdog)),
        "playout": m.playout_summary(c["control.act_at"], _windowed(run, "robot", ev.StagePlayed)),
        "sensing": m.sensing_summary(
            sensing_node,
            c["control.max_observation_age_ms"],
            _windowed(run, sensing_node, ev.SensingWatchdog),
        ),
        "rejected": m.rejected_summary(
            {node: run.events(node, ev.Rejected) for node in NODES},
            unlogged_rejections(run.directory) if run.mode != "sim" and run.directory is not None else None,
        ),
    }
    if run.mode != "sim" and run.directory is not None:
        summary["run_dir"] = str(run.directory)
    for fact in ("measured_s", "interrupted", "failure"):
        if run.facts.get(fact) is not None:
            summary[fact] = run.facts[fact]
    return finite(summary)  # an overflowed figure is null, so every printer writes valid JSON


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
        progress_line(summary.get("progress")),
        f"sender             {s['strategy']}: period {f(s['mean_period_ms'])} ms; delivered every "
        f"{f(s.get('mean_interval_ms'))} ms + delay {f(s['mean_delay_ms'])} ms = "
        f"{f(s['period_plus_delay_ms'])} ms",
        f"robot ticks        {summary['robot']['ticks']}, lateness p50 {f(r['p50'], '.3f')} "
        f"p99 {f(r['p99'], '.3f')} ms, watchdog stops {summary['robot']['watchdog_stops']}",
        sensing_line(summary.get("sensing")),
        commanded_line(summary["robot"]),
    ]
    playout = summary.get("playout") or {}
    if playout.get("act_at") == "planned":
        held, off = playout["held_ms"], playout["from_plan_ms"]
        lines.append(
            f"playout buffer     {playout['released']} released, {playout['late']} came after their "
            f"planned time; held p50 {f(held['p50'])} p99 {f(held['p99'])} ms, from the plan "
            f"p50 {f(off['p50'])} p99 {f(off['p99'])} ms"
        )
    for name, st in summary.get("streams", {}).items():
        in_flight = f", {st['in_flight']} in flight" if st.get("in_flight") else ""
        lines.append(
            f"stream {name:<11} {st['link']}: {st['delivered']}/{st['sent']} delivered "
            f"({st['lost']} lost{in_flight}), "
            f"every {f(st['mean_interval_ms'])} ms, delay {f(st['mean_delay_ms'])} ms, "
            f"age {f(st['mean_age_ms'])} ms, peak age {f(st['mean_peak_age_ms'])} ms"
        )
    for name, link in summary["links"].items():
        q = link["delay_ms"]
        # loss is a share of the datagrams whose fate is known: those not in flight at the end
        # (a result.json from before the in_flight count has none).
        flying = link.get("in_flight") or 0
        known = link["datagrams"] - flying if flying else link["datagrams"]
        lines.append(
            f"link {name:<17} delay p50 {f(q['p50'])} p99 {f(q['p99'])} ms, "
            f"loss {f(None if link['loss'] is None else link['loss'] * 100, '.1f')}% of {known}"
            + (f", {flying} in flight at the end" if flying else "")
        )
    rejected = {k: v for k, v in summary["rejected"].items() if v}
    lines.append(f"rejected           {rejected or 'none'}")
    if (summary.get("progress") or {}).get("flagged"):
        lines.append(FLAG_LEGEND)
    if summary.get("failure"):
        fail = summary["failure"]
        lines.append(f"FAILED             {fail['node']} {fail['how']} after {fail['at_s']:.2f} s")
    return "\n".join(lines)


FLAG_MARK = m.FLAG_MARK
FLAG_LEGEND = (
    f"{FLAG_MARK} progress below {m.PROGRESS_FLAG_RATIO:g} of the ideal run's (no slip, noise or delay): "
    "a low deviation here does not mean good tracking"
)


def sensing_line(sensing: dict | None) -> str:
    """The table line of a summary's sensing block (a result.json without one: a dash)."""
    if not sensing:
        return "sensing watchdog   —"
    bound = sensing["max_observation_age_ms"]
    longest = sensing["longest_stop_ms"]
    return (
        f"sensing watchdog   {sensing['node']}: "
        + (f"stop beyond {bound:g} ms" if bound else "off")
        + f", stops {sensing['stops']}"
        + ("" if longest is None else f", longest {longest:.0f} ms")
    )


def commanded_line(robot: dict) -> str:
    """The table line of the robot's time without fresh commands, and whether it never started
    (a result.json written before these fields: a dash)."""
    if "uncommanded_s" not in robot:
        return "without commands   —"
    never = "; never started: no wheel was ever commanded to move" if robot["never_started"] else ""
    return f"without commands   {robot['uncommanded_s']:.2f} s (before the first, and watchdog stops){never}"


def progress_line(p: dict | None) -> str:
    """The table line of a summary's progress block."""

    def f(x, spec=".2f"):
        return "—" if x is None else format(x, spec)

    if not p:
        return "progress           —"
    laps = f"  laps {f(p['laps'])}" if p.get("laps") is not None else ""
    mark = f" {FLAG_MARK}" if p.get("flagged") else ""
    return (
        f"progress           {f(p['distance_mm'], '.0f')} mm at {f(p['rate_mm_s'], '.1f')} mm/s{laps}  "
        f"ratio to ideal {f(p['ratio'], '.3f')}{mark}"
    )
