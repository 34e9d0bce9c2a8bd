"""Figures of EXPERIMENTS.md, "Send strategies": .venv/bin/python bench/strategy_figures.py"""

import numpy as np

from netem import LinkModel, parse_profile
from wiremote.analysis.plots import period_delay_figure
from wiremote.nodes.strategies import make_strategy
from wiremote.sim.strategy_loop import drive


def link(p):
    return LinkModel(parse_profile(p), np.random.default_rng(1))


recs = {
    f"{n}, start 50 ms": drive(make_strategy(n, 50.0), link("service exp 8ms"), 40000)
    for n in ("optimal", "acp")
}
recs["fixed 10 ms"] = drive(make_strategy("fixed", 10.0), link("service exp 8ms"), 40000)
period_delay_figure(
    recs,
    "docs/figures/strategies_convergence.png",
    "service exp 8ms (D/M/1): optimum period 13.4 ms, period+delay 25.2 ms",
)
ch = [(20000, parse_profile("service exp 4ms")), (40000, parse_profile("service exp 8ms"))]
recs = {
    n: drive(make_strategy(n, 10.0), link("service exp 8ms"), 60000, changes=ch) for n in ("optimal", "acp")
}
period_delay_figure(
    recs,
    "docs/figures/strategies_step.png",
    "service exp 8ms -> 4ms at 20 s -> 8ms at 40 s (optima 25.2 / 12.6 ms)",
)
