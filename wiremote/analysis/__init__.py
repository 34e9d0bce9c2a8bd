"""What a run means: the metrics, the one summary builder (`result.json`, `--json`), sweeps, tables
and figures.

The package re-exports each module's `__all__`, lazily (PEP 562): a user of one module (the soak
reads `metrics` and `summary`) should not load the report, figure and sweep code with it.
matplotlib is imported by the figure functions only, never at import.
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
