"""Per-node clocks, an NTP-style estimator of a peer's clock, and periodic schedules.

No node may assume that hosts share a clock. A node that needs a peer's
timestamps runs a `PeerClock` fed by four-timestamp exchanges (SyncRequest /
SyncReply) and converts at the boundary.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

__all__ = ["ClockSpec", "PeerClock", "next_slot_ns"]


@dataclass(frozen=True)
class ClockSpec:
    """How a node's clock relates to true time: local = offset + (1 + drift)·true."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0

    def local_ns(self, true_ns: int) -> int:
        """The node's clock reading at true time true_ns."""
        return int(true_ns + self.offset_s * 1e9 + true_ns * self.drift_ppm * 1e-6)

    def true_ns(self, local_ns: int) -> int:
        """The true time at which the node's clock reads local_ns (truncated to the ns)."""
        return int((local_ns - self.offset_s * 1e9) / (1.0 + self.drift_ppm * 1e-6))


class PeerClock:
    """Estimates a peer's clock against ours from four-timestamp samples.

    offset = ((t2 − t1) + (t3 − t4)) / 2 and delay = (t4 − t1) − (t3 − t2), with
    t1, t4 ours and t2, t3 the peer's. Queueing inflates delay and biases the
    offset by up to half the asymmetry, so we keep the lowest-delay samples of a
    sliding window (the NTP clock filter's idea) and fit offset against our
    time through them: the slope is the relative drift.
    """

    def __init__(self, window: int = 64, best_fraction: float = 0.25, min_drift_span_s: float = 5.0):
        self.samples: deque[tuple[int, float, int]] = deque(maxlen=window)  # (t_local, offset, delay)
        self.best_fraction = best_fraction
        self.min_drift_span_ns = int(min_drift_span_s * 1e9)
        self._origin_ns = 0
        self._offset_ns = 0.0  # at _origin_ns
        self._drift = 0.0  # d(offset)/d(local time)
        self.min_delay_ns: int | None = None

    @property
    def synced(self) -> bool:
        """Whether at least one sample came in, so that to_local means something."""
        return bool(self.samples)

    def add_sample(self, t1: int, t2: int, t3: int, t4: int) -> None:
        """One exchange: t1 sent and t4 received (ours), t2 received and t3 sent (the peer's), ns."""
        delay = (t4 - t1) - (t3 - t2)
        if delay < 0 or t4 < t1:
            return  # impossible unless a clock jumped; ignore
        offset = ((t2 - t1) + (t3 - t4)) / 2.0
        midpoint = (t1 + t4) // 2
        self.samples.append((midpoint, offset, delay))
        self._refit()

    def _refit(self) -> None:
        ranked = sorted(self.samples, key=lambda s: s[2])
        keep = ranked[: max(1, int(len(ranked) * self.best_fraction))]
        self.min_delay_ns = ranked[0][2]
        times = [s[0] for s in keep]
        span = max(times) - min(times)
        if len(keep) >= 3 and span >= self.min_drift_span_ns:
            mean_t = sum(times) / len(keep)
            mean_o = sum(s[1] for s in keep) / len(keep)
            sxx = sum((t - mean_t) ** 2 for t in times)
            sxy = sum((s[0] - mean_t) * (s[1] - mean_o) for s in keep)
            self._drift = sxy / sxx if sxx > 0 else 0.0
            self._origin_ns, self._offset_ns = int(mean_t), mean_o
        else:
            # Too short a baseline for drift: the best sample's offset, carried by the old drift.
            best = keep[0]
            self._origin_ns, self._offset_ns = best[0], best[1]

    def offset_ns(self, local_ns: int) -> float:
        """peer clock − our clock, at our time local_ns."""
        return self._offset_ns + self._drift * (local_ns - self._origin_ns)

    def to_local(self, peer_ns: int) -> int:
        """A time of the peer's clock in ours, ns."""
        # offset depends on local time only through ppm-scale drift: one fixed-point step suffices.
        # offset_ns inlined (the same operations in the same order): the codec's age checks and
        # the nodes call this for nearly every datagram.
        offset, drift, origin = self._offset_ns, self._drift, self._origin_ns
        guess = peer_ns - (offset + drift * (peer_ns - int(offset) - origin))
        return int(peer_ns - (offset + drift * (int(guess) - origin)))

    @property
    def drift_ppm(self) -> float:
        """The peer clock's rate relative to ours, minus one, in parts per million."""
        return self._drift * 1e6


def next_slot_ns(due_ns: int, period_ns: int, now_ns: int, *, on_grid: bool = False) -> int:
    """The deadline after `due_ns` on a periodic schedule, acted on at `now_ns`.

    Absolute schedule: a late action does not shift the later ones. An action
    later than a whole period skips the missed slots instead of bursting to
    catch up: the next deadline is the first after `now_ns`, either on the
    original grid (`on_grid`: due_ns + n·period) or one period from now.
    """
    next_ns = due_ns + period_ns
    if next_ns > now_ns:
        return next_ns
    if on_grid:
        return now_ns + period_ns - (now_ns - next_ns) % period_ns
    return now_ns + period_ns
