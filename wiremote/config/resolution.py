"""Resolve a run's configuration: defaults ← a TOML file ← `--set` overrides ← `--seed`/`--duration`,
every key and cross-key check (`schema`), then a build of everything a run builds, without running
it (`build.check`), so that whatever the checks miss still fails here with one line naming its key.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from wiremote.config.build import check
from wiremote.config.schema import Config, resolve_values

__all__ = ["resolve"]


def resolve(
    file: str | Path | None = None,
    overrides: Iterable[str] = (),
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    base: dict[str, Any] | None = None,
) -> Config:
    """The run's Config, checked and buildable; raises ConfigError naming the key."""
    config = resolve_values(file, overrides, seed=seed, duration_s=duration_s, base=base)
    check(config)
    return config
