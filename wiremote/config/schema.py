"""Run configuration: defaults, a TOML file, `--set KEY=VALUE` overrides, validation.

Every key is declared once in SCHEMA with its default, what it accepts and a
line of help. Bad input raises ConfigError naming the dotted key and what was
expected; the CLI prints that one line and exits with status 2.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from netem import ProfileError, parse_profile
from wiremote.topology import FORWARD_OF


class ConfigError(ValueError):
    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key


@dataclass(frozen=True)
class Key:
    default: Any
    check: Callable[[Any], Any]  # returns the normalised value or raises ValueError("expected ...")
    help: str


def number(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False, integer: bool = False):
    def check(value):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"expected {'an integer' if integer else 'a number'}, got {value!r}")
        if integer and not float(value).is_integer():
            raise ValueError(f"expected an integer, got {value!r}")
        if not math.isfinite(value) or value < low or value > high or (low_open and value == low):
            bound = f"{'>' if low_open else '>='} {low}" if high == math.inf else f"in [{low}, {high}]"
            raise ValueError(f"expected a number {bound}, got {value!r}")
        return int(value) if integer else float(value)

    return check


def choice(*options):
    def check(value):
        if value not in options:
            raise ValueError(f"expected one of {', '.join(map(str, options))}, got {value!r}")
        return value

    return check


def text(value):
    if not isinstance(value, str):
        raise ValueError(f"expected a string, got {value!r}")
    return value


def boolean(value):
    if not isinstance(value, bool):
        raise ValueError(f"expected true or false, got {value!r}")
    return value


def numbers(length: int | None = None, item: Callable[[Any], Any] | None = None):
    item = item or number()

    def check(value):
        if not isinstance(value, list):
            raise ValueError(f"expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise ValueError(f"expected {length} numbers, got {len(value)}")
        return [item(v) for v in value]

    return check


def points(value):
    if not isinstance(value, list) or not all(isinstance(p, list) and len(p) == 2 for p in value):
        raise ValueError("expected a list of [x_mm, y_mm] pairs")
    return [[number()(a), number()(b)] for a, b in value]


def architecture(value):
    if value in ("controller", "robot"):
        return value
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 5:
        return value
    raise ValueError(f"expected 'controller', 'robot' or a cut index 0..5, got {value!r}")


def link_profile(value):
    if not isinstance(value, str):
        raise ValueError(f"expected a netem profile string, got {value!r}")
    try:
        parse_profile(value)
    except ProfileError as e:
        raise ValueError(f"expected a netem profile: {e}") from None
    return value


def optional_link_profile(value):
    return value if value == "" else link_profile(value)


# The source study's evaluation: W = 14 mm, α = 271 mm/s, 10 ms period, 133 ms
# camera→controller delay, its slip table, and a path that turns both ways.
SCHEMA: dict[str, Key] = {
    "seed": Key(1, number(0, integer=True), "seed of every random draw in the run"),
    "duration_s": Key(30.0, number(0, low_open=True), "length of the run (s)"),
    "warmup_s": Key(3.0, number(0), "deviation is measured after this time (s)"),
    "placement.architecture": Key(
        "controller",
        architecture,
        "controller | robot | cut index 0-5 (controller runs steps 1..k)",
    ),
    "trajectory.kind": Key(
        "figure8", choice("line", "circle", "figure8", "polyline", "csv"), "reference path"
    ),
    "trajectory.size_mm": Key(
        300.0, number(0, low_open=True), "circle radius, figure-eight half-width, line length"
    ),
    "trajectory.waypoints_mm": Key([], points, "waypoints of a polyline"),
    "trajectory.file": Key("", text, "CSV of x_mm,y_mm waypoints (kind = csv)"),
    "trajectory.closed": Key(False, boolean, "polyline/csv: close the loop"),
    "robot.wheel_base_mm": Key(14.0, number(0, low_open=True), "W, distance between the wheels"),
    "robot.alpha_mm_s": Key(271.0, number(0, low_open=True), "α, the control law's speed"),
    "robot.tick_ms": Key(10.0, number(1, 1000), "integration and control period"),
    "robot.max_wheel_speed_mm_s": Key(600.0, number(0, low_open=True), "commanded wheel speed saturation"),
    "robot.command_timeout_ms": Key(200.0, number(0, low_open=True), "watchdog: stop without fresh input"),
    "control.theta_threshold_deg": Key(45.0, number(0, 180, low_open=True), "rotate in place beyond this"),
    "control.lookahead_mm": Key(40.0, number(0, low_open=True), "target distance ahead on the path"),
    "camera.fps": Key(30.0, number(0, 1000, low_open=True), "camera frame rate"),
    "camera.position_noise_mm": Key(0.5, number(0), "sd of each measured coordinate"),
    "camera.heading_noise_deg": Key(0.3, number(0), "sd of the measured heading"),
    "slip.interval_s": Key(1.0, number(0, low_open=True), "the world redraws each wheel's slip this often"),
    "slip.edges_mm_s": Key([400.0], numbers(), "bin edges of |commanded speed|"),
    "slip.world_mean_mm_s": Key(
        [-45.7, -146.0], numbers(), "true slip per bin (the table's 'target' column)"
    ),
    "slip.world_sd_mm_s": Key([5.71, 33.6], numbers(item=number(0)), "sd of the true slip per bin"),
    "slip.prior_mean_mm_s": Key([-40.2, -123.0], numbers(), "the model's prior ('prediction' column)"),
    "slip.prior_sd_mm_s": Key([2.72, 19.3], numbers(item=number(0)), "sd of the prior per bin"),
    "learner.interval_s": Key(1.0, number(0, low_open=True), "observations per slip estimate (s)"),
    "learner.forgetting": Key(0.2, number(0, 1), "smallest weight of a new slip estimate"),
    "learner.prior_weight": Key(2.0, number(0), "the prior counts as this many estimates"),
    "controller.delay_predictor": Key(
        "ewma", choice("ewma", "fixed"), "how the controller predicts link delay"
    ),
    "controller.predicted_delay_ms": Key(10.0, number(0), "initial (ewma) or constant (fixed) prediction"),
    "controller.delay_gain": Key(0.1, number(0, 1, low_open=True), "EWMA weight of a new delay sample"),
    "controller.applied_feedback": Key(
        True, boolean, "learn from the robot when each command acted (false: the study's literal arch. 1)"
    ),
    "sender.strategy": Key(
        "fixed", choice("fixed", "optimal", "acp"), "send strategy of the wireless stream (stage messages)"
    ),
    "sender.period_ms": Key(10.0, number(0.1, 10000), "period of fixed; starting period of optimal and acp"),
    "sender.min_period_ms": Key(1.0, number(0.1, 1000), "optimal/acp: shortest period"),
    "sender.max_period_ms": Key(
        50.0, number(0.1, 1000), "optimal/acp: longest period (at most half robot.command_timeout_ms)"
    ),
    "sender.optimal.step_ratio": Key(1.1, number(1, 4, low_open=True), "ratio of neighbouring candidates"),
    "sender.optimal.precision": Key(
        0.03, number(0, 1, low_open=True), "probe until the delay CI half-width is this share of period+delay"
    ),
    "sender.optimal.max_probe_ms": Key(1500.0, number(1), "longest probe of one candidate period"),
    "sender.optimal.probe_fraction": Key(
        0.2, number(0, 1, low_open=True), "share of time spent probing in steady state"
    ),
    "sender.acp.step_backlog": Key(
        0.1, number(0, low_open=True), "ACP's additive step κ (messages in flight per epoch)"
    ),
    "sender.acp.objective": Key("age", choice("age", "peak"), "ACP minimises average age or period+delay"),
    "sender.acp.min_epoch_ms": Key(100.0, number(1), "shortest ACP control epoch"),
    "links.camera_controller": Key("delay 133ms", link_profile, "camera → controller (wired LAN)"),
    "links.controller_camera": Key("", optional_link_profile, "reverse; empty: as camera_controller"),
    "links.controller_robot": Key("delay 3ms 1ms order fifo", link_profile, "controller → robot (wireless)"),
    "links.robot_controller": Key("", optional_link_profile, "reverse; empty: as controller_robot"),
    "sync.fast_interval_ms": Key(50.0, number(1), "clock-sync exchanges while starting"),
    "sync.interval_ms": Key(500.0, number(1), "clock-sync exchanges after that"),
}
for _node in ("camera", "controller", "robot"):
    SCHEMA[f"clocks.{_node}.offset_s"] = Key(0.0, number(-1e6, 1e6), f"{_node} clock offset from true time")
    SCHEMA[f"clocks.{_node}.drift_ppm"] = Key(0.0, number(-1000, 1000), f"{_node} clock drift")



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


def parse_override(item: str) -> tuple[str, Any]:
    """KEY=VALUE: the value is read as a TOML literal (3, 2.5, true, [1, 2]), else as a string."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(item, "expected KEY=VALUE")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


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


def resolve(
    file: str | Path | None = None,
    overrides: Iterable[str] = (),
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    base: dict | None = None,
) -> Config:
    """Defaults ← file ← overrides ← --seed/--duration, validated."""
    given: dict[str, Any] = {}
    if base:
        given.update(flatten(base))
    if file is not None:
        try:
            with open(file, "rb") as f:
                given.update(flatten(tomllib.load(f)))
        except OSError as e:
            raise ConfigError(str(file), f"cannot read: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(str(file), f"not valid TOML: {e}") from None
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
    # A link direction given alone also sets its reverse.
    for reverse, forward in FORWARD_OF.items():
        key_r, key_f = f"links.{reverse}", f"links.{forward}"
        if key_f in values and not values.get(key_r):
            values[key_r] = values[key_f]
        elif key_r in values and values[key_r] and key_f not in values:
            values[key_f] = values[key_r]
    resolved = {key: copy.deepcopy(spec.default) for key, spec in SCHEMA.items()}
    resolved.update(values)
    for reverse, forward in FORWARD_OF.items():
        if not resolved[f"links.{reverse}"]:
            resolved[f"links.{reverse}"] = resolved[f"links.{forward}"]
    _check_consistency(resolved)
    return Config(resolved)


def _check_consistency(v: dict[str, Any]) -> None:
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


def default_toml() -> str:
    """The full default configuration as TOML, with each key's help as a comment."""
    lines: list[str] = []
    table = None
    for key, spec in SCHEMA.items():
        *parents, leaf = key.split(".")
        section = ".".join(parents)
        if section != table:
            lines.append(f"\n[{section}]" if section else "")
            table = section
        lines.append(f"{leaf} = {_toml_value(spec.default)}  # {spec.help}")
    return "\n".join(lines).lstrip() + "\n"


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
