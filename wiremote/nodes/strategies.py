"""Send strategies for the periodic stream over the wireless link.

A strategy sees what was sent and the receiver's echoes, and says when to send
next. It is pure: it reads no clock (every time is passed in, integer ns of the
sender's clock) and draws no randomness, so the simulator and the real-time
services run the same decisions.

    next_send_ns(now_ns)          when the next message should leave
    on_sent(seq, sent_ns)         a message left
    on_echo(seq, delay_ns, now)   the receiver says `seq` arrived `delay_ns` after it left

The echoes come from the robot's status stream: every robot tick (10 ms) it
names each stage message received since its previous status and when (up to
MAX_ECHOES_PER_STATUS, wiremote.nodes.node), which the controller converts
into its own clock. So `delay_ns` is a clock-synchronised one-way delay; a
seq not newer than the last one echoed (a late, reordered message) is ignored.

Strategies:

- `fixed` — a constant period (the baseline).
- `optimal` — the measurement-based period + delay optimiser of the source
  study's reference [1] (Yasuda and Yoshida, IEICE IN2017-105, 2018): candidate
  periods are probed in turn, the one with the smallest period + measured delay
  is kept, and the neighbours are re-probed to follow a changing channel. See
  `PeriodDelayOptimiser` for what it adds to the published description.
- `acp` — the Age Control Protocol (Shreedhar, Kaul and Yates, 2019; ACP+ in
  IEEE/ACM ToN 2024): additive increase / multiplicative decrease of the rate
  from the changes of the age and backlog per control epoch (the age it
  minimises: period + delay by default, ACP's time-average age with
  objective "age"). See `AgeControl`.

Every strategy records `trace`: (time_ns, period_ms, phase) at each change of
period, for plots.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from wiremote.nodes.clock import next_slot_ns

__all__ = [
    "AcpParams",
    "AgeControl",
    "FixedPeriod",
    "OptimalParams",
    "PeriodDelayOptimiser",
    "SendStrategy",
    "make_strategy",
]


class SendStrategy:
    """What every send strategy answers: when to send next, given sends and echoes."""

    name = "abstract"

    def __init__(self) -> None:
        self.trace: list[tuple[int, float, str]] = []

    def next_send_ns(self, now_ns: int) -> int:
        """When the next message should leave (the sender's clock)."""
        raise NotImplementedError

    def on_sent(self, seq: int, sent_ns: int) -> None:
        """A message left at sent_ns."""

    def on_echo(self, seq: int, delay_ns: int, now_ns: int) -> None:
        """The receiver says message `seq` arrived `delay_ns` after it was sent."""


class FixedPeriod(SendStrategy):
    """A constant period on an absolute schedule (the baseline)."""

    name = "fixed"

    def __init__(self, period_ms: float):
        super().__init__()
        self.period_ns = int(period_ms * 1e6)
        self._deadline_ns: int | None = None

    @property
    def period_ms(self) -> float:
        """The period, ms."""
        return self.period_ns * 1e-6

    def next_send_ns(self, now_ns: int) -> int:
        """The current deadline; the first call starts the schedule at now_ns."""
        if self._deadline_ns is None:
            self._deadline_ns = now_ns
            self.trace.append((now_ns, self.period_ms, "fixed"))
        return self._deadline_ns

    def on_sent(self, seq: int, sent_ns: int) -> None:
        """A message left: the deadline moves one period on (or past the missed slots)."""
        # Absolute schedule: a late send does not shift the later ones; a send
        # later than a whole period skips the missed slots instead of bursting.
        assert self._deadline_ns is not None
        self._deadline_ns = next_slot_ns(self._deadline_ns, self.period_ns, sent_ns)


class PoissonSends(SendStrategy):
    """Exponential gaps of mean `period_ms` (a Poisson stream): the reference of age-of-information
    theory (M/M/1 and its multi-source forms), not a good sender — its gaps are as often long as
    short. Drawn from `rng`, a seeded generator (the config's seed), so a run repeats."""

    name = "poisson"

    def __init__(self, period_ms: float, rng: Any):
        super().__init__()
        self.period_ms = period_ms
        self._rng = rng
        self._deadline_ns: int | None = None

    def _gap_ns(self) -> int:
        return max(1, int(self._rng.exponential(self.period_ms) * 1e6))

    def next_send_ns(self, now_ns: int) -> int:
        """The current deadline; the first call starts the stream one gap after now_ns."""
        if self._deadline_ns is None:
            self._deadline_ns = now_ns + self._gap_ns()
            self.trace.append((now_ns, self.period_ms, "poisson"))
        return self._deadline_ns

    def on_sent(self, seq: int, sent_ns: int) -> None:
        """A message left: the next one a fresh gap after its deadline (or after now, if late)."""
        assert self._deadline_ns is not None
        self._deadline_ns = max(self._deadline_ns, sent_ns) + self._gap_ns()


class _VariablePeriod(SendStrategy):
    """Deadline-based sending at a period that the subclass changes, with a send log."""

    def __init__(self, period_ms: float, min_period_ms: float, max_period_ms: float):
        super().__init__()
        if not 0 < min_period_ms <= max_period_ms:
            raise ValueError("expected 0 < min_period_ms <= max_period_ms")
        self.min_period_ms = min_period_ms
        self.max_period_ms = max_period_ms
        self.period_ns = int(min(max(period_ms, min_period_ms), max_period_ms) * 1e6)
        self._deadline_ns: int | None = None
        self._sent_ns: dict[int, int] = {}
        self._last_echo_seq = -1
        # Messages the last echo stood for: 1 + those lost (or overtaken, which the
        # receiver ignores) since the echo before it. Every missing one lengthens the
        # interval between deliveries, which is what the receiver's age depends on.
        self._echo_gap = 1
        self._last_echo_sent_ns: int | None = None
        self._phase = "start"

    @property
    def period_ms(self) -> float:
        """The current period, ms."""
        return self.period_ns * 1e-6

    def _set_period(self, period_ms: float, now_ns: int, phase: str) -> None:
        period_ms = min(max(period_ms, self.min_period_ms), self.max_period_ms)
        new_ns = int(round(period_ms * 1e6))
        if self._deadline_ns is not None:
            # The next send moves with the period, but never into the past.
            self._deadline_ns = max(now_ns, self._deadline_ns - self.period_ns + new_ns)
        self.period_ns = new_ns
        self._phase = phase
        self.trace.append((now_ns, self.period_ms, phase))

    def next_send_ns(self, now_ns: int) -> int:
        if self._deadline_ns is None:
            self._deadline_ns = now_ns
            self.trace.append((now_ns, self.period_ms, self._phase))
        return self._deadline_ns

    def on_sent(self, seq: int, sent_ns: int) -> None:
        if self._deadline_ns is None:
            self._deadline_ns = sent_ns
        self._deadline_ns = next_slot_ns(self._deadline_ns, self.period_ns, sent_ns)
        self._sent_ns[seq] = sent_ns
        if len(self._sent_ns) > 4096:  # echoes that will never come
            del self._sent_ns[next(iter(self._sent_ns))]
        self._after_send(sent_ns)

    def on_echo(self, seq: int, delay_ns: int, now_ns: int) -> None:
        if seq <= self._last_echo_seq:
            return  # reordered: an older message arrived after a newer one
        self._echo_gap = seq - self._last_echo_seq if self._last_echo_seq >= 0 else 1
        self._last_echo_seq = seq
        sent_ns = self._sent_ns.get(seq)
        if sent_ns is None:
            return
        self._on_delay(seq, sent_ns, delay_ns * 1e-6, now_ns)
        self._last_echo_sent_ns = sent_ns

    def _after_send(self, sent_ns: int) -> None:
        pass

    def _on_delay(self, seq: int, sent_ns: int, delay_ms: float, now_ns: int) -> None:
        raise NotImplementedError


def _half_width(d: list[float], z: float) -> float:
    """z · standard error of the mean of `d`, inflated for the lag-1 autocorrelation
    that queueing gives consecutive delays (iid errors would be too optimistic)."""
    n = len(d)
    if n < 3:
        return math.inf
    m = sum(d) / n
    var = sum((x - m) ** 2 for x in d) / (n - 1)
    if var == 0.0:
        return 0.0
    rho = sum((d[i] - m) * (d[i + 1] - m) for i in range(n - 1)) / ((n - 1) * var)
    rho = min(max(rho, 0.0), 0.95)
    var_mean = var / n * (1 + rho) / (1 - rho)
    # Queueing delays stay correlated well beyond lag 1 (an AR(1) model is too
    # optimistic near saturation): the variance of the means of ten consecutive
    # batches bounds it from the data itself; the larger of the two is used.
    batches = 10
    if n >= 2 * batches:
        size = n // batches
        means = [sum(d[k * size : (k + 1) * size]) / size for k in range(batches)]
        mm = sum(means) / batches
        var_mean = max(var_mean, sum((x - mm) ** 2 for x in means) / (batches - 1) / batches)
    return z * math.sqrt(var_mean)


class _Samples:
    """Delay samples of one measurement window: mean, confidence half-width, trend."""

    def __init__(self, maxlen: int | None = None):
        self.t_s: deque[float] = deque(maxlen=maxlen)
        self.d_ms: deque[float] = deque(maxlen=maxlen)
        self.gaps: deque[int] = deque(maxlen=maxlen)  # messages each echo stood for (1: none lost)
        self._gap_sum = 0

    def add(self, t_s: float, delay_ms: float, gap: int = 1) -> None:
        if self.gaps.maxlen is not None and len(self.gaps) == self.gaps.maxlen:
            self._gap_sum -= self.gaps[0]
        self.t_s.append(t_s)
        self.d_ms.append(delay_ms)
        self.gaps.append(gap)
        self._gap_sum += gap

    def gap_mean(self) -> float:
        """Messages sent per message delivered: the mean interval between deliveries is this
        times the period (exactly 1.0 while nothing is lost)."""
        return self._gap_sum / len(self.gaps) if self.gaps else 1.0

    def cost(self, period_ms: float) -> float:
        """Mean peak age at the receiver at this period: mean inter-delivery interval + mean delay."""
        return period_ms * self.gap_mean() + self.mean()

    def cost_half_width(self, period_ms: float, z: float) -> float:
        """Confidence half-width of `cost`: the delay's and the interval's, added (conservative)."""
        hw = self.half_width(z)
        if self._gap_sum == len(self.gaps):
            return hw  # nothing lost: the interval is the period, known exactly
        return hw + period_ms * _half_width([float(g) for g in self.gaps], z)

    def __len__(self) -> int:
        return len(self.d_ms)

    @classmethod
    def from_values(cls, delays_ms: list[float]) -> _Samples:
        out = cls()
        out.d_ms.extend(delays_ms)
        out.t_s.extend(range(len(delays_ms)))
        out.gaps.extend([1] * len(delays_ms))
        out._gap_sum = len(delays_ms)
        return out

    def mean(self) -> float:
        return sum(self.d_ms) / len(self.d_ms)

    def half_width(self, z: float) -> float:
        """z · standard error of the mean, inflated for the lag-1 autocorrelation
        that queueing gives consecutive delays (iid errors would be too optimistic)."""
        return _half_width(list(self.d_ms), z)

    def trend(self) -> tuple[float, float]:
        """Least-squares slope of delay over send time (ms per s) and its t statistic."""
        n = len(self.d_ms)
        if n < 4:
            return 0.0, 0.0
        t, d = list(self.t_s), list(self.d_ms)
        mt, md = sum(t) / n, sum(d) / n
        sxx = sum((x - mt) ** 2 for x in t)
        if sxx == 0.0:
            return 0.0, 0.0
        slope = sum((x - mt) * (y - md) for x, y in zip(t, d, strict=True)) / sxx
        r = [y - md - slope * (x - mt) for x, y in zip(t, d, strict=True)]
        ss = sum(e * e for e in r)
        se = math.sqrt(ss / (n - 2) / sxx) if ss > 0 else 0.0
        if se > 0:
            # Queueing delays are autocorrelated: a random excursion looks like a trend
            # to the iid formula. Inflate the error as for a mean (lag-1, AR(1)).
            rho = min(max(sum(a * b for a, b in zip(r, r[1:], strict=False)) / ss, 0.0), 0.95)
            se *= math.sqrt((1 + rho) / (1 - rho))
        return slope, (slope / se if se > 0 else math.inf)

    def span_s(self) -> float:
        return self.t_s[-1] - self.t_s[0] if len(self.t_s) > 1 else 0.0


@dataclass(frozen=True)
class OptimalParams:
    """The period + delay optimiser. Periods are a geometric grid through `initial_period_ms`."""

    initial_period_ms: float = 10.0
    min_period_ms: float = 1.0
    # Well below the robot's 200 ms watchdog, so that even the slowest candidate
    # plus a lost message or two keeps the robot moving.
    max_period_ms: float = 50.0
    step_ratio: float = 1.1  # neighbouring candidates differ by this factor
    confidence_z: float = 2.0  # z of the confidence interval of a candidate's cost
    # A candidate's estimate pools the settled delays of all its segments, up to the
    # last window_samples of them (older ones are forgotten: the channel changes).
    window_samples: int = 600
    # A segment at a candidate ends with min_samples settled delays, and a probe
    # goes on until its estimate is known to `precision` of its cost or is clearly
    # worse or better than the leader's, for at most max_samples delays or max_probe_ms.
    precision: float = 0.03
    min_samples: int = 12
    max_samples: int = 200
    max_probe_ms: float = 1500.0
    # Delays of messages sent within this many mean delays (at least settle_min_ms)
    # of a period change are discarded: the queue has not reached its new state.
    settle_delays: float = 10.0
    settle_min_ms: float = 30.0
    # Share of the time spent away from the leader once its neighbours are known.
    probe_fraction: float = 0.2
    # The longer neighbour, judged on fewer delays than this, is probed again (within
    # the budget) even if it looked worse: a few autocorrelated delays can mislead,
    # and on the flat, long side of the minimum a probe costs little.
    trusted_samples: int = 48
    # A queue building (at the start, or at the leader when the link got slower): a
    # delay slope whose t statistic, corrected for the delays' autocorrelation, is
    # above trend_t and whose rise over the segment is trend_rise of the cost.
    trend_t: float = 6.0
    trend_rise: float = 0.5
    backoff: float = 1.5  # ... then start again at least this much slower
    # Recent delays at the leader whose mean differs from the leader's estimate by
    # this share of its delay (and beyond both confidence intervals) mean the
    # channel changed: every estimate is dropped and the search starts again.
    change_threshold: float = 0.3
    change_samples: int = 96  # ... over its latest this many delays
    max_step: int = 4  # the search's longest stride, in candidates


class PeriodDelayOptimiser(_VariablePeriod):
    """Minimise period + one-way delay by measurement, after the source study's reference [1].

    The published method: each message carries an id, the receiver echoes it,
    the sender measures the delay at candidate periods in turn and keeps the one
    whose period + delay is smallest, re-probing as the channel changes. What
    this implementation adds, and why:

    - **Estimates pooled over visits.** Period + delay is flat near its minimum
      and queueing delays are noisy and autocorrelated, so one short window per
      candidate cannot rank neighbours. Each candidate keeps the settled delays of
      all its visits (the last `window_samples`); its cost is the mean interval
      between deliveries (the period times the messages each echo stood for: a
      loss lengthens it) plus the mean delay, with a confidence half-width
      corrected for the autocorrelation. The leader is the candidate with the
      lowest cost.
    - **Search, then a budgeted local bandit.** While a neighbour of the leader is
      unmeasured, it is measured (a clear improvement doubles the stride in that
      direction, up to `max_step`, so a bad start converges in a few segments).
      Once both are known, the sender stays at the leader and probes the
      neighbour whose cost's lower confidence bound is below the leader's cost —
      optimism where the data cannot yet tell — with at most `probe_fraction` of
      the time away from the leader. As the estimates sharpen, a clearly worse
      neighbour is no longer probed; on a flat minimum, the neighbours probed
      cost almost what the leader does.
    - **Cheap probes.** A probe ends as soon as it is clearly worse than the
      leader; the delays of a queue a probe left behind are discarded by the
      settle time, not added to the leader's estimate.
    - **A second look at the long side.** A longer neighbour judged on fewer than
      `trusted_samples` delays is probed again (one transient can mislead), first
      of all while the leader loses messages: a finite buffer that drops makes
      every shorter period cost about the same, and only a longer one leads off
      that plateau. While the leader loses messages, a longer probe is also not
      cut short as worse before `trusted_samples` delays: one busy period of the
      full buffer it starts from could otherwise condemn it for the whole run.
    - **Recovery from a queue.** At a period shorter than the link's service time
      the delay rises without bound. A significant rising trend (at the start, or
      at the leader when the link got slower) drops every estimate and starts
      again at `backoff` × the period or 1.5 × the service time the trend implies.
    - **Following the channel.** A segment at the leader that disagrees with its
      estimate by `change_threshold` of the cost drops every estimate and searches
      again, in the direction of the change.
    - **Watchdog-safe.** Periods are capped at `max_period_ms` (default 50 ms,
      a quarter of the robot's 200 ms watchdog).
    """

    name = "optimal"

    def __init__(self, params: OptimalParams = OptimalParams()):
        super().__init__(params.initial_period_ms, params.min_period_ms, params.max_period_ms)
        p = self.params = params
        if p.step_ratio <= 1.0:
            raise ValueError("step_ratio must exceed 1")
        initial = self.period_ms
        log_r = math.log(p.step_ratio)
        below = int(math.floor(math.log(initial / p.min_period_ms) / log_r + 1e-9))
        above = int(math.floor(math.log(p.max_period_ms / initial) / log_r + 1e-9))
        self.grid_ms = [initial * p.step_ratio**k for k in range(-below, above + 1)]
        self._backoff_steps = max(1, math.ceil(math.log(p.backoff) / log_r))
        self.index = below
        self._estimates: dict[int, _Samples] = {}
        self._recent = _Samples(maxlen=p.change_samples)  # the leader's latest delays
        self.leader: int | None = None
        # The first search step is to a longer period: the cost is flat on that side
        # and steep (a queue, losses) on the other, so it is the cheap one to try.
        self._direction = 1
        self._step = 1
        self._segment = _Samples()
        self._segment_start_ns = 0
        self._settle_until_ns = 0
        self._last_delay_ms = 0.0
        self._dwell_until_ns = 0
        self._away_since_ns: int | None = None
        self._started = False
        self.converged_ns: int | None = None  # when the search last found both neighbours worse

    # --- estimates --------------------------------------------------------------------
    def cost_ms(self, index: int) -> float:
        """The pooled cost estimate of candidate `index` (inf: not measured enough)."""
        s = self._estimates.get(index)
        if s is None or len(s) < self.params.min_samples:
            return math.inf
        return s.cost(self.grid_ms[index])

    def _half_width_ms(self, index: int) -> float:
        s = self._estimates.get(index)
        if s is None or len(s) < self.params.min_samples:
            return math.inf
        return s.cost_half_width(self.grid_ms[index], self.params.confidence_z)

    def _leader(self) -> int | None:
        known = [i for i in self._estimates if math.isfinite(self.cost_ms(i))]
        # Ties go to the longer period: the curve is steeper on the short side.
        return min(known, key=lambda i: (self.cost_ms(i), -i)) if known else None

    def _merge_segment(self) -> None:
        s = self._segment
        if not len(s):
            return
        pooled = self._estimates.setdefault(self.index, _Samples(maxlen=self.params.window_samples))
        for t, d, g in zip(s.t_s, s.d_ms, s.gaps, strict=True):
            pooled.add(t, d, g)

    def _forget(self) -> None:
        """The channel changed: every estimate is dropped."""
        self._estimates = {}
        self._recent = _Samples(maxlen=self.params.change_samples)
        self.leader = None
        self._step = 1

    # --- segments ---------------------------------------------------------------------
    def _enter(self, phase: str, index: int, now_ns: int) -> None:
        p = self.params
        self.index = max(0, min(index, len(self.grid_ms) - 1))
        self._set_period(self.grid_ms[self.index], now_ns, phase)
        self._segment_start_ns = now_ns
        settle_ms = max(p.settle_min_ms, p.settle_delays * self._last_delay_ms, 2 * self.period_ms)
        self._settle_until_ns = now_ns + int(settle_ms * 1e6)
        self._segment = _Samples()

    def _after_send(self, sent_ns: int) -> None:
        if not self._started:
            self._started = True
            self._enter("probe", self.index, sent_ns)
            return
        if (sent_ns - self._segment_start_ns) * 1e-6 > 2 * self.params.max_probe_ms:
            # Echoes stopped coming (loss, a dead link): decide with what there is.
            if self._phase == "drain":
                self._search(sent_ns)
            else:
                self._end_segment(sent_ns)

    def _on_delay(self, seq: int, sent_ns: int, delay_ms: float, now_ns: int) -> None:
        self._last_delay_ms = delay_ms
        if self._phase == "drain":
            if sent_ns >= self._segment_start_ns and self._drained(delay_ms):
                self._search(now_ns)
            return
        if sent_ns < self._settle_until_ns:
            return
        self._segment.add(sent_ns * 1e-9, delay_ms, self._echo_gap)
        p = self.params
        n = len(self._segment)
        if n < p.min_samples:
            return
        at_leader = self.leader is None or self.index == self.leader
        if at_leader:
            # At the leader a segment is a fixed stretch of samples (a dwell, or the
            # first measurement): enough to test it for a change or a queue.
            if n >= 2 * p.min_samples or (self._phase == "dwell" and now_ns >= self._dwell_until_ns):
                self._end_segment(now_ns)
            return
        # A probe: done once its pooled estimate decides against (or for) the leader.
        assert self.leader is not None
        pooled = self._pooled_with_segment()
        period_ms = self.period_ms
        cost = pooled.cost(period_ms)
        hw = pooled.cost_half_width(period_ms, p.confidence_z)
        lead_cost, lead_hw = self.cost_ms(self.leader), self._half_width_ms(self.leader)
        # While the leader loses messages (a finite buffer's plateau), the longer probe is the
        # way off it, and cheap: it is not judged worse on a few autocorrelated delays.
        losing = self._estimates[self.leader].gap_mean() > 1.01
        hasty = losing and self.index > self.leader and n < p.trusted_samples
        worse = cost - hw > lead_cost + lead_hw and not hasty
        elapsed_ms = (now_ns - self._segment_start_ns) * 1e-6
        better = cost + hw < lead_cost - lead_hw
        if worse or better or hw <= p.precision * cost or n >= p.max_samples or elapsed_ms >= p.max_probe_ms:
            self._end_segment(now_ns)

    def _pooled_with_segment(self) -> _Samples:
        pooled = _Samples()
        old = self._estimates.get(self.index)
        for src in (old, self._segment) if old is not None else (self._segment,):
            for t, d, g in zip(src.t_s, src.d_ms, src.gaps, strict=True):
                pooled.add(t, d, g)
        return pooled

    def _queue_building(self, s: _Samples) -> bool:
        p = self.params
        if len(s) < p.min_samples:
            return False
        slope, t = s.trend()
        return t > p.trend_t and slope * s.span_s() > p.trend_rise * s.cost(self.period_ms)

    def _runaway(self, s: _Samples) -> bool:
        """A queue no trend test is needed for: the leader's delays are above twice the
        lowest cost measured (a period + delay can only be that bad with a queue)."""
        costs = [self.cost_ms(i) for i in self._estimates]
        floor = min(costs, default=math.inf)
        return math.isfinite(floor) and s.mean() > 2 * floor

    def _changed(self) -> int:
        """+1 / −1 when the leader's recent delays say its delay rose / fell; 0 when they agree.

        Recent: the last `change_samples` at the leader. A single segment is too short
        for autocorrelated delays: its confidence interval would be too optimistic."""
        p = self.params
        leader = self.leader
        s = self._recent
        for t, d, g in zip(self._segment.t_s, self._segment.d_ms, self._segment.gaps, strict=True):
            s.add(t, d, g)
        if leader is None or len(s) < (s.d_ms.maxlen or 0) or leader not in self._estimates:
            return 0
        old = self._estimates[leader]
        if len(old) < p.min_samples:
            return 0
        change = s.mean() - old.mean()
        if abs(change) > p.change_threshold * old.mean() and abs(change) > (
            s.half_width(p.confidence_z) + old.half_width(p.confidence_z)
        ):
            return 1 if change > 0 else -1
        return 0

    def _end_segment(self, now_ns: int) -> None:
        s = self._segment
        at_leader = self.leader is None or self.index == self.leader
        if len(s) < 3:
            # Nothing usable was measured: back to the leader (or stay), never a success.
            self._goto(self.leader if self.leader is not None else self.index, "dwell", now_ns)
            return
        if at_leader and (self._queue_building(s) or self._runaway(s)):
            self._back_off(now_ns)
            return
        if at_leader:
            change = self._changed()
            if change:
                self._forget()
                self._direction = change
                self._merge_segment()
                self.leader = self.index
                self._search(now_ns)
                return
        previous = self.leader
        previous_cost = self.cost_ms(previous) if previous is not None else math.inf
        previous_hw = self._half_width_ms(previous) if previous is not None else math.inf
        self._merge_segment()
        self.leader = self._leader()
        if self.leader != previous:
            self._recent = _Samples(maxlen=self.params.change_samples)
        if previous is not None and self.leader == self.index != previous:
            # The probe won: a clear win lengthens the stride in its direction.
            self._direction = 1 if self.index > previous else -1
            clear = self.cost_ms(self.index) + self._half_width_ms(self.index) < previous_cost - previous_hw
            self._step = min(self._step * 2, self.params.max_step) if clear else 1
        elif previous is not None and self.index != previous:
            self._step = 1
            if self._left_a_queue(previous):
                # Drain it at a slower period first, or the leader's next segment
                # measures the probe's queue (at a period equal to a constant service
                # time it would never drain).
                self._enter("drain", previous + self._backoff_steps, now_ns)
                return
        self._search(now_ns)

    def _left_a_queue(self, leader: int) -> bool:
        p = self.params
        s, lead = self._segment, self._estimates[leader]
        excess = s.mean() - lead.mean()
        return excess > p.change_threshold * lead.cost(self.grid_ms[leader]) and excess > 2 * (
            s.half_width(p.confidence_z) + lead.half_width(p.confidence_z)
        )

    def _drained(self, delay_ms: float) -> bool:
        assert self.leader is not None  # a drain follows a probe that lost to the leader
        lead = self._estimates[self.leader]
        return delay_ms <= lead.mean() + lead.half_width(self.params.confidence_z)

    def _search(self, now_ns: int) -> None:
        """Go where the next measurement is most useful: an unmeasured neighbour of the
        leader, else (within the probing budget) the neighbour that may yet be better."""
        leader = self.leader
        assert leader is not None
        last = len(self.grid_ms) - 1
        unknown = [
            j
            for j in (leader + self._direction, leader - self._direction)
            if 0 <= j <= last and not math.isfinite(self.cost_ms(j))
        ]
        if unknown:
            target = unknown[0]
            stride = leader + self._direction * self._step
            stride_unknown = 0 <= stride <= last and not math.isfinite(self.cost_ms(stride))
            if target == leader + self._direction and self._step > 1 and stride_unknown:
                target = stride
            self._goto(target, "probe", now_ns)
            return
        if self._phase != "dwell" and self._away_since_ns is None:
            self.converged_ns = now_ns  # a search ended: both neighbours measured worse
        if self.index == leader and self._phase == "dwell" and now_ns >= self._dwell_until_ns:
            # Probes start from the leader only, so that the budget holds between them.
            lead_cost = self.cost_ms(leader)
            untrusted = leader + 1 <= last and len(self._estimates[leader + 1]) < self.params.trusted_samples
            # A leader that loses messages may sit on a finite buffer's plateau, where
            # every shorter period costs about the same: the untrusted longer neighbour
            # goes first then, as the way off it.
            losing = self._estimates[leader].gap_mean() > 1.01
            hopeful = [
                (not (j > leader and untrusted and losing), self.cost_ms(j) - self._half_width_ms(j), j)
                for j in (leader - 1, leader + 1)
                if 0 <= j <= last
                and (self.cost_ms(j) - self._half_width_ms(j) < lead_cost or (j > leader and untrusted))
            ]
            if hopeful:
                if self._away_since_ns is None:
                    self._away_since_ns = now_ns
                self._goto(min(hopeful)[2], "probe", now_ns)
                return
        self._goto(leader, "dwell", now_ns)

    def _goto(self, index: int, phase: str, now_ns: int) -> None:
        if phase == "dwell" and self._away_since_ns is not None:
            # Budget: the time away from the leader buys (1 − f)/f of it at the leader.
            f = self.params.probe_fraction
            away_ms = (now_ns - self._away_since_ns) * 1e-6
            self._dwell_until_ns = now_ns + int(away_ms * (1 - f) / f * 1e6)
            self._away_since_ns = None
        if index == self.index and phase == self._phase:
            # The same candidate again: a new segment, no period change, no settling.
            self._segment_start_ns = now_ns
            self._segment = _Samples()
            return
        self._enter(phase, index, now_ns)

    def _back_off(self, now_ns: int) -> None:
        """The period builds a queue (too fast a start, or the channel got slower): start over, slower.

        The delay's slope over send time is (S − T)/T for a server of service
        time S fed every T, so the samples estimate S = T·(1 + slope); go to 1.5·S
        (which also drains the queue) or `backoff`·T, whichever is slower.
        """
        slope_ms_per_s, _ = self._segment.trend()
        service_ms = self.period_ms * (1 + max(0.0, slope_ms_per_s) * 1e-3)
        target_ms = max(self.params.backoff * self.period_ms, 1.5 * service_ms)
        steps = max(
            self._backoff_steps,
            math.ceil(math.log(target_ms / self.period_ms) / math.log(self.params.step_ratio)),
        )
        self._forget()
        self._direction = 1
        # Measured afresh as a first segment: its settle time (a multiple of the
        # last, long delay) lets the queue drain before any sample counts.
        self._enter("backoff", self.index + steps, now_ns)
        self._phase = "probe"


@dataclass(frozen=True)
class AcpParams:
    """The Age Control Protocol's rate control (Shreedhar, Kaul and Yates)."""

    initial_period_ms: float = 10.0
    min_period_ms: float = 1.0
    max_period_ms: float = 50.0  # well below the robot's 200 ms watchdog
    # κ: the desired change of the backlog (messages in flight) per epoch on
    # an additive step. ACP uses 1 update on Internet paths with RTTs of
    # hundreds of ms; a wireless hop of ~10 ms carries about one message in
    # flight, so the step here is a fraction of a message: 0.08 moves the
    # period by about 5% an epoch, well inside the ±10% band around the optimum.
    step_backlog: float = 0.08
    # A control epoch lasts at least this long and this many feedback delays,
    # and ends only with min_samples delays of messages sent at its rate:
    # queueing delays are autocorrelated, and fewer (32) left the epoch's age
    # ±5 ms noisy on a 10 ms server, against ~0.5 ms between neighbouring rates.
    min_epoch_ms: float = 100.0
    epoch_rtts: float = 2.0
    min_samples: int = 144
    # A change of the epoch's age smaller than this many standard errors is noise:
    # the last direction is kept (with an additive step) instead of reversing.
    significance_z: float = 0.25
    rtt_gain: float = 0.125  # EWMA gain of the feedback delay (send → echo received)
    # What "age" the protocol minimises: "peak", period + delay (the study's
    # measure, the mean peak age), or "age", the time-average age at the
    # receiver (ACP's own objective, whose optimum is at a longer period).
    objective: str = "peak"


class AgeControl(_VariablePeriod):
    """ACP: AIMD on the update rate, driven by the changes in average age and backlog.

    Each control epoch k the sender measures the age Δ_k (by default the mean peak
    age, period + delay; ACP's time-average age with objective "age") and backlog
    B_k (messages in flight) of the messages it sent at the epoch's rate, and
    compares them with the previous epoch's: δ = Δ_k − Δ_{k−1}, b = B_k − B_{k−1}.
    Age against backlog is U-shaped, so

    - b and δ of the same sign (more backlog, more age; or less and less): we are
      past the minimum: decrease the backlog, by κ (DEC) the first time and
      multiplicatively, by (1 − 2^−γ)·B_k with γ counting consecutive decreases
      (MDEC), after that — this is what drains a queue the sender built;
    - opposite signs: we are short of the minimum: increase it by κ (INC), γ = 0.

    The new rate makes the backlog change by the desired b* over the next epoch
    of about one feedback delay T̄ (ACP's λ_{k+1} = 1/Z_k + b*/T̄, Z_k the epoch's mean
    send period, T̄ the smoothed time from a send to its echo).

    Estimates (what ACP+ refines over ACP): the echoes give clock-synchronised
    one-way delays, so rather than inferring age from acknowledgement times the
    sender uses the exact relations for periodic sending through a FIFO link:
    average age = E[Y²]/(2E[Y]) + E[D] and backlog = E[D]/E[Y] (Little), Y the
    send periods and D the one-way delays of the epoch's messages. This avoids the
    bias of timing the echoes' arrival, which the robot's 10 ms status tick quantises.

    Tuned for a wireless hop of ~10 ms, where the mean peak age must stay within
    10% of its optimum (the band is narrow: on D/M/1 with S = 10 ms, periods
    13.6-23.5 ms; on D/D/1 with a 2-message buffer, 10-11 ms, and any period
    below 10 ms costs 50% more):

    - **Epochs of 144 delays** (was 32): the epoch's age must resolve the
      difference one step makes, and autocorrelated queueing delays average out
      slowly. With 32 the per-epoch age was ±5 ms noise on a 10 ms server, and the
      AIMD walked at random between 13 and 50 ms.
    - **κ = 0.08** (was 0.1) and **significance z = 0.25** (was 0.5): a step of
      about 5% of the period, so the oscillation stays inside the band; the longer
      epochs make a smaller z safe, and it lets the sign of δ turn the AIMD
      sooner at the edges of the band.
    - **MDEC drains only the excess**: −(1 − 2^−γ)·(B_k − B_ref), at least κ, with
      B_ref the backlog of the epoch before the decreases began. ACP's
      −(1 − 2^−γ)·B_k drains the whole backlog, which on a hop with about one
      message in flight doubled the period past the optimum at every turn.
    - **Backlog by Little's law on the admitted messages** (B = E[D]/E[Y], Y the
      intervals between deliveries, not the send periods): on a finite buffer
      that drops the excess, the backlog stays at the buffer's while the age
      rises; measured at the send rate it fell, which ACP reads as "too slow" (INC).
    - **Objective "peak" by default** (period + delay, the study's measure): ACP's
      own time-average age ("age") has its optimum at a longer period; the
      Send-strategy precision table in BENCHMARKS.md judges the peak age.

    Reference: Shreedhar, Kaul, Yates, "An Age Control Transport Protocol for
    Delivering Fresh Updates in the Internet-of-Things", IEEE WoWMoM 2019; "ACP+:
    An Age Control Protocol for the Internet", IEEE/ACM ToN 32(4), 2024.
    """

    name = "acp"

    def __init__(self, params: AcpParams = AcpParams()):
        super().__init__(params.initial_period_ms, params.min_period_ms, params.max_period_ms)
        if params.objective not in ("age", "peak"):
            raise ValueError("objective must be 'age' or 'peak'")
        self.params = params
        self._epoch_start_ns: int | None = None
        self._epoch_sends: list[int] = []
        self._epoch_delays: list[float] = []
        # Send-time gaps between consecutive delivered messages: a lost one lengthens
        # the gap, as it lengthens the interval between deliveries at the receiver.
        self._epoch_intervals_ms: list[float] = []
        self._rtt_ms: float | None = None
        self._previous: tuple[float, float, float, float] | None = None  # age, backlog, delay se, interval
        self._last_direction = 0
        self._last_echo_ns = 0
        self._gamma = 0
        self._decreasing = False
        self._ref_backlog = 0.0
        self.epochs: list[tuple[int, float, float, str]] = []  # (end ns, age ms, backlog, action)

    def _epoch_ms(self) -> float:
        rtt = self._rtt_ms if self._rtt_ms is not None else 0.0
        return max(self.params.min_epoch_ms, self.params.epoch_rtts * rtt)

    def _start_epoch(self, now_ns: int) -> None:
        self._epoch_start_ns = now_ns
        self._epoch_sends = []
        self._epoch_delays = []
        self._epoch_intervals_ms = []

    def _after_send(self, sent_ns: int) -> None:
        epoch_start_ns = self._epoch_start_ns
        if epoch_start_ns is None:
            self._start_epoch(sent_ns)
            epoch_start_ns = sent_ns
            self.trace.append((sent_ns, self.period_ms, "acp"))
        self._epoch_sends.append(sent_ns)
        silent_ms = (sent_ns - max(self._last_echo_ns, epoch_start_ns)) * 1e-6
        if silent_ms >= max(4 * self._epoch_ms(), 20 * self.period_ms):
            # Echoes stopped: no information; keep the rate and start again.
            self._start_epoch(sent_ns)

    def _on_delay(self, seq: int, sent_ns: int, delay_ms: float, now_ns: int) -> None:
        p = self.params
        self._last_echo_ns = now_ns
        feedback_ms = (now_ns - sent_ns) * 1e-6
        self._rtt_ms = (
            feedback_ms if self._rtt_ms is None else self._rtt_ms + p.rtt_gain * (feedback_ms - self._rtt_ms)
        )
        if self._epoch_start_ns is None or sent_ns < self._epoch_start_ns:
            return  # sent at an earlier epoch's rate
        self._epoch_delays.append(delay_ms)
        if self._last_echo_sent_ns is not None and self._last_echo_sent_ns >= self._epoch_start_ns:
            self._epoch_intervals_ms.append((sent_ns - self._last_echo_sent_ns) * 1e-6)
        if (now_ns - self._epoch_start_ns) * 1e-6 >= self._epoch_ms() and len(self._epoch_delays) >= (
            p.min_samples
        ):
            self._end_epoch(now_ns)

    def _end_epoch(self, now_ns: int) -> None:
        p = self.params
        sends = self._epoch_sends
        gaps_ms = [(b - a) * 1e-6 for a, b in zip(sends, sends[1:], strict=False)]
        if not gaps_ms:
            self._start_epoch(now_ns)
            return
        z_ms = sum(gaps_ms) / len(gaps_ms)
        delay_ms = sum(self._epoch_delays) / len(self._epoch_delays)
        # The age at the receiver: from the intervals between deliveries (the send
        # gaps of the delivered messages), so that losses count.
        ys = self._epoch_intervals_ms or gaps_ms
        if p.objective == "age":
            age_ms = sum(y * y for y in ys) / (2 * sum(ys)) + delay_ms
        else:
            age_ms = sum(ys) / len(ys) + delay_ms
        # Little's law on the messages the link admitted: their rate is 1/E[Y], not
        # the send rate, so a full buffer that drops the excess reads as the constant
        # backlog it is, not as one that falls while the age rises (which said INC).
        y_ms = sum(ys) / len(ys)
        backlog = delay_ms / y_ms
        se_ms = _Samples.from_values(self._epoch_delays).half_width(1.0)
        if self._previous is None:
            # First epoch: one additive step up, to learn on which side of the minimum we are.
            direction, significant = +1, False
        else:
            d_age = age_ms - self._previous[0]
            significant = abs(d_age) > p.significance_z * math.hypot(se_ms, self._previous[2])
            # The measured backlog E[D]/E[Y] moves with the delay's noise exactly as
            # the age does, which reads as "both rose / both fell" and would always
            # decrease; so its change counts only when significant (a queue building
            # or draining), else it is the change the last action asked for.
            change = backlog - self._previous[1]
            se_backlog = math.hypot(se_ms / y_ms, self._previous[2] / self._previous[3])
            d_backlog = change if abs(change) > p.significance_z * se_backlog else self._last_direction
            if not significant or d_backlog == 0:
                direction = self._last_direction or +1
            else:
                direction = -1 if d_age * d_backlog > 0 else +1
        # At a bound the kept direction would teach nothing: turn back.
        if direction < 0 and z_ms >= self.max_period_ms * 0.999:
            direction = +1
        elif direction > 0 and z_ms <= self.min_period_ms * 1.001:
            direction = -1
        if direction > 0:
            target, action = p.step_backlog, "inc"
            self._decreasing, self._gamma = False, 0
        elif self._decreasing and significant:
            # MDEC drains the backlog built since the decreases began, not all of it:
            # draining B_k itself overshot to twice the optimal period on a 10 ms server.
            self._gamma += 1
            excess = backlog - self._ref_backlog
            target, action = -max((1 - 2.0**-self._gamma) * excess, p.step_backlog), "mdec"
        else:
            target, action = -p.step_backlog, "dec"
            if not self._decreasing:
                # The backlog before the step that made the age rise: where MDEC aims.
                self._ref_backlog = self._previous[1] if self._previous is not None else 0.0
            self._decreasing = True
        self._last_direction = direction
        self._previous = (age_ms, backlog, se_ms, y_ms)
        # ACP: the backlog changes by b* over about one feedback delay T̄ at the new rate.
        rtt_s = max(self._rtt_ms or 0.0, 1.0) * 1e-3
        rate_hz = 1e3 / z_ms + target / rtt_s
        period_ms = 1e3 / rate_hz if rate_hz > 0 else self.max_period_ms
        self.epochs.append((now_ns, age_ms, backlog, action))
        self._set_period(period_ms, now_ns, action)
        self._start_epoch(now_ns)


def make_strategy(
    name: str,
    period_ms: float,
    *,
    min_period_ms: float = 1.0,
    max_period_ms: float = 50.0,
    watchdog_ms: float | None = None,
    optimal: Mapping[str, Any] | None = None,
    acp: Mapping[str, Any] | None = None,
    rng: Any = None,
) -> SendStrategy:
    """The strategy `name`; `period_ms` is the fixed period, poisson's mean gap and the others'
    starting period.

    `optimal` / `acp` are keyword overrides of OptimalParams / AcpParams; `rng`, a seeded
    numpy Generator, draws poisson's gaps.
    """
    if name == "poisson":
        if rng is None:
            raise ValueError("the poisson strategy needs a seeded generator")
        return PoissonSends(period_ms, rng)
    if watchdog_ms is not None and name != "fixed" and max_period_ms > watchdog_ms / 2:
        raise ValueError(
            f"sender.max_period_ms = {max_period_ms:g} leaves no margin below the robot's "
            f"{watchdog_ms:g} ms watchdog (keep it at most half)"
        )
    if name == "fixed":
        return FixedPeriod(period_ms)
    bounds: dict[str, Any] = dict(
        initial_period_ms=period_ms, min_period_ms=min_period_ms, max_period_ms=max_period_ms
    )
    if name == "optimal":
        return PeriodDelayOptimiser(OptimalParams(**bounds, **(optimal or {})))
    if name == "acp":
        return AgeControl(AcpParams(**bounds, **(acp or {})))
    raise ValueError(f"unknown send strategy {name!r}")
