"""Wheel slip: the world's true slip, the controller's learned model, and its estimation.

The source study's slip is `v = v' + a(v')`: the real wheel speed v is the
commanded speed v' plus an error that depends on v'. Its evaluation table gives,
per commanded-speed bin, the mean and standard deviation of that error (mm/s,
negative: the wheel is slower than commanded). We read the table as signed
errors *in the commanded direction*: the bin is chosen by |v'|, the wheel moves
at sign(v')·max(0, |v'| + e), so a wheel commanded to 0 stays at 0 and slip
never reverses a wheel.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX_BINS",
    "PRIOR_SLIP",
    "WORLD_SLIP",
    "BinnedErrorModel",
    "SlipTable",
    "WorldSlip",
    "apply_error",
    "estimate_slip",
]


# The most bins a slip table may have: at cuts 2-4 the robot's model crosses the wire in the stage
# message, whose slip arrays hold at most this many (PROTOCOL.md §3). The config's edges are
# bounded by it, so that a table the simulator runs is one the wire carries.
MAX_BINS = 16


@dataclass(frozen=True)
class SlipTable:
    """Per-bin error of the wheel speed in the commanded direction (mm/s)."""

    edges_mm_s: tuple[float, ...] = (400.0,)  # bin i covers [edges[i-1], edges[i]) of |v'|
    mean_mm_s: tuple[float, ...] = (-45.7, -146.0)
    sd_mm_s: tuple[float, ...] = (5.71, 33.6)

    def __post_init__(self) -> None:
        bins = len(self.edges_mm_s) + 1
        if len(self.mean_mm_s) != bins or len(self.sd_mm_s) != bins:
            raise ValueError(f"a slip table with {bins - 1} edges needs {bins} means and sds")
        if list(self.edges_mm_s) != sorted(self.edges_mm_s) or any(e <= 0 for e in self.edges_mm_s):
            raise ValueError("slip bin edges must be positive and increasing")
        if any(sd < 0 for sd in self.sd_mm_s):
            raise ValueError("slip standard deviations cannot be negative")

    @property
    def bins(self) -> int:
        """The number of commanded-speed bins."""
        return len(self.mean_mm_s)

    def bin_of(self, commanded_mm_s: float) -> int:
        """The bin of a commanded speed (mm/s), chosen by its magnitude."""
        return bisect.bisect_right(self.edges_mm_s, abs(commanded_mm_s))


# The two columns of the source study's table.
WORLD_SLIP = SlipTable(mean_mm_s=(-45.7, -146.0), sd_mm_s=(5.71, 33.6))  # "target": the world
PRIOR_SLIP = SlipTable(mean_mm_s=(-40.2, -123.0), sd_mm_s=(2.72, 19.3))  # "prediction": the prior


def apply_error(commanded_mm_s: float, error_mm_s: float) -> float:
    """The real wheel speed for a commanded speed and an error in its direction."""
    if commanded_mm_s == 0.0:
        return 0.0
    magnitude = max(0.0, abs(commanded_mm_s) + error_mm_s)
    return magnitude if commanded_mm_s > 0.0 else -magnitude


class WorldSlip:
    """The true slip of both wheels: drawn per bin once per interval and held.

    Holding the draw for an interval (the table's 1 s measurement interval by
    default) makes the error persist long enough to be learned.
    """

    def __init__(self, table: SlipTable, interval_s: float, rng: np.random.Generator) -> None:
        self.table = table
        self.interval_s = interval_s
        self.rng = rng
        self._interval_index = -1
        self._errors = ((0.0,) * table.bins, (0.0,) * table.bins)

    def errors_at(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(left, right) per-bin errors in force at time t_s (draws a new set per interval)."""
        index = math.floor(t_s / self.interval_s) if self.interval_s > 0 else 0
        if index != self._interval_index:
            # Draw every skipped interval too, so the sequence depends on the seed only.
            for _ in range(max(1, index - self._interval_index)):
                draws = self.rng.normal(self.table.mean_mm_s, self.table.sd_mm_s, size=(2, self.table.bins))
            self._errors = (tuple(draws[0].tolist()), tuple(draws[1].tolist()))
            self._interval_index = index
        return self._errors

    def actual_speeds(self, t_s: float, left_mm_s: float, right_mm_s: float) -> tuple[float, float]:
        """The real (left, right) wheel speeds (mm/s) for commanded ones at time t_s."""
        left_errors, right_errors = self.errors_at(t_s)
        table = self.table
        return (
            apply_error(left_mm_s, left_errors[table.bin_of(left_mm_s)]),
            apply_error(right_mm_s, right_errors[table.bin_of(right_mm_s)]),
        )


class BinnedErrorModel:
    """The learned slip model (step 2 of the pipeline): per wheel and bin, an online
    estimate of the error's mean and variance with exponential forgetting.

    The prior counts as `prior_weight` observations; each update then weighs at
    least `forgetting`, so the model keeps following a slip that changes.
    """

    def __init__(self, prior: SlipTable, forgetting: float = 0.2, prior_weight: float = 2.0) -> None:
        self.table = prior
        self.forgetting = forgetting
        self.prior_weight = prior_weight
        self.mean_mm_s = [
            list(prior.mean_mm_s),
            list(prior.mean_mm_s),
        ]  # [wheel][bin]; 0 left, 1 right
        self.var_mm2_s2 = [[sd * sd for sd in prior.sd_mm_s] for _ in range(2)]
        self.weight = [[prior_weight] * prior.bins for _ in range(2)]
        self.updates = 0
        self.version = 0  # changes whenever the means do (predictions cached on them)

    def snapshot(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The per-bin means (left, right): what crosses the link when step 2 runs remotely."""
        return tuple(self.mean_mm_s[0]), tuple(self.mean_mm_s[1])

    def load(self, left_mm_s: Sequence[float], right_mm_s: Sequence[float]) -> None:
        """Adopt means estimated elsewhere (the far side of a placement cut)."""
        means = [list(left_mm_s), list(right_mm_s)]
        if means != self.mean_mm_s:
            self.mean_mm_s = means
            self.version += 1

    def update(self, wheel: int, bin_index: int, error_mm_s: float) -> None:
        """Fold one observed error (mm/s) of a wheel (0 left, 1 right) in a bin into its estimate."""
        weight = self.weight[wheel][bin_index] + 1.0
        gain = max(1.0 / weight, self.forgetting)
        mean = self.mean_mm_s[wheel][bin_index]
        deviation = error_mm_s - mean
        self.mean_mm_s[wheel][bin_index] = mean + gain * deviation
        self.var_mm2_s2[wheel][bin_index] = (1.0 - gain) * (
            self.var_mm2_s2[wheel][bin_index] + gain * deviation * deviation
        )
        self.weight[wheel][bin_index] = weight
        self.updates += 1
        self.version += 1

    def expected_speed(self, wheel: int, commanded_mm_s: float) -> float:
        """The wheel speed the model expects for a command."""
        return apply_error(commanded_mm_s, self.mean_mm_s[wheel][self.table.bin_of(commanded_mm_s)])

    def command_for(self, wheel: int, wanted_mm_s: float, max_mm_s: float) -> float:
        """The command v' whose expected real speed is `wanted_mm_s` (slip compensation).

        u + e_b = |v| with u in bin b: per bin the candidate is u = |v| − e_b. The
        errors differ per bin, so u + e(u) can overlap or leave gaps at an edge;
        we take the smallest valid candidate (the least-slipping bin), and in a
        gap the edge whose speed comes closest. Saturates at max_mm_s.
        """
        if wanted_mm_s == 0.0:
            return 0.0
        wanted = abs(wanted_mm_s)
        means = self.mean_mm_s[wheel]
        edges = self.table.edges_mm_s
        best = None
        for b, error in enumerate(means):
            low = edges[b - 1] if b > 0 else 0.0
            high = edges[b] if b < len(edges) else math.inf
            candidate = wanted - error
            if low <= candidate < high:
                best = candidate
                break
        if best is None:
            # A gap between bins: no command reaches `wanted` exactly; take the closest edge.
            best = min(
                (e for e in (0.0, *edges)),
                key=lambda u: abs(max(0.0, u + means[self.table.bin_of(u)]) - wanted),
            )
        best = min(best, max_mm_s)
        return best if wanted_mm_s > 0.0 else -best


def estimate_slip(
    segments_per_pair: Sequence[Sequence[tuple[float, float, float]]],
    displacement_mm: Sequence[float],
    turn_rad: Sequence[float],
    wheel_base_mm: float,
    table: SlipTable,
    min_excitation_s: float = 0.1,
) -> dict[tuple[int, int], float]:
    """Least-squares slip per (wheel, bin) from observed motion (step 2, slide 8).

    For each pair of observations j, `segments_per_pair[j]` lists the commands
    held between them as (duration_s, left_mm_s, right_mm_s); `displacement_mm[j]`
    is the signed distance moved along the mean heading and `turn_rad[j]` the
    change of heading. With the real speeds v = v' + sign(v')·e, the study's
    equations (its 1/W before r is a typo for 1/2) are linear in the errors:

        r  = Σ ½(vl + vr)·τ          W·Δθ/2 = Σ ½(vr − vl)·τ

    Unknowns are the errors of the (wheel, bin) pairs the commands visited for
    at least `min_excitation_s`; the others keep their model value and are not
    returned.
    """
    excitation: dict[tuple[int, int], float] = {}
    for segments in segments_per_pair:
        for duration_s, left, right in segments:
            for wheel, speed in ((0, left), (1, right)):
                if speed != 0.0:
                    key = (wheel, table.bin_of(speed))
                    excitation[key] = excitation.get(key, 0.0) + duration_s
    unknowns = sorted(k for k, t in excitation.items() if t >= min_excitation_s)
    if not unknowns:
        return {}
    column = {k: i for i, k in enumerate(unknowns)}
    rows, rhs = [], []
    for segments, r_mm, turn in zip(segments_per_pair, displacement_mm, turn_rad, strict=True):
        row_r = [0.0] * len(unknowns)
        row_t = [0.0] * len(unknowns)
        nominal_r = nominal_t = 0.0
        for duration_s, left, right in segments:
            nominal_r += 0.5 * (left + right) * duration_s
            nominal_t += 0.5 * (right - left) * duration_s
            for wheel, speed, sign_t in ((0, left, -1.0), (1, right, 1.0)):
                if speed == 0.0:
                    continue
                i = column.get((wheel, table.bin_of(speed)))
                if i is not None:
                    direction = 1.0 if speed > 0.0 else -1.0
                    row_r[i] += 0.5 * direction * duration_s
                    row_t[i] += 0.5 * sign_t * direction * duration_s
        rows.append(row_r)
        rhs.append(r_mm - nominal_r)
        rows.append(row_t)
        rhs.append(0.5 * wheel_base_mm * turn - nominal_t)
    solution, *_ = np.linalg.lstsq(np.asarray(rows), np.asarray(rhs), rcond=None)
    return {k: float(solution[column[k]]) for k in unknowns}
