"""The physical model: kinematics, wheel slip, reference paths, the control law and the world.

Pure numerics: no clock, socket, file or unseeded randomness (random draws take a Generator).
The package re-exports each module's `__all__` (read from its source, so one list per module).
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
