"""Metrics of a run, shared by simulated and real-time runs: the `--json` object."""

from __future__ import annotations

from collections import Counter

import numpy as np

from wiremote.model.trajectory import ReferencePath
from wiremote.nodes import events as ev
from wiremote.nodes.messages import STAGE_MESSAGES
from wiremote.nodes.pipeline import Placement

__all__ = [
    "REJECT_REASONS",
    "STAGE_NAMES",
    "age_summary",
    "architecture_name",
    "deviation_series",
    "deviation_summary",
    "link_summary",
    "rejected_summary",
    "robot_summary",
    "sender_summary",
]

STAGE_NAMES = {cls.__name__ for cls in STAGE_MESSAGES}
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


def deviation_series(path: ReferencePath, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
    """Cross-track distance of each true position from the reference path."""
    return path.cross_track_mm(np.column_stack([x_mm, y_mm]))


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


def link_summary(sent_ns, released_ns, dropped: dict[str, int]) -> dict:
    sent = np.asarray(sent_ns, dtype=np.int64)
    released = np.asarray(released_ns, dtype=np.int64)
    delivered = released >= 0
    delays = (released[delivered] - sent[delivered]) * 1e-6
    q = _quantiles(delays)
    total = len(sent)
    return {
        "delay_ms": {
            "mean": float(delays.mean()) if len(delays) else None,
            "p50": q["p50"],
            "p99": q["p99"],
        },
        "loss": (total - int(delivered.sum())) / total if total else 0.0,
        "datagrams": total,
        "dropped": dict(dropped),
    }


def sender_summary(strategy: str, sent_ns, delay_ms) -> dict:
    """period + delay of the wireless stream: its mean send period plus its mean one-way delay."""
    sent = np.asarray(sent_ns, dtype=np.int64)
    period = float(np.diff(sent).mean() * 1e-6) if len(sent) > 1 else None
    delay = float(np.mean(delay_ms)) if len(delay_ms) else None
    return {
        "strategy": strategy,
        "messages": len(sent),
        "mean_period_ms": period,
        "mean_delay_ms": delay,
        "period_plus_delay_ms": period + delay if period is not None and delay is not None else None,
    }


def robot_summary(robot_events: list) -> dict:
    lateness = [e.lateness_ns for e in robot_events if type(e) is ev.Tick]
    stops = sum(1 for e in robot_events if type(e) is ev.Watchdog and e.stopped)
    return {
        "tick_lateness_ms": _quantiles(lateness, 1e-6),
        "ticks": len(lateness),
        "watchdog_stops": stops,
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
