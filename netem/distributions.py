"""Delay distributions with netem's definitions, and correlation that keeps them.

netem draws a jittered delay as `mu + sigma * table[U]`, where the table is the
inverse CDF of a standardised shape (iproute2's `netem/*.c` generators). We use
the same shapes as exact formulas instead of 4096-entry 16-bit tables:

- uniform:      2u - 1                                  (mu +- sigma, netem's default)
- normal:       Phi^-1(u)                               (sigma is the standard deviation)
- pareto:       4/3 * ((1-u)^(-1/3) - 1.5)              (shape a=3, mean 0, sd 2/sqrt(3))
- paretonormal: 0.25 * normal(u) + 0.75 * pareto(u)     (an average of the two quantile
                functions at the same u, as iproute2's paretonormal.c builds its table;
                not a probability mixture)
- empirical:    the standardised quantile function of measured samples
                ((x - mean) / sd, linear between order statistics), like a maketable table.

Correlation is a Gaussian copula: a standard-normal latent z follows an AR(1)
process, u = Phi(z), delay = mu + sigma * shape(u). Every draw therefore has the
configured marginal exactly; the latent coefficient is calibrated so that the
lag-1 Pearson autocorrelation of the delays equals the configured correlation.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import overload

import numpy as np
from numpy.typing import NDArray

SQRT2 = math.sqrt(2.0)
_STANDARD_NORMAL = NormalDist()


@overload
def _INV_CDF(u: float) -> float: ...
@overload
def _INV_CDF(u: NDArray[np.float64]) -> NDArray[np.float64]: ...
def _INV_CDF(u: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
    """Φ⁻¹ of a scalar (statistics, no import cost) or an array (scipy, imported on first use:
    importing scipy.special costs ~0.25 s, most of a short simulation's run time)."""
    if isinstance(u, np.ndarray):
        from scipy import special

        z: NDArray[np.float64] = special.ndtri(u)
        return z
    return _STANDARD_NORMAL.inv_cdf(u)


def _ndtr(z: NDArray[np.float64]) -> NDArray[np.float64]:
    from scipy import special

    u: NDArray[np.float64] = special.ndtr(z)
    return u


def normal_cdf(z: float) -> float:
    """Φ(z): the standard normal CDF."""
    return 0.5 * math.erfc(-z / SQRT2)


def normal_sf(z: float) -> float:
    """1 - Phi(z), accurate in the upper tail (pareto needs it)."""
    return 0.5 * math.erfc(z / SQRT2)


@dataclass(frozen=True)
class Shape:
    """A standardised delay shape: delay = mu + sigma * quantile(u)."""

    name: str

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u; `upper` is 1 - u computed without cancellation."""
        raise NotImplementedError

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The inverse CDF at every element of u (shapes override it with a vectorised formula)."""
        return np.array([self.quantile(float(x), 1.0 - float(x)) for x in u])

    def key(self) -> tuple[object, ...]:
        """What identifies the shape's law (the calibration cache's key)."""
        return (self.name,)


@dataclass(frozen=True)
class Uniform(Shape):
    """netem's default jitter: uniform on mu ± sigma."""

    name: str = "uniform"

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u (`upper` = 1 - u)."""
        return 2.0 * u - 1.0

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse CDF at every element of u."""
        return 2.0 * u - 1.0


@dataclass(frozen=True)
class Normal(Shape):
    """The normal shape; sigma is the standard deviation."""

    name: str = "normal"

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u (`upper` = 1 - u)."""
        return float(_INV_CDF(u)) if u < 0.5 else -float(_INV_CDF(upper))

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse CDF at every element of u."""
        return _INV_CDF(u)


def _pareto(upper: float) -> float:
    # float ** float is typed Any (a negative base gives a complex); the base here is positive.
    q: float = (4.0 / 3.0) * (max(upper, 1e-300) ** (-1.0 / 3.0) - 1.5)
    return q


@dataclass(frozen=True)
class Pareto(Shape):
    """netem's pareto table: shape a = 3, mean 0, sd 2/√3 (a heavy upper tail)."""

    name: str = "pareto"

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u (`upper` = 1 - u)."""
        return _pareto(upper)

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse CDF at every element of u."""
        return (4.0 / 3.0) * (np.maximum(1.0 - u, 1e-300) ** (-1.0 / 3.0) - 1.5)


@dataclass(frozen=True)
class ParetoNormal(Shape):
    """netem's paretonormal: the average of the normal and pareto quantiles at the same u."""

    name: str = "paretonormal"

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u (`upper` = 1 - u)."""
        return 0.25 * Normal().quantile(u, upper) + 0.75 * _pareto(upper)

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse CDF at every element of u."""
        return 0.25 * _INV_CDF(u) + 0.75 * Pareto().quantile_array(u)


@dataclass(frozen=True, eq=False)
class Empirical(Shape):
    """Standardised quantile function of measured samples; `mean_ms`/`sd_ms` say
    which `delay MEAN SD` reproduces the samples themselves."""

    name: str = "empirical"
    sorted_z: tuple[float, ...] = field(default=(), repr=False)
    mean_ms: float = 0.0
    sd_ms: float = 1.0
    source: str = ""

    def quantile(self, u: float, upper: float) -> float:
        """Inverse CDF at u: linear between the order statistics."""
        z = self.sorted_z
        pos = u * (len(z) - 1)
        i = int(pos)
        if i >= len(z) - 1:
            return z[-1]
        return z[i] + (pos - i) * (z[i + 1] - z[i])

    def quantile_array(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inverse CDF at every element of u."""
        z = np.asarray(self.sorted_z)
        q: NDArray[np.float64] = np.interp(u * (len(z) - 1), np.arange(len(z)), z)
        return q

    def cdf(self, z: float) -> float:
        """CDF of the piecewise-linear quantile function (the exact law we draw from)."""
        zs = self.sorted_z
        n = len(zs)
        if z <= zs[0]:
            return 0.0
        if z >= zs[-1]:
            return 1.0
        i = bisect.bisect_right(zs, z) - 1
        width = zs[i + 1] - zs[i]
        frac = (z - zs[i]) / width if width > 0 else 0.0
        return (i + frac) / (n - 1)

    def key(self) -> tuple[object, ...]:
        """The shape's law: its name, source and sample statistics."""
        return (self.name, self.source, len(self.sorted_z), self.mean_ms, self.sd_ms)


def empirical_from_samples(samples_ms: Sequence[float] | NDArray[np.float64], source: str = "") -> Empirical:
    """Build an empirical shape from measured delays (ms), standardised as netem's
    maketable does. Use `delay {shape.mean_ms}ms {shape.sd_ms}ms` to reproduce the
    samples' own scale, or any other mean/sd to reuse only their shape."""
    x = np.asarray(samples_ms, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 2:
        raise ValueError("an empirical distribution needs at least two samples")
    mean = float(x.mean())
    sd = float(x.std())
    if sd <= 0:
        raise ValueError("an empirical distribution needs samples that vary")
    z = np.sort((x - mean) / sd)
    return Empirical(sorted_z=tuple(z.tolist()), mean_ms=mean, sd_ms=sd, source=source)


SHAPES: dict[str, Shape] = {
    "uniform": Uniform(),
    "normal": Normal(),
    "pareto": Pareto(),
    "paretonormal": ParetoNormal(),
}


def latent_correlation(shape: Shape, rho: float) -> float:
    """AR(1) coefficient of the Gaussian latent that gives lag-1 Pearson
    autocorrelation `rho` to shape(Phi(z))."""
    if rho <= 0.0:
        return 0.0
    if rho >= 1.0:
        return 1.0
    if isinstance(shape, Normal):
        return rho
    if isinstance(shape, Uniform):
        return 2.0 * math.sin(math.pi * rho / 6.0)  # closed form for uniform marginals
    return _calibrate(shape.key(), shape, rho)


_CALIBRATED: dict[tuple[tuple[object, ...], float], float] = {}


def _calibrate(key: tuple[object, ...], shape: Shape, rho: float) -> float:
    cache_key = (key, rho)
    if cache_key in _CALIBRATED:
        return _CALIBRATED[cache_key]
    # Gauss-Hermite quadrature of E[g(Z1) g(Z2)] for corr(Z1, Z2) = r, then bisection
    # on r (the output correlation increases with r).
    nodes, weights = np.polynomial.hermite_e.hermegauss(80)
    weights = weights / weights.sum()

    def g(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return shape.quantile_array(np.clip(_ndtr(z), 1e-15, 1 - 1e-15))

    g1 = g(nodes)
    mean = float(weights @ g1)
    var = float(weights @ (g1 - mean) ** 2)

    def corr(r: float) -> float:
        z2 = r * nodes[:, None] + math.sqrt(1.0 - r * r) * nodes[None, :]
        g2 = g(z2)
        joint = float(weights @ ((g1[:, None] - mean) * (g2 - mean)) @ weights)
        return joint / var

    lo, hi = 0.0, 1.0 - 1e-9
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if corr(mid) < rho:
            lo = mid
        else:
            hi = mid
    result = 0.5 * (lo + hi)
    _CALIBRATED[cache_key] = result
    return result
