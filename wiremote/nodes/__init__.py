"""The sans-IO nodes: the five-step pipeline and its cuts, camera, controller and robot, clocks,
messages, events and send strategies. Inputs carry `now`; outputs are datagrams, events, a deadline.

Pure: no clock, socket or unseeded randomness. The package re-exports each module's `__all__`,
lazily (PEP 562): the codec reads `messages` alone, which should not load numpy with the nodes.
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
