"""Figures for reports: send period and one-way delay over time, per send strategy.

matplotlib with the Agg backend (no display); writes PNG files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wiremote.analysis import metrics as m

__all__ = [
    "period_delay_figure",
]


def _stage(record) -> tuple[np.ndarray, np.ndarray]:
    kinds = np.asarray(record.kind)
    keep = np.isin(kinds, list(m.STAGE_NAMES)) if len(kinds) else np.zeros(0, bool)
    return np.asarray(record.sent_ns, dtype=np.int64)[keep], np.asarray(record.released_ns, dtype=np.int64)[
        keep
    ]


def period_delay_figure(records: dict, path: str | Path, title: str = "", window_ms: float = 500.0) -> Path:
    """One row per strategy: send period and one-way delay (window means) over send time.

    `records` maps a label to a LinkRecord (a SimResult's `links["controller_robot"]`,
    or wiremote.strategy_loop.drive's result)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(records), 1, figsize=(8, 2.4 * len(records)), sharex=True, squeeze=False)
    for ax, (label, record) in zip(axes[:, 0], records.items(), strict=True):
        sent, released = _stage(record)
        edges = np.arange(0, sent[-1] + window_ms * 1e6, window_ms * 1e6)
        t, period, delay = [], [], []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            sel = (sent >= a) & (sent < b)
            ok = sel & (released >= 0)
            if sel.sum() >= 2 and ok.any():
                t.append(b * 1e-9)
                period.append(np.diff(sent[sel]).mean() * 1e-6)
                delay.append((released[ok] - sent[ok]).mean() * 1e-6)
        period_ms, delay_ms = np.asarray(period), np.asarray(delay)
        ax.plot(t, period_ms, label="period")
        ax.plot(t, delay_ms, label="delay")
        ax.plot(t, period_ms + delay_ms, label="period + delay", lw=1.8)
        ax.set_ylabel("ms")
        ax.set_title(label, fontsize=9, loc="left")
        ax.set_ylim(0, max(1.0, float(np.percentile(period_ms + delay_ms, 98)) * 1.3))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("send time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
