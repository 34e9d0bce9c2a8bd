"""A run's configuration: every key, its default and check (`schema`), and what is built from a
resolved Config (`build`: nodes, world, links, clocks, seeded generators).

The package re-exports each module's `__all__`, lazily (PEP 562): the CLI reads `schema` alone at
start, which should not load every node with `build`. build's names say what they build (`path`,
`world`, `check`) and read best qualified: `build.world(config, rng)`.
"""

from wiremote._reexport import lazy_reexports

__getattr__, __dir__, __all__, _EXPORTS = lazy_reexports(__name__, __file__, globals())
