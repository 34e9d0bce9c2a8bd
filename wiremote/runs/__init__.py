"""Run directories: their one format (`layout`), the writer (whole-line CSV) and the one reader of
every mode (simulated, real-time, soak, collected).

The package re-exports each module's `__all__`, lazily (PEP 562): `layout` alone is a few names,
the reader loads the simulator. layout's names are file names and columns (`LINKS` is the links
file, not the topology's links) and read best qualified: `layout.LINKS`.
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
