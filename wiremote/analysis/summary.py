"""Turn a finished run into its `--json` object and a printed table."""

from __future__ import annotations

import numpy as np

from wiremote.analysis import metrics as m
from wiremote.config import build
from wiremote.nodes.pipeline import Placement
from wiremote.sim.simulator import SimResult


def sim_summary(result: SimResult) -> dict:
    c = result.config
    placement = Placement.parse(c["placement.architecture"])
    path = build.path(c)
    truth = result.truth
    deviation = m.deviation_series(path, truth["x_mm"], truth["y_mm"])
    links = {name: m.link_summary(r.sent_ns, r.released_ns, r.dropped) for name, r in result.links.items()}
    stream = result.links["controller_robot"]
    kinds = np.asarray(stream.kind)
    is_stage = np.isin(kinds, list(m.STAGE_NAMES)) if len(kinds) else np.zeros(0, bool)
    sent = np.asarray(stream.sent_ns, dtype=np.int64)[is_stage]
    released = np.asarray(stream.released_ns, dtype=np.int64)[is_stage]
    delivered = released >= 0
    return {
        "architecture": placement.name,
        "cut": placement.cut,
        "seed": c["seed"],
        "duration_s": c["duration_s"],
        "wall_s": result.wall_s,
        "mode": "sim",
        "deviation_mm": m.deviation_summary(truth["t_s"], deviation, c["warmup_s"]),
        "links": links,
        "sender": m.sender_summary(c["sender.strategy"], sent, (released[delivered] - sent[delivered]) * 1e-6)
        | m.age_summary(sent, released),
        "robot": m.robot_summary(result.events["robot"]),
        "rejected": m.rejected_summary(result.events),
    }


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
            f"link {name:<17} delay p50 {f(q['p50'])} p99 {f(q['p99'])} ms, loss {link['loss'] * 100:.1f}% "
            f"of {link['datagrams']}"
        )
    rejected = {k: v for k, v in summary["rejected"].items() if v}
    lines.append(f"rejected           {rejected or 'none'}")
    return "\n".join(lines)
