"""Metrics of a run, shared by simulated and real-time runs: the `--json` object."""

from __future__ import annotations

from collections import Counter

import numpy as np

from wiremote.model.trajectory import ReferencePath
from wiremote.nodes import events as ev
from wiremote.nodes.cuts import STAGE_MESSAGE_TYPES
from wiremote.nodes.pipeline import Placement

__all__ = [
    "REJECT_REASONS",
    "STAGE_NAMES",
    "age_summary",
    "architecture_name",
    "commanded_summary",
    "deviation_series",
    "deviation_summary",
    "link_summary",
    "rejected_summary",
    "robot_summary",
    "sender_summary",
]

STAGE_NAMES = {cls.__name__ for cls in STAGE_MESSAGE_TYPES}
REJECT_REASONS = ("malformed", "auth", "replay", "stale")


def _quantiles(values, scale: float = 1.0) -> dict[str, float | None]:
    if len(values) == 0:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float) * scale
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


# How far the along-path position may move between two samples beyond the robot's top speed times
# the time between them: the projection runs ahead of the robot on the inside of a curve, and a
# real-time run's ticks are late by a little.
TRACK_MARGIN_MM = 10.0
# A run whose progress is below this share of the ideal run's is flagged in every table.
PROGRESS_FLAG_RATIO = 0.9
FLAG_MARK = "!"  # beside a flagged run or sweep cell, explained by a legend line under the table


def tracking_series(
    path: ReferencePath, t_s: np.ndarray, x_mm: np.ndarray, y_mm: np.ndarray, max_speed_mm_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(along-path position, cross-track deviation) of each true position, projected monotonically.

    The search window of each sample is the distance the robot can cover since the previous one
    at its top wheel speed, plus TRACK_MARGIN_MM (ReferencePath.track)."""
    t = np.asarray(t_s, dtype=float)
    window_mm = max_speed_mm_s * np.diff(t, prepend=t[:1]) + TRACK_MARGIN_MM
    return path.track(np.column_stack([x_mm, y_mm]), window_mm)


def deviation_series(path: ReferencePath, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
    """Distance of each true position from the nearest point of the whole path (not monotonic)."""
    return path.cross_track_mm(np.column_stack([x_mm, y_mm]))


def progress_summary(
    t_s: np.ndarray, s_mm: np.ndarray, warmup_s: float, path: ReferencePath, ideal_mm: float | None
) -> dict:
    """Along-path distance covered after warm-up (mm), its rate (mm/s), laps of a closed path,
    and the ratio to the ideal run's distance; `flagged` when that ratio is below PROGRESS_FLAG_RATIO."""
    t = np.asarray(t_s, dtype=float)
    keep = t >= warmup_s
    if keep.sum() < 2:
        distance, rate = None, None
    else:
        s, tk = np.asarray(s_mm)[keep], t[keep]
        distance = float(s[-1] - s[0])
        span = float(tk[-1] - tk[0])
        rate = distance / span if span > 0 else None
    ratio = distance / ideal_mm if distance is not None and ideal_mm else None
    return {
        "distance_mm": distance,
        "rate_mm_s": rate,
        "laps": distance / path.length_mm if distance is not None and path.closed else None,
        "ideal_mm": ideal_mm,
        "ratio": ratio,
        "flagged": ratio is not None and ratio < PROGRESS_FLAG_RATIO,
    }


def deviation_summary(t_s: np.ndarray, deviation_mm: np.ndarray, warmup_s: float) -> dict:
    d = deviation_mm[t_s >= warmup_s]
    if len(d) == 0:
        return {"mean": None, "rms": None, "p95": None, "max": None, "samples": 0}
    return {
        "mean": float(d.mean()),
        "rms": float(np.sqrt((d * d).mean())),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
        "samples": len(d),
    }


def _fates(released: np.ndarray, in_flight) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(delivered, lost, in flight) of each datagram: one that has not arrived is lost unless the
    reader marked it in flight at the run's end (wiremote.runs.reader.LinkSeries.in_flight)."""
    delivered = released >= 0
    flying = np.zeros(len(released), bool) if in_flight is None else np.asarray(in_flight, dtype=bool)
    flying = flying & ~delivered
    return delivered, ~delivered & ~flying, flying


def link_summary(sent_ns, released_ns, dropped: dict[str, int], in_flight=None) -> dict:
    """One link's datagrams: `datagrams` sent = `delivered` + `lost` + `in_flight` (still on their
    way when a real-time run stopped: neither delivered nor lost); `loss` = lost / (delivered +
    lost), the share lost of those whose fate is known; the delay of those delivered."""
    sent = np.asarray(sent_ns, dtype=np.int64)
    released = np.asarray(released_ns, dtype=np.int64)
    delivered, lost, flying = _fates(released, in_flight)
    delays = (released[delivered] - sent[delivered]) * 1e-6
    q = _quantiles(delays)
    known = int(delivered.sum()) + int(lost.sum())
    return {
        "delay_ms": {
            "mean": float(delays.mean()) if len(delays) else None,
            "p50": q["p50"],
            "p99": q["p99"],
        },
        "loss": int(lost.sum()) / known if known else 0.0,
        "datagrams": len(sent),
        "delivered": int(delivered.sum()),
        "lost": int(lost.sum()),
        "in_flight": int(flying.sum()),
        "dropped": dict(dropped),
    }


def _mean_interval_ms(arrived_ns) -> float | None:
    """Mean interval between deliveries (ms): their span over their count less one."""
    a = np.asarray(arrived_ns, dtype=float)
    return float((a.max() - a.min()) / (len(a) - 1) * 1e-6) if len(a) > 1 else None


def sender_summary(strategy: str, sent_ns, delay_ms) -> dict:
    """period + delay of the wireless stream as its sender measured it.

    `delay_ms` is the one-way delay of each message sent (NaN: lost). `period_plus_delay_ms` is the
    mean interval between deliveries (in the sender's clock: send time + delay) plus the mean delay
    of the delivered messages: the stream's mean peak age when it is in order, with every lost
    message lengthening the interval it falls in. `mean_period_ms` is the mean send period."""
    sent = np.asarray(sent_ns, dtype=np.int64)
    delay_all = np.asarray(delay_ms, dtype=float)
    delivered = ~np.isnan(delay_all) if len(delay_all) == len(sent) else np.zeros(len(sent), bool)
    period = float(np.diff(sent).mean() * 1e-6) if len(sent) > 1 else None
    delays = delay_all[delivered]
    delay = float(delays.mean()) if len(delays) else None
    interval = _mean_interval_ms(sent[delivered] + delays * 1e6)
    return {
        "strategy": strategy,
        "messages": len(sent),
        "delivered": int(delivered.sum()),
        "mean_period_ms": period,
        "mean_interval_ms": interval,
        "mean_delay_ms": delay,
        "period_plus_delay_ms": interval + delay if interval is not None and delay is not None else None,
    }


def stream_summary(sent_ns, released_ns, in_flight=None) -> dict:
    """What the receiver of a periodic stream saw, in true time: messages sent, delivered, lost and
    in flight at the end (as link_summary counts them), the mean interval between deliveries, the
    mean delay of those delivered, and the age of the freshest delivered message (age_summary).
    `period_plus_delay_ms` = interval + delay."""
    sent = np.asarray(sent_ns, dtype=np.int64)
    released = np.asarray(released_ns, dtype=np.int64)
    ok, lost, flying = _fates(released, in_flight)
    delays = (released[ok] - sent[ok]) * 1e-6
    interval = _mean_interval_ms(released[ok])
    delay = float(delays.mean()) if len(delays) else None
    return {
        "sent": len(sent),
        "delivered": int(ok.sum()),
        "lost": int(lost.sum()),
        "in_flight": int(flying.sum()),
        "mean_interval_ms": interval,
        "mean_delay_ms": delay,
        "period_plus_delay_ms": interval + delay if interval is not None and delay is not None else None,
    } | age_summary(sent, released)


def robot_summary(robot_events: list) -> dict:
    lateness = [e.lateness_ns for e in robot_events if type(e) is ev.Tick]
    stops = sum(1 for e in robot_events if type(e) is ev.Watchdog and e.stopped)
    return {
        "tick_lateness_ms": _quantiles(lateness, 1e-6),
        "ticks": len(lateness),
        "watchdog_stops": stops,
        **commanded_summary(robot_events),
    }


def playout_summary(act_at: str, events: list) -> dict:
    """The playout buffer (control.act_at = planned): the stage messages it released, how many
    came after the time they were planned for, how long they were held and how far from that
    time they left (ms, the robot's clock). Acting on arrival, the setting alone."""
    if act_at != "planned":
        return {"act_at": act_at}
    played = [e for e in events if type(e) is ev.StagePlayed]
    return {
        "act_at": act_at,
        "released": len(played),
        "late": sum(1 for e in played if e.late_ns > e.held_ns),
        "held_ms": _quantiles([e.held_ns for e in played], 1e-6),
        "from_plan_ms": _quantiles([e.late_ns for e in played], 1e-6),
    }


def commanded_summary(robot_events: list) -> dict:
    """Whether the robot ever moved, and how long it went without fresh commands.

    `never_started`: no tick had a wheel commanded to move (null without ticks). `uncommanded_s`:
    the time its command watchdog held the wheels stopped for lack of fresh stage input — from its
    first tick to the first input (the robot starts stopped; `watchdog_stops` does not count that
    start) and each stop to its resume — each tick's state held to the next tick, its own clock."""
    ticks = sorted((e for e in robot_events if type(e) is ev.Tick), key=lambda e: e.t_ns)
    if not ticks:
        return {"never_started": None, "uncommanded_s": 0.0}
    # Ordered by time; at one instant the watchdog's change comes first (the tick logs it, then itself).
    changes = sorted((e for e in robot_events if type(e) is ev.Watchdog), key=lambda e: e.t_ns)
    stopped, i, uncommanded_ns = True, 0, 0
    for tick, after in zip(ticks, ticks[1:], strict=False):
        while i < len(changes) and changes[i].t_ns <= tick.t_ns:
            stopped = bool(changes[i].stopped)
            i += 1
        if stopped:
            uncommanded_ns += after.t_ns - tick.t_ns
    return {
        "never_started": not any(e.left_mm_s or e.right_mm_s for e in ticks),
        "uncommanded_s": uncommanded_ns / 1e9,
    }


def sensing_summary(node: str, max_observation_age_ms: float, events: list) -> dict:
    """The sensing watchdog of the node that checks the observation's age (cuts.Cut.
    checks_observation_age): how often it stopped commanding motion, and the longest stop
    that ended in the run (its own clock; null if none ended)."""
    stops = [e for e in events if type(e) is ev.SensingWatchdog]
    longest_ns = None
    since_ns = None
    for e in stops:
        if e.stopped:
            since_ns = e.t_ns
        elif since_ns is not None:
            longest_ns = max(longest_ns or 0, e.t_ns - since_ns)
            since_ns = None
    return {
        "node": node,
        "max_observation_age_ms": max_observation_age_ms,
        "stops": sum(1 for e in stops if e.stopped),
        "longest_stop_ms": None if longest_ns is None else longest_ns * 1e-6,
    }


def rejected_summary(all_events: dict[str, list], codec_counts: dict[str, int] | None = None) -> dict:
    counts = Counter(codec_counts or {})
    for node_events in all_events.values():
        for e in node_events:
            if type(e) is ev.Rejected:
                counts[e.reason] += 1
    out = {reason: counts.pop(reason, 0) for reason in REJECT_REASONS}
    out.update(sorted(counts.items()))
    return out


def architecture_name(value) -> str:
    return Placement.parse(value).name


def age_summary(sent_ns, released_ns) -> dict:
    """Age of information of a stream at its receiver, from its per-message send and release times.

    The receiver's age at time t is t − (send time of the freshest message
    received by t); messages that arrive after a fresher one do not lower it.
    `mean_age_ms` is its time-average from the first delivery to the last;
    `mean_peak_age_ms` the mean of its values just before each drop. With
    periodic sends through a FIFO link, peak age = period + delay.
    """
    sent = np.asarray(sent_ns, dtype=np.int64)
    released = np.asarray(released_ns, dtype=np.int64)
    ok = released >= 0
    sent, released = sent[ok], released[ok]
    if len(sent) < 2:
        return {"mean_age_ms": None, "mean_peak_age_ms": None}
    order = np.lexsort((sent, released))  # by release time
    sent, released = sent[order], released[order]
    freshest = np.maximum.accumulate(sent)
    # Keep the last delivery at each instant, and only those that made the receiver fresher.
    fresher = np.r_[True, freshest[1:] > freshest[:-1]]
    r, s = released[fresher].astype(float), freshest[fresher].astype(float)
    if len(r) < 2:
        return {"mean_age_ms": None, "mean_peak_age_ms": None}
    span = int(r[-1] - r[0])
    area = float(np.sum((r[1:] - r[:-1]) * ((r[1:] + r[:-1]) / 2 - s[:-1])))
    return {
        "mean_age_ms": area / span * 1e-6 if span > 0 else None,
        "mean_peak_age_ms": float(np.mean(r[1:] - s[:-1])) * 1e-6,
    }
