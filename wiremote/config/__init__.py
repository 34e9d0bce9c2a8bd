"""A run's configuration: every key, its default and check (`schema`), and what is built from a
resolved Config (`build`: nodes, world, links, clocks, seeded generators).
"""
