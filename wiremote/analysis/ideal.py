"""The ideal run a run's progress is compared with, simulated once per key and cached.

The ideal run follows the same path with the same robot, control gains, camera rate, duration and
warm-up as the run, but with no slip (in the world or the controller's prior), no camera noise and
no delay or loss on any link, with the robot-side placement and the default fixed sender. Nothing
else of the run's config reaches it, so every run of a sweep over link profiles, placements,
strategies, slip or seeds shares one ideal run.

The ideal distance is kept in memory for the process and on disk, one small JSON file per key, in
`$WIREMOTE_CACHE_DIR` (default `$XDG_CACHE_HOME/wiremote/ideal`, else `~/.cache/wiremote/ideal`).
The key is a hash of the ideal run's resolved config and of the source of every package that runs
it (the model, nodes, config, simulator and netem), so a cached figure is always the one the code
would compute; a cache that cannot be read or written is ignored (the run is simulated again).
Set `WIREMOTE_CACHE_DIR=off` to keep the cache in memory only.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from functools import cache
from pathlib import Path

import numpy as np

from wiremote.analysis import metrics as m
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.config.schema import SCHEMA, Config
from wiremote.sim.simulator import simulate
from wiremote.topology import LINKS

__all__ = ["IDEAL_KEYS", "cache_dir", "ideal_config", "ideal_distance_mm"]

# The config keys (or prefixes, ending in ".") the ideal run takes from the run.
IDEAL_KEYS = ("trajectory.", "robot.", "control.", "camera.fps", "duration_s", "warmup_s")
_SOURCES = ("model", "nodes", "config", "sim", "wire", "topology.py")

_memory: dict[str, float | None] = {}


def ideal_config(config: Config) -> Config:
    """The ideal run's config: the run's path, robot, gains, camera rate and duration; no slip,
    no camera noise, no delay; defaults for everything else."""
    values = config.as_dict()
    given = {k: v for k, v in values.items() if any(_taken(k, p) for p in IDEAL_KEYS)}
    bins = len(SCHEMA["slip.edges_mm_s"].default) + 1
    given |= {
        "seed": 0,
        "placement.architecture": "robot",
        "slip.world_mean_mm_s": [0.0] * bins,
        "slip.world_sd_mm_s": [0.0] * bins,
        "slip.prior_mean_mm_s": [0.0] * bins,
        "camera.position_noise_mm": 0.0,
        "camera.heading_noise_deg": 0.0,
    }
    given |= {f"links.{name}": "delay 0ms" for name in LINKS}
    base: dict = {}
    for key, value in given.items():
        node = base
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return resolve(base=base)


def _taken(key: str, pattern: str) -> bool:
    return key.startswith(pattern) if pattern.endswith(".") else key == pattern


def cache_dir() -> Path | None:
    """Where ideal runs are cached on disk; None: in memory only."""
    env = os.environ.get("WIREMOTE_CACHE_DIR")
    if env == "off":
        return None
    if env:
        return Path(env)
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "wiremote" / "ideal"


@cache
def _code_fingerprint() -> str:
    """A hash of the source of everything that runs a simulation."""
    import netem
    import wiremote

    digest = hashlib.sha256()
    top = Path(wiremote.__file__).parent
    roots = [top / s for s in _SOURCES] + [Path(netem.__file__).parent]
    for root in roots:
        for f in [root] if root.is_file() else sorted(root.rglob("*.py")):
            digest.update(f.name.encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()


def _key(config: Config) -> str:
    text = json.dumps(config.as_dict(), sort_keys=True, default=str)
    return hashlib.sha256(f"{_code_fingerprint()}\n{text}".encode()).hexdigest()[:32]


def ideal_distance_mm(config: Config) -> float | None:
    """The along-path distance (mm) the ideal run of `config` covers after warm-up."""
    ideal = ideal_config(config)
    key = _key(ideal)
    if key in _memory:
        return _memory[key]
    directory = cache_dir()
    file = directory / f"{key}.json" if directory is not None else None
    distance = _read(file)
    if distance is None:
        distance = _simulate(ideal)
        _write(file, distance)
    _memory[key] = distance
    return distance


def _simulate(config: Config) -> float | None:
    truth = simulate(config).truth
    path = build.path(config)
    s_mm, _ = m.tracking_series(
        path, truth["t_s"], truth["x_mm"], truth["y_mm"], config["robot.max_wheel_speed_mm_s"]
    )
    t = np.asarray(truth["t_s"])
    keep = t >= config["warmup_s"]
    if keep.sum() < 2:
        return None
    return float(s_mm[keep][-1] - s_mm[keep][0])


def _read(file: Path | None) -> float | None:
    if file is None:
        return None
    try:
        value = json.loads(file.read_text())["distance_mm"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):  # a cache: recomputed
        return None
    return float(value) if isinstance(value, int | float) else None


def _write(file: Path | None, distance: float | None) -> None:
    if file is None or distance is None:
        return
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=file.parent, delete=False, suffix=".tmp") as f:
            json.dump({"distance_mm": distance}, f)
        os.replace(f.name, file)  # atomic: parallel sweep workers never read half a file
    except OSError:
        pass
