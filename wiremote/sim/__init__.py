"""The deterministic simulator: the nodes and the netem link models in virtual time, and a send
strategy against one link model alone (`strategy_loop`).

The package re-exports each module's `__all__`.
"""

from __future__ import annotations

from wiremote.sim.simulator import UNSIZED_BYTES, LinkRecord, SimResult, simulate
from wiremote.sim.strategy_loop import drive

__all__ = [
    # simulator
    "UNSIZED_BYTES",
    "LinkRecord",
    "SimResult",
    "simulate",
    # strategy_loop
    "drive",
]
