"""Run configuration: defaults, a TOML file, `--set KEY=VALUE` overrides, validation.

Every key is declared once in SCHEMA with its default, what it accepts and a
line of help. Bad input raises ConfigError naming the dotted key and what was
expected; the CLI prints that one line and exits with status 2.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from netem import ProfileError, parse_profile
from netem.profile import propagation, render_profile
from netem.traces import InputFileError, one_line, read_bounded_text
from wiremote.model.slip import MAX_BINS
from wiremote.nodes.cuts import ACT_AT
from wiremote.nodes.node import MAX_OBSERVATION_AGE_MS, PLAN_DELAY_SAMPLES
from wiremote.topology import FORWARD_LINKS, FORWARD_OF, REVERSE_OF

__all__ = [
    "DAY_S",
    "MAX_INTERVAL_S",
    "MAX_LENGTH_MM",
    "MAX_LINK_BYTES",
    "MAX_LINK_LIMIT",
    "MAX_LINK_SCALE",
    "MAX_LINK_TIME_MS",
    "MAX_PERIOD_MS",
    "MAX_SPEED_MM_S",
    "MIN_LINK_RATE_BIT_S",
    "SCHEMA",
    "Config",
    "ConfigError",
    "Key",
    "default_toml",
    "flatten",
    "parse_override",
    "resolve_values",
    "unflatten",
]


class ConfigError(ValueError):
    """A configuration value the run cannot use; `key` is the dotted key (or the file) at fault."""

    def __init__(self, key: str, message: str):
        super().__init__(one_line(f"{key}: {message}"))  # a key or file name may hold a newline
        self.key = key


@dataclass(frozen=True)
class Key:
    default: Any
    check: Callable[[Any], Any]  # returns the normalised value or raises ValueError("expected ...")
    help: str


def _bound_text(x: float) -> str:
    """A bound as written in a config: 86400, 0.1, -1e+06 (integers in full)."""
    return str(int(x)) if math.isfinite(x) and float(x).is_integer() and abs(x) < 1e19 else f"{x:g}"


# Integers above this are out of every key's range; comparing them as floats would overflow.
_MAX_EXACT_INT = 2**64


def _shown_number(value: Any) -> str:
    """A value for an error message, one of hundreds of digits named by its size instead."""
    if isinstance(value, int) and abs(value) > _MAX_EXACT_INT:
        return f"{'a negative' if value < 0 else 'an'} integer of {value.bit_length()} bits"
    return repr(value)


def number(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False, integer: bool = False):
    """A checker of a finite number in [low, high] (`(low, high]` with low_open), optionally an integer.

    The checker's `range` attribute is that interval as text, for the key's help.
    """
    if high == math.inf:
        bound = f"{'>' if low_open else '>='} {_bound_text(low)}"
    else:
        bound = f"in {'(' if low_open else '['}{_bound_text(low)}, {_bound_text(high)}]"

    def check(value):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"expected {'an integer' if integer else 'a number'}, got {value!r}")
        shown = _shown_number(value)
        if isinstance(value, int) and abs(value) > _MAX_EXACT_INT:
            # beyond float's range (OverflowError) and any bound a key has: out of range, said so
            raise ValueError(f"expected {'an integer' if integer else 'a number'} {bound}, got {shown}")
        if integer and not float(value).is_integer():
            raise ValueError(f"expected an integer, got {shown}")
        if not math.isfinite(value) or value < low or value > high or (low_open and value == low):
            raise ValueError(f"expected {'an integer' if integer else 'a number'} {bound}, got {shown}")
        if value != 0 and abs(value) < sys.float_info.min:  # a subnormal: its inverse overflows
            raise ValueError(f"expected {'an integer' if integer else 'a number'} {bound}, got {shown}")
        return int(value) if integer else float(value)

    check.range = bound  # type: ignore[attr-defined]
    schema: dict[str, Any] = {"type": "integer" if integer else "number"}
    if low != -math.inf:
        schema["exclusiveMinimum" if low_open else "minimum"] = low
    if high != math.inf:
        schema["maximum"] = high
    check.json = schema  # type: ignore[attr-defined]
    return check


def choice(*options):
    def check(value):
        if value not in options:
            raise ValueError(f"expected one of {', '.join(map(str, options))}, got {value!r}")
        return value

    check.json = {"enum": list(options)}  # type: ignore[attr-defined]
    return check


def text(value):
    if not isinstance(value, str):
        raise ValueError(f"expected a string, got {value!r}")
    return value


def boolean(value):
    if not isinstance(value, bool):
        raise ValueError(f"expected true or false, got {value!r}")
    return value


def numbers(
    length: int | None = None, item: Callable[[Any], Any] | None = None, max_length: int | None = None
):
    item = item or number()

    def check(value):
        if not isinstance(value, list):
            raise ValueError(f"expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise ValueError(f"expected {length} numbers, got {len(value)}")
        if max_length is not None and len(value) > max_length:
            raise ValueError(f"expected at most {max_length} numbers, got {len(value)}")
        return [item(v) for v in value]

    schema: dict[str, Any] = {"type": "array", "items": getattr(item, "json", {})}
    if length is not None:
        schema["minItems"] = schema["maxItems"] = length
    if max_length is not None:
        schema["maxItems"] = max_length
    check.json = schema  # type: ignore[attr-defined]
    return check


def architecture(value):
    if value in ("controller", "robot"):
        return value
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 5:
        return value
    raise ValueError(f"expected 'controller', 'robot' or a cut index 0..5, got {value!r}")


# Bounds of a link profile's numbers beyond netem's own (times within an hour, rates of
# 1 bit/s and up, integers below 2**62): with those alone a full queue can still take
# longer than int64 nanoseconds to drain. Here a full queue (MAX_LINK_LIMIT packets of
# 64 kB at MIN_LINK_RATE_BIT_S) drains in ~5e17 ns; times are checked once more, cheaply.
MAX_LINK_TIME_MS = 3_600_000.0  # an hour: delay, jitter, slot, service and trace offsets
MIN_LINK_RATE_BIT_S = 1000.0
MAX_LINK_LIMIT = 1_000_000  # packets
MAX_LINK_BYTES = 65_535  # packet and cell sizes and overheads, slot budgets
MAX_LINK_SCALE = 1000.0  # trace scale


def _profile_bounds(item, where: str = "") -> None:
    """Raise ValueError for a number of a parsed profile outside the bounds above."""
    for f in dataclasses.fields(item):
        value = getattr(item, f.name)
        name = f"{where}{f.name}"
        if dataclasses.is_dataclass(value):
            _profile_bounds(value, f"{name}.")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        elif f.name.endswith("_ms") and abs(value) > MAX_LINK_TIME_MS:
            raise ValueError(f"expected {name} within an hour ({MAX_LINK_TIME_MS:g} ms), got {value:g}")
        elif f.name == "rate_bit_s" and value < MIN_LINK_RATE_BIT_S:
            raise ValueError(f"expected a rate of at least {MIN_LINK_RATE_BIT_S:g} bit/s, got {value:g}")
        elif f.name == "limit_packets" and value > MAX_LINK_LIMIT:
            raise ValueError(f"expected a limit of at most {MAX_LINK_LIMIT} packets, got {value}")
        elif f.name.endswith("_bytes") and abs(value) > MAX_LINK_BYTES:
            raise ValueError(f"expected {name} of at most {MAX_LINK_BYTES} bytes, got {value}")
        elif f.name == "scale" and abs(value) > MAX_LINK_SCALE:
            raise ValueError(f"expected {name} of at most {MAX_LINK_SCALE:g}, got {value:g}")


def link_profile(value):
    if not isinstance(value, str):
        raise ValueError(f"expected a netem profile string, got {value!r}")
    try:
        profile = parse_profile(value)
    except ProfileError as e:
        raise ValueError(f"expected a netem profile: {e}") from None
    _profile_bounds(profile)
    return value


def optional_link_profile(value):
    return value if value == "" else link_profile(value)


def _space_class() -> str:
    """A regex class of what `str.split()` splits a profile at, the same in Python's `re` and in
    ECMA-262 (whose `\\s` differs: it has U+FEFF, not U+001C-U+001F or U+0085)."""
    spaces = [i for i in range(0x3001) if chr(i).isspace()]
    runs: list[list[int]] = []
    for i in spaces:
        if runs and runs[-1][1] == i - 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return "".join(f"\\u{a:04x}" if a == b else f"\\u{a:04x}-\\u{b:04x}" for a, b in runs)


SPACES = _space_class()


def _words(*words: str) -> str:
    """A regex of any of `words`, each matched case-insensitively as netem's parser lowers every
    word it compares (so the Kelvin sign too, whose lower case is k), without a flag, which JSON
    Schema's ECMA-262 patterns lack."""

    def letter(c: str) -> str:
        return f"[{c.lower()}{c.upper()}{chr(0x212A) if c.lower() == 'k' else ''}]"

    def one(word: str) -> str:
        assert all(c.isascii() and (c.isalnum() or c == "-") for c in word), word  # nothing to escape
        return "".join(letter(c) if c.isalpha() else c for c in word)

    return "(?:" + "|".join(one(w) for w in sorted(set(words), key=len, reverse=True)) + ")"


def _profile_pattern() -> str:
    """A regex of netem's profile grammar (netem/profile.py, netem/SEMANTICS.md): each keyword with
    the shape of its arguments (numbers of ASCII digits, their units, names). It refuses
    `delay banana` or `rate fast`, not what only the parser sees: a keyword given twice, ranges
    (percentages, times within an hour), the cross-checks (reorder needs delay, ...), files."""
    from netem.profile import DISTRIBUTIONS, PRESETS, RATE_UNITS_BIT_S, TIME_UNITS_MS

    # Netem's number regex, each text matched one way only: an ambiguous one (`[0-9]+[0-9]*`)
    # would make a text that fails late take time exponential in its clauses.
    exponent = "(?:[eE][+-]?[0-9]+)?"
    body = rf"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+){exponent}"
    number = r"\+?" + body  # a value the parser reads with its number regex
    signed = r"[+-]?" + body
    optional = rf"[0-9]+(?:\.[0-9]*)?{exponent}"  # an optional argument starts with a digit
    units = _words(*TIME_UNITS_MS)
    time_, optional_time, signed_time = (f"{n}{units}?" for n in (number, optional, signed))
    pct, optional_pct = f"{number}%?", f"{optional}%?"
    rate = f"{number}{_words(*RATE_UNITS_BIT_S)}?"
    integer, optional_int, optional_signed_int = r"\+?[0-9]+", "[0-9]+", "-?[0-9]+"
    path, sp = f"[^{SPACES}]+", f"[{SPACES}]+"
    shapes = _words(*DISTRIBUTIONS[:4])

    def kw(*words: str) -> str:
        return _words(*words) + sp

    def opt(*args: str) -> str:  # optional arguments in turn: each one only after the one before
        return "".join(f"(?:{sp}{a}" for a in args) + ")?" * len(args)

    clauses = [
        kw("limit") + integer,
        kw("delay", "latency") + time_ + opt(optional_time, optional_pct),
        kw("distribution") + f"(?:{shapes}|{kw('empirical')}{path})",
        kw("loss", "drop")
        + f"(?:{optional_pct}{opt(optional_pct)}"
        + f"|{kw('random')}{pct}{opt(optional_pct)}"
        + f"|{kw('state')}{pct}{opt(*[optional_pct] * 4)}"
        + f"|{kw('gemodel')}{pct}{opt(*[optional_pct] * 3)})",
        _words("ecn"),
        kw("corrupt", "duplicate", "reorder") + pct + opt(optional_pct),
        kw("gap") + integer,
        kw("rate") + rate + opt(optional_signed_int, optional_int, optional_signed_int),
        kw("slot")
        + f"(?:{optional_time}{opt(optional_time)}|{kw('distribution')}{shapes}{sp}{time_}{sp}{time_})"
        + f"(?:{sp}{kw('packets')}{integer})?(?:{sp}{kw('bytes')}{integer})?",
        kw("trace")
        + path
        + f"(?:{sp}(?:{kw('scale')}{signed}|{kw('offset')}{signed_time}|{kw('interval')}{time_}))*",
        kw("service") + f"(?:{kw('exp', 'const')}{time_}|{kw('trace')}{path}(?:{sp}{kw('scale')}{signed})?)",
        kw("order") + _words("fifo", "any"),
        kw("seed") + integer,
        kw("preset") + _words(*PRESETS),
    ]
    # Clauses one after another, each ended by a space or the end (the lookahead), once in the text.
    return f"^[{SPACES}]*(?:(?:" + "|".join(clauses) + f")(?=[{SPACES}]|$)[{SPACES}]*)*$"


PROFILE_PATTERN = _profile_pattern()

# Each checker's JSON Schema (`json_schema()`); a netem profile is a string of netem's grammar.
text.json = {"type": "string"}  # type: ignore[attr-defined]
boolean.json = {"type": "boolean"}  # type: ignore[attr-defined]
architecture.json = {  # type: ignore[attr-defined]
    "oneOf": [{"enum": ["controller", "robot"]}, {"type": "integer", "minimum": 0, "maximum": 5}]
}
link_profile.json = {"type": "string", "pattern": PROFILE_PATTERN}  # type: ignore[attr-defined]
optional_link_profile.json = link_profile.json  # type: ignore[attr-defined]  # "" matches too


# Physical bounds of the numeric keys. Beyond them a value is not an experiment but an
# overflow (1e308 mm paths sampled every millimetre, 1e300 s intervals converted to ns)
# or a hang (a slip redrawn every 1e-300 s).
DAY_S = 86400.0  # longest run: a day of simulated or real time
MAX_LENGTH_MM = 100_000.0  # 100 m: paths, lookahead and waypoints of a lab robot
MAX_SPEED_MM_S = 10_000.0  # 10 m/s: wheel speeds and slip errors
MAX_PERIOD_MS = 60_000.0  # a minute: the longest timer period, timeout or predicted delay
MAX_INTERVAL_S = 3600.0  # an hour: the longest slip or learner interval
INT64_MAX = (1 << 63) - 1
POINT = number(-MAX_LENGTH_MM, MAX_LENGTH_MM)


def points(value):
    if not isinstance(value, list) or not all(isinstance(p, list) and len(p) == 2 for p in value):
        raise ValueError("expected a list of [x_mm, y_mm] pairs")
    return [[POINT(a), POINT(b)] for a, b in value]


points.json = {  # type: ignore[attr-defined]
    "type": "array",
    "items": {"type": "array", "items": POINT.json, "minItems": 2, "maxItems": 2},
}


# A reverse link left empty: the forward profile's propagation, never its queue
# (netem/SEMANTICS.md, "The reverse of a link"); the medium key says whether both
# directions queue at one server.
REVERSE_HELP = (
    "reverse; empty: {forward}'s propagation (delay, jitter, distribution, trace, loss, duplicate, "
    "corrupt, reorder, order), never its queue (rate, service, limit, slot) or seed; a shared medium "
    "copies its service too"
)


def _reverse_help(forward: str) -> str:
    return REVERSE_HELP.format(forward=forward)


MEDIA = ("duplex", "shared")
MEDIUM_HELP = (
    "duplex: each direction of {forward} has its own server; shared: both directions queue at "
    "one server (half duplex, as Wi-Fi shares airtime), each direction needs a service"
)

# The source study's evaluation: W = 14 mm, α = 271 mm/s, 10 ms period, 133 ms
# camera→controller delay, its slip table, and a path that turns both ways.
SCHEMA: dict[str, Key] = {
    "seed": Key(1, number(0, INT64_MAX, integer=True), "seed of every random draw in the run"),
    "duration_s": Key(
        30.0, number(0, DAY_S, low_open=True), "length of the run (s), at most a day (86400 s)"
    ),
    "warmup_s": Key(3.0, number(0, DAY_S), "deviation is measured after this time (s), < duration_s"),
    "placement.architecture": Key(
        "controller",
        architecture,
        "controller | robot | cut index 0-5 (controller runs steps 1..k)",
    ),
    "trajectory.kind": Key(
        "figure8", choice("line", "circle", "figure8", "polyline", "csv"), "reference path"
    ),
    "trajectory.size_mm": Key(
        300.0,
        number(1, MAX_LENGTH_MM),
        "circle radius, figure-eight half-width, line length (mm)",
    ),
    "trajectory.waypoints_mm": Key(
        [], points, f"waypoints of a polyline, [x_mm, y_mm] pairs within ±{MAX_LENGTH_MM:g} mm"
    ),
    "trajectory.file": Key("", text, "CSV of x_mm,y_mm waypoints (kind = csv)"),
    "trajectory.closed": Key(False, boolean, "polyline/csv: close the loop"),
    "robot.wheel_base_mm": Key(14.0, number(0, 1000, low_open=True), "W, distance between the wheels (mm)"),
    "robot.alpha_mm_s": Key(
        271.0, number(0, MAX_SPEED_MM_S, low_open=True), "α, the control law's speed (mm/s)"
    ),
    "robot.tick_ms": Key(10.0, number(1, 1000), "integration and control period (ms)"),
    "robot.max_wheel_speed_mm_s": Key(
        600.0, number(0, MAX_SPEED_MM_S, low_open=True), "commanded wheel speed saturation (mm/s)"
    ),
    "robot.command_timeout_ms": Key(
        200.0, number(0, MAX_PERIOD_MS, low_open=True), "watchdog: stop without fresh input (ms)"
    ),
    "control.theta_threshold_deg": Key(
        45.0, number(0, 180, low_open=True), "rotate in place beyond this heading error (deg)"
    ),
    "control.lookahead_mm": Key(
        40.0, number(0, MAX_LENGTH_MM, low_open=True), "target distance ahead on the path (mm)"
    ),
    "control.max_observation_age_ms": Key(
        MAX_OBSERVATION_AGE_MS,
        number(0, MAX_PERIOD_MS),
        "sensing watchdog: stop commanding motion while the newest observation is older (ms, in the "
        "deciding node's clock; 0: off); default 250 = the camera link's 133 ms + 3.5 frames at 30 fps, "
        "raise it with the camera link's delay",
    ),
    "control.act_at": Key(
        "arrival",
        choice(*ACT_AT),
        "when the robot acts on a stage message at cuts 3-5: arrival (its first tick after it "
        "comes), or planned, a playout buffer (held until the time the controller planned it for, "
        "at once if late; the controller then plans for control.plan_delay_quantile of the link's "
        "delay, and cut 5 sends planned_wheel_command)",
    ),
    "control.plan_delay_quantile": Key(
        0.8,
        number(0, 1),
        "with control.act_at = planned: the quantile of the measured one-way delays of the stage "
        f"stream (the newest {PLAN_DELAY_SAMPLES}) that the controller plans for; the stages slower than it "
        "act on arrival. Higher suits sharp turns under moderate jitter, lower a smooth path or a "
        "heavy-tailed link (EXPERIMENTS.md, 'The playout buffer')",
    ),
    "camera.fps": Key(30.0, number(0.1, 1000), "camera frame rate (frames/s)"),
    "camera.position_noise_mm": Key(0.5, number(0, 1000), "sd of each measured coordinate (mm)"),
    "camera.heading_noise_deg": Key(0.3, number(0, 180), "sd of the measured heading (deg)"),
    "slip.interval_s": Key(
        1.0, number(0.001, MAX_INTERVAL_S), "the world redraws each wheel's slip this often (s)"
    ),
    "slip.edges_mm_s": Key(
        [400.0],
        # At most MAX_BINS bins: the stage message carries the table at cuts 2-4.
        numbers(item=number(0, MAX_SPEED_MM_S, low_open=True), max_length=MAX_BINS - 1),
        f"bin edges of |commanded speed| (mm/s), increasing; at most {MAX_BINS - 1}",
    ),
    "slip.world_mean_mm_s": Key(
        [-45.7, -146.0],
        numbers(item=number(-MAX_SPEED_MM_S, MAX_SPEED_MM_S)),
        "true slip per bin (mm/s; the table's 'target' column)",
    ),
    "slip.world_sd_mm_s": Key(
        [5.71, 33.6], numbers(item=number(0, MAX_SPEED_MM_S)), "sd of the true slip per bin (mm/s)"
    ),
    "slip.prior_mean_mm_s": Key(
        [-40.2, -123.0],
        numbers(item=number(-MAX_SPEED_MM_S, MAX_SPEED_MM_S)),
        "the model's prior per bin (mm/s; 'prediction' column)",
    ),
    "slip.prior_sd_mm_s": Key(
        [2.72, 19.3], numbers(item=number(0, MAX_SPEED_MM_S)), "sd of the prior per bin (mm/s)"
    ),
    "learner.interval_s": Key(1.0, number(0.001, MAX_INTERVAL_S), "observations per slip estimate (s)"),
    "learner.forgetting": Key(0.2, number(0, 1), "smallest weight of a new slip estimate"),
    "learner.prior_weight": Key(2.0, number(0, 1e6), "the prior counts as this many estimates"),
    "controller.delay_predictor": Key(
        "ewma", choice("ewma", "fixed"), "how the controller predicts link delay"
    ),
    "controller.predicted_delay_ms": Key(
        10.0, number(0, MAX_PERIOD_MS), "initial (ewma) or constant (fixed) prediction of the delay (ms)"
    ),
    "controller.delay_gain": Key(0.1, number(0, 1, low_open=True), "EWMA weight of a new delay sample"),
    "controller.applied_feedback": Key(
        True, boolean, "learn from the robot when each command acted (false: the study's literal arch. 1)"
    ),
    "sender.strategy": Key(
        "fixed",
        choice("fixed", "optimal", "acp", "poisson"),
        "send strategy of the wireless stream (stage messages); poisson: exponential gaps, a reference",
    ),
    "sender.period_ms": Key(
        10.0,
        number(0.1, 10000),
        "period of fixed, mean gap of poisson; starting period of optimal and acp (ms)",
    ),
    "sender.min_period_ms": Key(
        1.0, number(0.1, 1000), "optimal/acp: shortest period (ms), at most sender.max_period_ms"
    ),
    "sender.max_period_ms": Key(
        50.0, number(0.1, 1000), "optimal/acp: longest period (ms), at most half robot.command_timeout_ms"
    ),
    "sender.optimal.step_ratio": Key(1.1, number(1, 4, low_open=True), "ratio of neighbouring candidates"),
    "sender.optimal.precision": Key(
        0.03, number(0, 1, low_open=True), "probe until the delay CI half-width is this share of period+delay"
    ),
    "sender.optimal.max_probe_ms": Key(
        1500.0, number(1, MAX_PERIOD_MS), "longest probe of one candidate period (ms)"
    ),
    "sender.optimal.probe_fraction": Key(
        0.2, number(0, 1, low_open=True), "share of time spent probing in steady state"
    ),
    "sender.acp.step_backlog": Key(
        0.08, number(0, 100, low_open=True), "ACP's additive step κ (messages in flight per epoch)"
    ),
    "sender.acp.objective": Key(
        "peak", choice("age", "peak"), "ACP minimises period+delay (peak) or average age"
    ),
    "sender.acp.min_epoch_ms": Key(100.0, number(1, MAX_PERIOD_MS), "shortest ACP control epoch (ms)"),
    "status_sender.strategy": Key(
        "fixed",
        choice("fixed", "optimal", "acp"),
        "send strategy of the robot's status stream (tuned by sender.optimal.*, sender.acp.*)",
    ),
    "status_sender.period_ms": Key(
        0.0,
        number(0, 10000),
        "period of fixed (0: with every robot tick); starting period of optimal and acp (0: the tick)",
    ),
    "status_sender.min_period_ms": Key(
        1.0, number(0.1, 1000), "optimal/acp: shortest status period (ms), at most the longest"
    ),
    "status_sender.max_period_ms": Key(
        50.0,
        number(0.1, 1000),
        "optimal/acp: longest status period (ms), at most half robot.command_timeout_ms",
    ),
    "links.camera_controller": Key("delay 133ms", link_profile, "camera → controller (wired LAN)"),
    "links.controller_camera": Key("", optional_link_profile, _reverse_help("camera_controller")),
    "links.controller_robot": Key("delay 3ms 1ms order fifo", link_profile, "controller → robot (wireless)"),
    "links.robot_controller": Key("", optional_link_profile, _reverse_help("controller_robot")),
    **{
        f"links.{forward}_medium": Key("duplex", choice(*MEDIA), MEDIUM_HELP.format(forward=forward))
        for forward in FORWARD_LINKS
    },
    "sync.fast_interval_ms": Key(
        50.0, number(1, MAX_PERIOD_MS), "period of clock-sync exchanges while starting (ms)"
    ),
    "sync.interval_ms": Key(
        500.0, number(1, MAX_PERIOD_MS), "period of clock-sync exchanges after that (ms)"
    ),
}
for _node in ("camera", "controller", "robot"):
    SCHEMA[f"clocks.{_node}.offset_s"] = Key(
        0.0, number(-1e6, 1e6), f"{_node} clock offset from true time (s)"
    )
    SCHEMA[f"clocks.{_node}.drift_ppm"] = Key(0.0, number(-1000, 1000), f"{_node} clock drift (ppm)")


def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for name, value in tree.items():
        key = f"{prefix}{name}"
        if isinstance(value, dict) and not any(k == key for k in SCHEMA):
            flat.update(flatten(value, key + "."))
        else:
            flat[key] = value
    return flat


def unflatten(flat: dict[str, Any]) -> dict:
    tree: dict = {}
    for key, value in flat.items():
        node = tree
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


# A TOML literal begins so: a value written so that does not parse is a mistake, not a string.
_LITERAL_START = ('"', "'", "[", "{")


def parse_override(item: str) -> tuple[str, Any]:
    """KEY=VALUE: the value is read as one whole TOML literal (3, 2.5, true, [1, 2]), else as a
    string; a control character (a newline would start a second TOML line, silently dropped) or a
    quoted or bracketed value that does not parse is refused."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(_shown(item), "expected KEY=VALUE")
    bad = next((c for c in item if ord(c) < 0x20 and c != "\t" or ord(c) == 0x7F), None)
    if bad is not None:
        raise ConfigError(_shown(key), f"a control character ({bad!r}) in the value, expected one line")
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's digit limit
        if not isinstance(e, tomllib.TOMLDecodeError):
            raise ConfigError(key, f"an integer of over {sys.get_int_max_str_digits()} digits") from None
        if raw.strip().startswith(_LITERAL_START):
            raise ConfigError(key, f"expected a TOML value, got {raw.strip()!r} ({e})") from None
        return key, raw
    if set(parsed) != {"v"}:  # unreachable without a newline; kept as the guarantee
        raise ConfigError(key, f"expected one value, got {raw!r}")
    return key, parsed["v"]


def _shown(text: str, limit: int = 80) -> str:
    """`text` as one short line for an error message."""
    shown = repr(text)[1:-1]
    return shown if len(shown) <= limit else shown[:limit] + "…"


# The largest configuration file read (the full default one is under 6 kB).
MAX_CONFIG_BYTES = 1 << 20


def read_toml(file: str | Path, max_bytes: int = MAX_CONFIG_BYTES) -> dict:
    """The TOML table in `file`, read bounded and without blocking (a regular file only, never a
    FIFO or a device); raises ConfigError naming the file with one line."""
    try:
        text = read_bounded_text(str(file), max_bytes)
    except InputFileError as e:
        reason = str(e).removeprefix(f"cannot read {file}: ")
        raise ConfigError(str(file), f"cannot read: {reason}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(file), f"not valid TOML: {e}") from None
    except ValueError:  # an integer beyond Python's digit limit
        raise ConfigError(str(file), f"an integer of over {sys.get_int_max_str_digits()} digits") from None


class Config:
    """A validated configuration: `config["placement.architecture"]`."""

    def __init__(self, values: dict[str, Any]):
        self._values = values

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def as_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self._values)

    def as_tree(self) -> dict:
        return unflatten(self.as_dict())

    def link(self, name: str) -> str:
        return self._values[f"links.{name}"]


def resolve_values(
    file: str | Path | None = None,
    overrides: Iterable[str] = (),
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    base: dict | None = None,
) -> Config:
    """Defaults ← file ← overrides ← --seed/--duration, each key checked and the cross-key checks
    done; `wiremote.config.resolution.resolve` then builds the run to check what only building shows."""
    given: dict[str, Any] = {}
    if base:
        given.update(flatten(base))
    if file is not None:
        given.update(flatten(read_toml(file)))
    for item in overrides:
        key, value = parse_override(item)
        given[key] = value
    if seed is not None:
        given["seed"] = seed
    if duration_s is not None:
        given["duration_s"] = duration_s
    values = {}
    for key, value in given.items():
        spec = SCHEMA.get(key)
        if spec is None:
            raise ConfigError(key, "unknown key (see `wiremote sim --print-config`)")
        try:
            values[key] = spec.check(value)
        except ValueError as e:
            raise ConfigError(key, str(e)) from None
    # A reverse direction given alone also sets its forward, with its propagation only.
    for reverse, forward in FORWARD_OF.items():
        key_r, key_f = f"links.{reverse}", f"links.{forward}"
        if values.get(key_r) and key_f not in values:
            shared = values.get(f"links.{forward}_medium") == "shared"
            values[key_f] = _propagation_text(values[key_r], shared)
    resolved = {key: copy.deepcopy(spec.default) for key, spec in SCHEMA.items()}
    resolved.update(values)
    for reverse, forward in FORWARD_OF.items():
        if not resolved[f"links.{reverse}"]:
            shared = resolved[f"links.{forward}_medium"] == "shared"
            resolved[f"links.{reverse}"] = _propagation_text(resolved[f"links.{forward}"], shared)
    _check_consistency(resolved)
    return Config(resolved)


def _propagation_text(profile_text: str, shared: bool) -> str:
    """The profile a direction left empty takes from the other: its propagation, and its
    service when both share one medium (a checked profile: it parses)."""
    return render_profile(propagation(parse_profile(profile_text), keep_service=shared))


def _check_consistency(v: dict[str, Any]) -> None:
    for forward in FORWARD_LINKS:
        if v[f"links.{forward}_medium"] == "shared":
            for name in (forward, REVERSE_OF[forward]):
                if parse_profile(v[f"links.{name}"]).service is None:
                    raise ConfigError(
                        f"links.{forward}_medium",
                        f"expected a service on links.{name} for a shared medium (the server both "
                        "directions queue at), e.g. service exp 2ms",
                    )
    bins = len(v["slip.edges_mm_s"]) + 1
    for key in (
        "slip.world_mean_mm_s",
        "slip.world_sd_mm_s",
        "slip.prior_mean_mm_s",
        "slip.prior_sd_mm_s",
    ):
        if len(v[key]) != bins:
            raise ConfigError(key, f"expected {bins} numbers (one per bin of slip.edges_mm_s)")
    edges = v["slip.edges_mm_s"]
    if edges != sorted(edges) or any(e <= 0 for e in edges):
        raise ConfigError("slip.edges_mm_s", "expected positive, increasing edges")
    kind = v["trajectory.kind"]
    if kind == "polyline" and len(v["trajectory.waypoints_mm"]) < 2:
        raise ConfigError("trajectory.waypoints_mm", "expected at least two waypoints for a polyline")
    if kind == "csv" and not v["trajectory.file"]:
        raise ConfigError("trajectory.file", "expected a CSV file of waypoints for kind = csv")
    if v["warmup_s"] >= v["duration_s"]:
        raise ConfigError("warmup_s", f"expected less than duration_s ({v['duration_s']})")
    if v["sender.strategy"] not in ("fixed", "poisson"):  # the ones with a period range
        low, high = v["sender.min_period_ms"], v["sender.max_period_ms"]
        if low > high:
            raise ConfigError(
                "sender.min_period_ms",
                f"expected at most sender.max_period_ms ({high:g}) for strategy {v['sender.strategy']}",
            )
        watchdog_ms = v["robot.command_timeout_ms"]
        if high > watchdog_ms / 2:
            raise ConfigError(
                "sender.max_period_ms",
                f"expected at most half robot.command_timeout_ms ({watchdog_ms / 2:g}) for strategy "
                f"{v['sender.strategy']}, got {high:g}",
            )
    _check_status_sender(v)


def _check_status_sender(v: dict) -> None:
    """The status carries the robot's applied commands and the stage stream's echoes, and
    answers nothing else: its longest period (the fixed one, or optimal/acp's longest) is
    at most half robot.command_timeout_ms, so the controller hears from the robot at least
    twice per watchdog timeout, lost statuses aside."""
    strategy = v["status_sender.strategy"]
    half_ms = v["robot.command_timeout_ms"] / 2
    if v["status_sender.period_ms"] > half_ms:
        raise ConfigError(
            "status_sender.period_ms", f"expected at most half robot.command_timeout_ms ({half_ms:g})"
        )
    if strategy == "fixed":
        return
    low, high = v["status_sender.min_period_ms"], v["status_sender.max_period_ms"]
    if low > high:
        raise ConfigError(
            "status_sender.min_period_ms", f"expected at most status_sender.max_period_ms ({high:g})"
        )
    if high > half_ms:
        raise ConfigError(
            "status_sender.max_period_ms",
            f"expected at most half robot.command_timeout_ms ({half_ms:g}) for strategy {strategy}, "
            f"got {high:g}",
        )


def default_toml(config: Config | None = None) -> str:
    """The full configuration as TOML, with each key's help as a comment: the defaults, or the
    values of `config` as resolved (reverse links included)."""
    values = config.as_dict() if config is not None else {k: spec.default for k, spec in SCHEMA.items()}
    lines: list[str] = []
    table = None
    for key, spec in SCHEMA.items():
        *parents, leaf = key.split(".")
        section = ".".join(parents)
        if section != table:
            lines.append(f"\n[{section}]" if section else "")
            table = section
        bound = getattr(spec.check, "range", None)
        note = f"{spec.help}; {bound}" if bound else spec.help
        lines.append(f"{leaf} = {_toml_value(values[key])}  # {note}")
    return "\n".join(lines).lstrip() + "\n"


JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# What a JSON Schema cannot say, which only `wiremote` checks (`--print-config` or any run).
ONLY_WIREMOTE_CHECKS = (
    "a relation between two keys both given in the file (warmup_s < duration_s; for an "
    "optimal/acp stream, its min_period_ms <= max_period_ms <= robot.command_timeout_ms / 2; "
    "status_sender.period_ms <= robot.command_timeout_ms / 2; one slip value per bin of "
    "slip.edges_mm_s; this schema checks each of them against the other key's default when only "
    "one is given)",
    "slip.edges_mm_s increasing",
    "a link profile beyond its words' shapes: each keyword once, percentages within [0, 100], "
    "times within an hour, rates from 1000 bit/s, queue and byte bounds, netem's cross-checks "
    "(reorder needs a delay, distribution needs delay and jitter, ...), and that its files "
    "(trace, empirical, service trace) can be read",
    "that a shared medium's profiles hold a service (this schema looks for the word service)",
    "trajectory.file readable as a CSV of waypoints, and a build of the whole run (every "
    "node, path and link model)",
)


def _at(key: str, schema: dict) -> dict:
    """A document in which the dotted `key` is given and matches `schema`."""
    node = schema
    for name in reversed(key.split(".")):
        node = {"type": "object", "required": [name], "properties": {name: node}}
    return node


def _where(key: str, schema: dict) -> dict:
    """A document in which the dotted `key`, if given, matches `schema`."""
    node = schema
    for name in reversed(key.split(".")):
        node = {"properties": {name: node}}
    return node


def _absent(key: str) -> dict:
    return {"not": _at(key, {})}


def _if(condition: list[dict], then: dict) -> dict:
    return {"if": {"allOf": condition}, "then": then}


def _cross_key_rules() -> list[dict]:
    """The cross-key checks of `_check_consistency` that a JSON Schema can make: exactly where a
    key's value decides (a polyline's waypoints, a shared medium's service), and against the
    other key's default where only one of two related keys is given. Never stricter than wiremote."""
    d = {key: spec.default for key, spec in SCHEMA.items()}
    timeout = "robot.command_timeout_ms"
    rules = [
        _if([_at("trajectory.kind", {"const": "polyline"})], _at("trajectory.waypoints_mm", {"minItems": 2})),
        _if([_at("trajectory.kind", {"const": "csv"})], _at("trajectory.file", {"minLength": 1})),
        _if([_absent("duration_s")], _where("warmup_s", {"exclusiveMaximum": d["duration_s"]})),
        _if([_absent("warmup_s")], _where("duration_s", {"exclusiveMinimum": d["warmup_s"]})),
        _if([_absent(timeout)], _where("status_sender.period_ms", {"maximum": d[timeout] / 2})),
    ]
    for stream in ("sender", "status_sender"):
        adaptive = _at(f"{stream}.strategy", {"enum": ["optimal", "acp"]})
        low, high = f"{stream}.min_period_ms", f"{stream}.max_period_ms"
        rules += [
            _if([adaptive, _absent(timeout)], _where(high, {"maximum": d[timeout] / 2})),
            _if([adaptive, _absent(high)], _where(timeout, {"minimum": 2 * d[high]})),
            _if([adaptive, _absent(high)], _where(low, {"maximum": d[high]})),
            _if([adaptive, _absent(low)], _where(high, {"minimum": d[low]})),
        ]
    edges = "slip.edges_mm_s"
    for table in ("slip.world_mean_mm_s", "slip.world_sd_mm_s", "slip.prior_mean_mm_s", "slip.prior_sd_mm_s"):
        bins = len(d[edges]) + 1
        rules += [
            _if([_absent(edges)], _where(table, {"minItems": bins, "maxItems": bins})),
            _if(
                [_absent(table)],
                _where(edges, {"minItems": len(d[table]) - 1, "maxItems": len(d[table]) - 1}),
            ),
        ]
    # A shared medium queues both directions at one server: a service on the forward profile (a
    # reverse left empty copies it), or on the reverse given alone (the forward copies it).
    service = {"pattern": f"(^|[{SPACES}]){_words('service')}[{SPACES}]"}
    for forward in FORWARD_LINKS:
        f, r = f"links.{forward}", f"links.{REVERSE_OF[forward]}"
        reverse_ok = {"anyOf": [_absent(r), _at(r, {"const": ""}), _at(r, service)]}
        rules.append(
            _if(
                [_at(f"{f}_medium", {"const": "shared"})],
                {
                    "anyOf": [
                        {"allOf": [_at(f, service), reverse_ok]},
                        {"allOf": [_absent(f), _at(r, service)]},
                    ]
                },
            )
        )
    return rules


def json_schema() -> dict:
    """A JSON Schema (draft 2020-12) of a config file, generated from SCHEMA: every key with its
    type, enum, range or pattern, default and help, nested as the TOML tables are (unknown keys
    are refused), and the cross-key checks a schema can make; its description lists the checks
    only `wiremote` makes."""

    def table() -> dict:
        return {"type": "object", "properties": {}, "additionalProperties": False}

    root = {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": "wiremote configuration",
        "description": "A wiremote run's configuration file (TOML), as `wiremote sim --print-config` "
        "lists it. A file this schema refuses, wiremote refuses too; wiremote alone checks: "
        + "; ".join(ONLY_WIREMOTE_CHECKS)
        + ".",
        **table(),
    }
    for key, spec in SCHEMA.items():
        node = root
        *parents, leaf = key.split(".")
        for name in parents:
            node = node["properties"].setdefault(name, table())
        bound = getattr(spec.check, "range", None)
        node["properties"][leaf] = {
            **copy.deepcopy(getattr(spec.check, "json", {})),
            "default": copy.deepcopy(spec.default),
            "description": f"{spec.help}; {bound}" if bound else spec.help,
        }
    root["allOf"] = _cross_key_rules()
    return root


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
