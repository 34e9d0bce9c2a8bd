"""A run's configuration: every key, its default and check (`schema`), and what is built from a
resolved Config (`build`: nodes, world, links, clocks, seeded generators).

The package re-exports each module's `__all__`, lazily (PEP 562): the CLI reads `schema` alone at
start, which should not load every node with `build`. build's names say what they build (`path`,
`world`, `check`) and read best qualified: `build.world(config, rng)`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from wiremote._reexport import lazy_reexports

if TYPE_CHECKING:
    from wiremote.config.build import (
        BUILD_ERRORS,
        STREAMS,
        camera_node,
        check,
        clock_spec,
        controller_node,
        link_model,
        link_models,
        path,
        rngs,
        robot_node,
        robot_params,
        strategy,
        world,
    )
    from wiremote.config.schema import (
        DAY_S,
        MAX_INTERVAL_S,
        MAX_LENGTH_MM,
        MAX_LINK_BYTES,
        MAX_LINK_LIMIT,
        MAX_LINK_SCALE,
        MAX_LINK_TIME_MS,
        MAX_PERIOD_MS,
        MAX_SPEED_MM_S,
        MIN_LINK_RATE_BIT_S,
        SCHEMA,
        Config,
        ConfigError,
        Key,
        default_toml,
        flatten,
        parse_override,
        resolve,
        unflatten,
    )

# Per module, the names the package re-exports (its `__all__`; a name two modules export,
# from the one that defines it). tests/test_docstrings.py checks this against `__all__`.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "build": (
        "BUILD_ERRORS",
        "STREAMS",
        "camera_node",
        "check",
        "clock_spec",
        "controller_node",
        "link_model",
        "link_models",
        "path",
        "rngs",
        "robot_node",
        "robot_params",
        "strategy",
        "world",
    ),
    "schema": (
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
        "resolve",
        "unflatten",
    ),
}

__all__ = [
    # build
    "BUILD_ERRORS",
    "STREAMS",
    "camera_node",
    "check",
    "clock_spec",
    "controller_node",
    "link_model",
    "link_models",
    "path",
    "rngs",
    "robot_node",
    "robot_params",
    "strategy",
    "world",
    # schema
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
    "resolve",
    "unflatten",
]

__getattr__, __dir__ = lazy_reexports(__name__, _EXPORTS, globals())
