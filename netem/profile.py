"""Parse link profiles written in Linux netem's syntax (`tc qdisc ... netem ...`).

`parse_profile(text)` returns a frozen `Profile`; `str(profile)` (or
`profile.text`) renders it back in canonical netem syntax that parses to an equal
profile. Errors are `ProfileError`s naming the offending word. The full grammar,
units and every deliberate difference from netem are in `netem/SEMANTICS.md`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from functools import cache
from typing import Any

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal", "empirical")
DEFAULT_LIMIT_PACKETS = 1000  # netem's default queue length

# tc's get_time(): delay and jitter; a bare number is microseconds.
TIME_UNITS_MS = {
    "s": 1e3, "sec": 1e3, "secs": 1e3,
    "ms": 1.0, "msec": 1.0, "msecs": 1.0,
    "us": 1e-3, "usec": 1e-3, "usecs": 1e-3,
    "ns": 1e-6, "nsec": 1e-6, "nsecs": 1e-6,
}  # fmt: skip
# tc's rate suffixes (case-insensitive, as tc compares them with strcasecmp).
RATE_UNITS_BIT_S = {
    "bit": 1.0, "kibit": 1024.0, "kbit": 1e3, "mibit": 1024.0**2, "mbit": 1e6,
    "gibit": 1024.0**3, "gbit": 1e9, "tibit": 1024.0**4, "tbit": 1e12,
    "bps": 8.0, "kibps": 8 * 1024.0, "kbps": 8e3, "mibps": 8 * 1024.0**2, "mbps": 8e6,
    "gibps": 8 * 1024.0**3, "gbps": 8e9, "tibps": 8 * 1024.0**4, "tbps": 8e12,
}  # fmt: skip
_NUMBER = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)(.*)$", re.ASCII)  # ASCII digits only

# Bounds no real experiment reaches and the models below handle without overflow: a time of at most
# an hour, a rate between 1 bit/s and 1 Tbit/s, an integer (limit, gap, sizes) below 2**62, a seed
# below 2**63.
MAX_TIME_MS = 3_600_000.0
MIN_RATE_BIT_S = 1.0
MAX_RATE_BIT_S = 1e12

# Named link profiles fitted to measured traces: `preset NAME` is `delay MEAN SD
# distribution empirical netem/presets/NAME.txt` at the table's own mean and sd
# (netem/tools/fit_presets.py writes the tables; SEMANTICS.md, "Presets").
PRESETS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "presets")
PRESETS = ("moving-robot-wifi", "shipyard-6ghz")


def preset_path(name: str) -> str:
    """The quantile table shipped for preset `name`."""
    return os.path.join(PRESETS_DIR, f"{name}.txt")


@cache
def preset_scale_ms(name: str) -> tuple[float, float]:
    """(mean, sd) of preset `name`'s table, in ms: the `delay MEAN SD` that reproduces it."""
    from netem.distributions import empirical_from_samples
    from netem.traces import load_delay_series

    shape = empirical_from_samples(load_delay_series(preset_path(name)).delay_ms)
    return shape.mean_ms, shape.sd_ms


class ProfileError(ValueError):
    """A profile that does not parse; `token` is the offending word."""

    def __init__(self, token: str, message: str) -> None:
        super().__init__(f"{message} (at {token!r})")
        self.token = token
        self.message = message


class ProfileFileError(ProfileError):
    """A file the profile names (`token`) that cannot be used: missing, unreadable, not a
    bounded regular file, or not a delay series. The message says which (the control API
    shows less: `netem.control`)."""


@dataclass(frozen=True)
class GilbertElliott:
    """netem's `loss gemodel p r 1-h 1-k`, in percent: p good->bad, r bad->good,
    1-h loss probability in the bad state, 1-k loss probability in the good state."""

    p_pct: float
    r_pct: float
    one_minus_h_pct: float = 100.0
    one_minus_k_pct: float = 0.0


@dataclass(frozen=True)
class FourState:
    """netem's `loss state p13 p31 p32 p23 p14`, in percent. States: 1 good
    reception, 2 good reception within a burst, 3 burst losses, 4 isolated losses."""

    p13_pct: float
    p31_pct: float
    p32_pct: float = 0.0
    p23_pct: float = 100.0
    p14_pct: float = 0.0


@dataclass(frozen=True)
class Rate:
    """netem's `rate RATE [PACKETOVERHEAD [CELLSIZE [CELLOVERHEAD]]]`."""

    rate_bit_s: float
    packet_overhead_bytes: int = 0
    cell_size_bytes: int = 0
    cell_overhead_bytes: int = 0

    def packet_time_ns(self, size_bytes: int) -> int:
        """How long a packet of `size_bytes` occupies the link (ns), overheads and cells included."""
        length = size_bytes + self.packet_overhead_bytes
        if self.cell_size_bytes:
            cells = -(-length // self.cell_size_bytes)  # a partial cell takes a whole one
            length = cells * (self.cell_size_bytes + self.cell_overhead_bytes)
        return max(0, int(length * 8e9 / self.rate_bit_s))


@dataclass(frozen=True)
class Slot:
    """netem's `slot MIN [MAX] [packets N] [bytes N]` or
    `slot distribution D DELAY JITTER [packets N] [bytes N]`; 0 = unlimited."""

    min_delay_ms: float = 0.0
    max_delay_ms: float = 0.0
    distribution: str | None = None
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    max_packets: int = 0
    max_bytes: int = 0


@dataclass(frozen=True)
class Trace:
    """`trace FILE [scale X] [offset TIME] [interval TIME]`: replay a delay series
    by time; delay = series(t) * scale + offset, clipped at 0."""

    path: str
    scale: float = 1.0
    offset_ms: float = 0.0
    interval_ms: float | None = None


@dataclass(frozen=True)
class Service:
    """`service exp MEAN | const MEAN | trace FILE [scale X]`: one FIFO server."""

    kind: str  # "exp", "const" or "trace"
    mean_ms: float = 0.0
    path: str | None = None
    scale: float = 1.0


@dataclass(frozen=True)
class Profile:
    """A parsed netem profile: every option of SEMANTICS.md's grammar, in ms, percent and bytes."""

    limit_packets: int = DEFAULT_LIMIT_PACKETS
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    delay_correlation_pct: float = 0.0
    distribution: str = "uniform"  # netem's default when jitter is given
    distribution_path: str | None = None  # for "empirical"
    loss_pct: float = 0.0  # `loss random`
    loss_correlation_pct: float = 0.0
    loss_gemodel: GilbertElliott | None = None
    loss_state: FourState | None = None
    ecn: bool = False  # accepted; a no-op for UDP (losses still drop)
    corrupt_pct: float = 0.0
    corrupt_correlation_pct: float = 0.0
    duplicate_pct: float = 0.0
    duplicate_correlation_pct: float = 0.0
    reorder_pct: float = 0.0
    reorder_correlation_pct: float = 0.0
    reorder_gap: int = 0  # netem: 1 when reorder is given without gap
    rate: Rate | None = None
    slot: Slot | None = None
    trace: Trace | None = None
    service: Service | None = None
    order: str = "any"  # "any": netem's default, jitter may reorder; "fifo": arrival order kept
    seed: int | None = None
    preset: str | None = None  # `preset NAME`: delay and distribution are the preset's

    @property
    def text(self) -> str:
        """The profile in canonical netem syntax (parses back to an equal profile)."""
        return render_profile(self)

    def __str__(self) -> str:
        return render_profile(self)


# ---------------------------------------------------------------- value parsers


def _split_number(token: str) -> tuple[float, str] | None:
    m = _NUMBER.match(token)
    if not m:
        return None
    return float(m.group(1)), m.group(2)


def parse_time_ms(token: str, bare_unit_ms: float = 1e-3, signed: bool = False) -> float:
    """A tc time in ms. A bare number is microseconds (tc's get_time), or
    nanoseconds for `slot` (tc's get_time64): pass bare_unit_ms."""
    parts = _split_number(token)
    if parts is None:
        raise ProfileError(token, "expected a time such as 20ms")
    number, unit = parts
    if unit:
        scale = TIME_UNITS_MS.get(unit.lower())
        if scale is None:
            raise ProfileError(token, "unknown time unit (use s, ms, us or ns)")
    else:
        scale = bare_unit_ms
    value = number * scale
    if value < 0 and not signed:
        raise ProfileError(token, "a time cannot be negative")
    if not abs(value) <= MAX_TIME_MS:  # also NaN
        raise ProfileError(token, "a time must be at most 1 hour (3600s)")
    return value


def parse_percent(token: str) -> float:
    """A percentage; tc also reads a bare number as percent."""
    parts = _split_number(token)
    if parts is None or parts[1] not in ("", "%"):
        raise ProfileError(token, "expected a percentage such as 1%")
    value = parts[0]
    if not 0.0 <= value <= 100.0:
        raise ProfileError(token, "a percentage must be between 0% and 100%")
    return value


def parse_rate_bit_s(token: str) -> float:
    """A tc rate in bit/s; a bare number is bit/s, as in tc."""
    parts = _split_number(token)
    if parts is None:
        raise ProfileError(token, "expected a rate such as 2mbit")
    number, unit = parts
    scale = RATE_UNITS_BIT_S.get(unit.lower()) if unit else 1.0  # bare: bit/s, as tc
    if scale is None:
        raise ProfileError(token, "unknown rate unit (bit, kbit, mbit, gbit, bps, kbps, ...)")
    value = number * scale
    if value <= 0:
        raise ProfileError(token, "a rate must be positive")
    if not MIN_RATE_BIT_S <= value <= MAX_RATE_BIT_S:
        raise ProfileError(token, "a rate must be between 1bit and 1tbit")
    return value


def _parse_int(token: str, what: str, signed: bool = False, bits: int = 62) -> int:
    """A decimal integer of ASCII digits, |value| < 2**bits (2**62 unless the field is wider)."""
    if not re.fullmatch(r"[+-]?\d+" if signed else r"\+?\d+", token, re.ASCII):
        raise ProfileError(token, f"{what} takes {'an' if signed else 'a non-negative'} integer")
    value = int(token)
    if abs(value) >= 1 << bits:
        raise ProfileError(token, f"{what} must be below 2**{bits}")
    return value


def _parse_float(token: str, what: str) -> float:
    parts = _split_number(token)
    if parts is None or parts[1]:
        raise ProfileError(token, f"{what} takes a number")
    if not abs(parts[0]) <= 1e12:  # also inf and NaN
        raise ProfileError(token, f"{what} takes a finite number of at most 1e12")
    return parts[0]


def _is_number(token: str | None) -> bool:
    # tc's NEXT_IS_NUMBER: optional arguments start with a digit
    return token is not None and token[:1].isdigit()


def _is_signed_number(token: str | None) -> bool:
    return token is not None and (token[:1].isdigit() or token[:1] == "-")


# ---------------------------------------------------------------- the parser


class _Words:
    def __init__(self, words: list[str]) -> None:
        self.words = words
        self.i = 0

    def peek(self) -> str | None:
        return self.words[self.i] if self.i < len(self.words) else None

    def take(self) -> str:
        word = self.words[self.i]
        self.i += 1
        return word

    def value(self, keyword: str) -> str:
        if self.i >= len(self.words):
            raise ProfileError(keyword, f"{keyword} needs a value")
        return self.take()

    def optional(self, test: Callable[[str | None], bool] = _is_number) -> str | None:
        return self.take() if test(self.peek()) else None


def _resolve(path: str, base_dir: str | None) -> str:
    if base_dir is not None and not os.path.isabs(path):
        return os.path.normpath(os.path.join(base_dir, path))
    return path


def _check_file(
    token: str, path: str, interval_ms: float | None = None, scale: float = 1.0, offset_ms: float = 0.0
) -> None:
    """The file at `path` is a delay series, whose delays scaled and offset stay within MAX_TIME_MS."""
    from netem.traces import TraceError, load_delay_series

    try:
        series = load_delay_series(path, interval_ms)
    except TraceError as err:
        raise ProfileFileError(token, str(err)) from None
    if (
        series.delay_ms.size
        and not abs(float(abs(series.delay_ms).max()) * scale) + abs(offset_ms) <= MAX_TIME_MS
    ):
        raise ProfileError(token, "its delays, scaled and offset, go beyond 1 hour (3600s)")


def parse_profile(text: str, base_dir: str | None = None) -> Profile:
    """Parse netem syntax. Relative file names (trace, service trace, empirical)
    are resolved against base_dir when given, else against the working directory."""
    w = _Words(text.split())
    f: dict[str, Any] = {}  # Profile's keyword arguments
    seen: dict[str, str] = {}
    first_token: dict[str, str] = {}

    def once(key: str, token: str) -> None:
        if key in seen:
            if seen[key].lower() == "preset":
                raise ProfileError(token, f"preset sets the delay and distribution; {key} given too")
            raise ProfileError(token, f"{key} given twice")
        seen[key] = token
        first_token[key] = token

    while w.peek() is not None:
        word = w.take()
        kw = word.lower()
        if kw == "limit":
            once("limit", word)
            f["limit_packets"] = _parse_int(w.value(word), "limit")
        elif kw in ("delay", "latency"):
            once("delay", word)
            f["delay_ms"] = parse_time_ms(w.value(word))
            jitter = w.optional()
            if jitter is not None:
                f["jitter_ms"] = parse_time_ms(jitter)
                corr = w.optional()
                if corr is not None:
                    f["delay_correlation_pct"] = parse_percent(corr)
        elif kw == "distribution":
            once("distribution", word)
            name = w.value(word)
            if name.lower() not in DISTRIBUTIONS:
                raise ProfileError(name, "unknown distribution (" + "|".join(DISTRIBUTIONS) + ")")
            f["distribution"] = name.lower()
            if f["distribution"] == "empirical":
                path_token = w.value(name)
                path = _resolve(path_token, base_dir)
                _check_file(path_token, path)
                f["distribution_path"] = path
        elif kw in ("loss", "drop"):
            once("loss", word)
            _parse_loss(w, word, f)
        elif kw == "ecn":
            once("ecn", word)
            f["ecn"] = True
        elif kw == "corrupt":
            once("corrupt", word)
            f["corrupt_pct"] = parse_percent(w.value(word))
            corr = w.optional()
            if corr is not None:
                f["corrupt_correlation_pct"] = parse_percent(corr)
        elif kw == "duplicate":
            once("duplicate", word)
            f["duplicate_pct"] = parse_percent(w.value(word))
            corr = w.optional()
            if corr is not None:
                f["duplicate_correlation_pct"] = parse_percent(corr)
        elif kw == "reorder":
            once("reorder", word)
            f["reorder_pct"] = parse_percent(w.value(word))
            corr = w.optional()
            if corr is not None:
                f["reorder_correlation_pct"] = parse_percent(corr)
        elif kw == "gap":
            once("gap", word)
            gap_token = w.value(word)
            f["reorder_gap"] = _parse_int(gap_token, "gap")
            if f["reorder_gap"] == 0:
                raise ProfileError(gap_token, "gap must be at least 1")
        elif kw == "rate":
            once("rate", word)
            f["rate"] = _parse_rate(w, word)
        elif kw == "slot":
            once("slot", word)
            f["slot"] = _parse_slot(w, word)
        elif kw == "trace":
            once("trace", word)
            f["trace"] = _parse_trace(w, word, base_dir)
        elif kw == "service":
            once("service", word)
            f["service"] = _parse_service(w, word, base_dir)
        elif kw == "order":
            once("order", word)
            token = w.value(word)
            if token.lower() not in ("fifo", "any"):
                raise ProfileError(token, "order takes fifo or any")
            f["order"] = token.lower()
        elif kw == "seed":
            once("seed", word)
            f["seed"] = _parse_int(w.value(word), "seed", bits=63)  # as `proxy --seed`: any int64 ≥ 0
        elif kw == "preset":
            once("preset", word)
            name_token = w.value(word)
            name = name_token.lower()
            if name not in PRESETS:
                raise ProfileError(name_token, "unknown preset (" + "|".join(PRESETS) + ")")
            for key in ("delay", "distribution"):
                if key in seen:
                    raise ProfileError(seen[key], f"preset sets the delay and distribution; {key} given too")
                once(key, word)
            mean_ms, sd_ms = preset_scale_ms(name)
            f.update(
                preset=name,
                delay_ms=mean_ms,
                jitter_ms=sd_ms,
                distribution="empirical",
                distribution_path=preset_path(name),
            )
        else:
            raise ProfileError(word, "unknown netem keyword")

    # Cross-checks, as tc makes them (and ours for the extensions).
    if "distribution" in f and not (f.get("delay_ms", 0) > 0 and f.get("jitter_ms", 0) > 0):
        raise ProfileError(first_token["distribution"], "distribution needs delay and jitter")
    if f.get("reorder_pct") == 0.0:
        # a reorder probability of 0 never reorders: normalise it away (gap included)
        for key in ("reorder_pct", "reorder_correlation_pct", "reorder_gap"):
            f.pop(key, None)
        seen.pop("gap", None)
    if "reorder_pct" in f:
        if not (f.get("delay_ms", 0) > 0 or "trace" in f):
            raise ProfileError(first_token["reorder"], "reorder needs some delay")
        if f.get("order") == "fifo":
            raise ProfileError(first_token["reorder"], "reorder contradicts order fifo")
        f.setdefault("reorder_gap", 1)
    elif "reorder_gap" in f:
        raise ProfileError(first_token["gap"], "gap needs a reorder probability")
    if f.get("ecn") and not (f.get("loss_pct", 0) > 0 or "loss_gemodel" in f or "loss_state" in f):
        raise ProfileError(first_token["ecn"], "ecn needs a loss model")
    if "trace" in f and "delay" in seen:
        raise ProfileError(first_token["trace"], "trace replaces delay; use trace ... offset")
    return Profile(**f)


def _parse_loss(w: _Words, word: str, f: dict[str, Any]) -> None:
    token = w.value(word)
    kind = token.lower()
    if _is_number(token) or kind == "random":
        pct_token = token if _is_number(token) else w.value(token)
        f["loss_pct"] = parse_percent(pct_token)
        corr = w.optional()
        if corr is not None:
            f["loss_correlation_pct"] = parse_percent(corr)
    elif kind == "state":
        p13 = parse_percent(w.value(token))
        args = [p13, 100.0 - p13, 0.0, 100.0, 0.0]  # tc's defaults: Bernoulli(p13)
        tokens = [token] * 5
        for k in range(1, 5):
            nxt = w.optional()
            if nxt is None:
                break
            args[k] = parse_percent(nxt)
            tokens[k] = nxt
        state = FourState(*args)
        if state.p13_pct + state.p14_pct > 100.0:
            raise ProfileError(tokens[4], "p13 + p14 exceeds 100%")
        if state.p31_pct + state.p32_pct > 100.0:
            raise ProfileError(tokens[2], "p31 + p32 exceeds 100%")
        f["loss_state"] = state
    elif kind == "gemodel":
        p = parse_percent(w.value(token))
        args = [p, 100.0 - p, 100.0, 0.0]  # tc's defaults: r = 1-p, 1-h = 1, 1-k = 0
        for k in range(1, 4):
            nxt = w.optional()
            if nxt is None:
                break
            args[k] = parse_percent(nxt)
        f["loss_gemodel"] = GilbertElliott(*args)
    else:
        raise ProfileError(token, "loss takes random PERCENT, state P13 ... or gemodel P ...")


def _parse_rate(w: _Words, word: str) -> Rate:
    rate_token = w.value(word)
    if "%" in rate_token:
        raise ProfileError(rate_token, "a rate in percent of the link speed has no meaning here")
    rate = parse_rate_bit_s(rate_token)
    overhead = w.optional(_is_signed_number)
    cell = w.optional() if overhead is not None else None
    cell_overhead = w.optional(_is_signed_number) if cell is not None else None
    return Rate(
        rate_bit_s=rate,
        packet_overhead_bytes=_parse_int(overhead, "packet overhead", True) if overhead else 0,
        cell_size_bytes=_parse_int(cell, "cell size") if cell else 0,
        cell_overhead_bytes=(_parse_int(cell_overhead, "cell overhead", True) if cell_overhead else 0),
    )


def _parse_slot(w: _Words, word: str) -> Slot:
    ns = 1e-6  # tc's get_time64: a bare number is nanoseconds
    if _is_number(w.peek()):
        lo = parse_time_ms(w.take(), ns)
        hi_token = w.optional()
        hi = lo
        if hi_token is not None:
            hi = parse_time_ms(hi_token, ns)
            if hi < lo:
                raise ProfileError(hi_token, "slot MAX_DELAY is below MIN_DELAY")
        slot = Slot(min_delay_ms=lo, max_delay_ms=hi)
    else:
        token = w.value(word)
        if token.lower() != "distribution":
            raise ProfileError(token, "slot takes MIN_DELAY [MAX_DELAY] or distribution ...")
        name = w.value(token)
        if name.lower() not in DISTRIBUTIONS[:4]:
            raise ProfileError(name, "slot distribution is uniform|normal|pareto|paretonormal")
        delay = parse_time_ms(w.value(name), ns)
        jitter_token = w.value("slot distribution")
        jitter = parse_time_ms(jitter_token, ns)
        if jitter <= 0:
            raise ProfileError(jitter_token, "slot jitter must be positive")
        slot = Slot(distribution=name.lower(), delay_ms=delay, jitter_ms=jitter)
    if (w.peek() or "").lower() == "packets":
        key = w.take()
        slot = replace(slot, max_packets=_parse_int(w.value(key), "packets"))
    if (w.peek() or "").lower() == "bytes":
        key = w.take()
        slot = replace(slot, max_bytes=_parse_int(w.value(key), "bytes"))
    return slot


def _parse_trace(w: _Words, word: str, base_dir: str | None) -> Trace:
    path_token = w.value(word)
    trace = Trace(path=_resolve(path_token, base_dir))
    while (w.peek() or "").lower() in ("scale", "offset", "interval"):
        key = w.take()
        value = w.value(key)
        if key.lower() == "scale":
            scale = _parse_float(value, "scale")
            if scale <= 0:
                raise ProfileError(value, "scale must be positive")
            trace = replace(trace, scale=scale)
        elif key.lower() == "offset":
            trace = replace(trace, offset_ms=parse_time_ms(value, signed=True))
        else:
            interval = parse_time_ms(value)
            if interval <= 0:
                raise ProfileError(value, "interval must be positive")
            trace = replace(trace, interval_ms=interval)
    _check_file(path_token, trace.path, trace.interval_ms, trace.scale, trace.offset_ms)
    return trace


def _parse_service(w: _Words, word: str, base_dir: str | None) -> Service:
    kind_token = w.value(word)
    kind = kind_token.lower()
    if kind in ("exp", "const"):
        mean_token = w.value(kind_token)
        mean = parse_time_ms(mean_token)
        if mean <= 0:
            raise ProfileError(mean_token, "service time must be positive")
        return Service(kind=kind, mean_ms=mean)
    if kind == "trace":
        path_token = w.value(kind_token)
        path = _resolve(path_token, base_dir)
        service = Service(kind="trace", path=path)
        if (w.peek() or "").lower() == "scale":
            key = w.take()
            value = w.value(key)
            scale = _parse_float(value, "scale")
            if scale <= 0:
                raise ProfileError(value, "scale must be positive")
            service = replace(service, scale=scale)
        _check_file(path_token, path, scale=service.scale)
        return service
    raise ProfileError(kind_token, "service takes exp MEAN, const MEAN or trace FILE")


# ---------------------------------------------------------------- rendering


def _num(x: float) -> str:
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _ms(x: float) -> str:
    return _num(x) + "ms"


def _rate(bit_s: float) -> str:
    # the largest SI unit that renders exactly, so the text parses back to the same value
    for unit, scale in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        text = _num(bit_s / scale)
        if bit_s >= scale and float(text) * scale == bit_s:
            return text + unit
    return _num(bit_s) + "bit"


def _pct(x: float) -> str:
    return _num(x) + "%"


def render_profile(p: Profile) -> str:
    """The profile in canonical netem syntax: defaults left out, units chosen to read back exactly."""
    out: list[str] = []
    if p.limit_packets != DEFAULT_LIMIT_PACKETS:
        out += ["limit", str(p.limit_packets)]
    if p.preset is not None:
        out += ["preset", p.preset]  # its delay and distribution, by name (portable across installs)
    elif p.delay_ms or p.jitter_ms or p.delay_correlation_pct:
        out += ["delay", _ms(p.delay_ms)]
        if p.jitter_ms or p.delay_correlation_pct:
            out.append(_ms(p.jitter_ms))
            if p.delay_correlation_pct:
                out.append(_pct(p.delay_correlation_pct))
    if p.distribution != "uniform" and p.preset is None:
        out += ["distribution", p.distribution]
        if p.distribution_path is not None:
            out.append(p.distribution_path)
    if p.trace is not None:
        t = p.trace
        out += ["trace", t.path]
        if t.scale != 1.0:
            out += ["scale", _num(t.scale)]
        if t.offset_ms:
            out += ["offset", _ms(t.offset_ms)]
        if t.interval_ms is not None:
            out += ["interval", _ms(t.interval_ms)]
    if p.loss_gemodel is not None:
        g = p.loss_gemodel
        out += ["loss", "gemodel"] + [
            _pct(v) for v in (g.p_pct, g.r_pct, g.one_minus_h_pct, g.one_minus_k_pct)
        ]
    elif p.loss_state is not None:
        s = p.loss_state
        out += ["loss", "state"] + [_pct(v) for v in (s.p13_pct, s.p31_pct, s.p32_pct, s.p23_pct, s.p14_pct)]
    elif p.loss_pct or p.loss_correlation_pct:
        out += ["loss", "random", _pct(p.loss_pct)]
        if p.loss_correlation_pct:
            out.append(_pct(p.loss_correlation_pct))
    if p.ecn:
        out.append("ecn")
    for name, pct, corr in (
        ("corrupt", p.corrupt_pct, p.corrupt_correlation_pct),
        ("duplicate", p.duplicate_pct, p.duplicate_correlation_pct),
    ):
        if pct or corr:
            out += [name, _pct(pct)] + ([_pct(corr)] if corr else [])
    if p.reorder_pct:
        out += ["reorder", _pct(p.reorder_pct)]
        if p.reorder_correlation_pct:
            out.append(_pct(p.reorder_correlation_pct))
        if p.reorder_gap not in (0, 1):
            out += ["gap", str(p.reorder_gap)]
    elif p.reorder_gap:
        out += ["gap", str(p.reorder_gap)]
    if p.rate is not None:
        r = p.rate
        out += ["rate", _rate(r.rate_bit_s)]
        if r.packet_overhead_bytes or r.cell_size_bytes or r.cell_overhead_bytes:
            out += [str(r.packet_overhead_bytes), str(r.cell_size_bytes)]
            if r.cell_overhead_bytes:
                out.append(str(r.cell_overhead_bytes))
    if p.slot is not None:
        slot = p.slot
        if slot.distribution is None:
            out += ["slot", _ms(slot.min_delay_ms), _ms(slot.max_delay_ms)]
        else:
            out += ["slot", "distribution", slot.distribution, _ms(slot.delay_ms), _ms(slot.jitter_ms)]
        if slot.max_packets:
            out += ["packets", str(slot.max_packets)]
        if slot.max_bytes:
            out += ["bytes", str(slot.max_bytes)]
    if p.service is not None:
        sv = p.service
        if sv.kind == "trace":
            out += ["service", "trace", str(sv.path)]
            if sv.scale != 1.0:
                out += ["scale", _num(sv.scale)]
        else:
            out += ["service", sv.kind, _ms(sv.mean_ms)]
    if p.order != "any":
        out += ["order", p.order]
    if p.seed is not None:
        out += ["seed", str(p.seed)]
    return " ".join(out)


PROFILE_FIELDS = tuple(f.name for f in fields(Profile))

_DEFAULTS = {f.name: f.default for f in fields(Profile)}

# What `propagation` keeps and what it leaves out (netem/SEMANTICS.md, "The reverse of a link").
QUEUE_FIELDS = ("limit_packets", "rate", "service", "slot")
PROPAGATION_DROPS = (*QUEUE_FIELDS, "seed")


def propagation(profile: Profile, *, keep_service: bool = False) -> Profile:
    """The propagation part of a profile: what every packet meets on the path, whatever the
    load, without the queue that makes it wait behind other packets.

    Kept: delay, jitter, distribution, delay correlation, `trace`, loss (with `ecn`),
    duplicate, corrupt, reorder (with `gap`) and `order`. Left out: the queue (`rate`,
    `service`, `limit`, `slot`) and `seed`, so a direction built from it draws from its
    own stream instead of repeating the other direction's draws. `keep_service` keeps
    the `service` law too: a shared medium's server, which both directions occupy.
    """
    dropped: dict[str, Any] = {name: _DEFAULTS[name] for name in PROPAGATION_DROPS}
    if keep_service:
        del dropped["service"]
    return replace(profile, **dropped)
