"""The deterministic simulator: the nodes and the netem link models in virtual time, and a send
strategy against one link model alone (`strategy_loop`).

The package re-exports each module's `__all__` (read from its source, so one list per module).
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
