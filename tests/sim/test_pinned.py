"""The simulator's figures, pinned exactly: one seed per cut and scenario, 20 s each.

A change meant to be a pure refactoring of the nodes, the pipeline, the
simulator or the metrics must leave every figure here identical. The expected
values live beside this module in `pinned_metrics.json`; each case compares the
numeric leaves of the `wiremote sim --json` summary (deviation mean/rms/p95/max,
sender period, delay and age figures, link delay p50/p99 and loss, robot tick
counts, ...) with `==`, not a tolerance.

A change that is meant to move the figures re-pins them on purpose:

    WIREMOTE_REPIN=1 .venv/bin/python -m pytest tests/sim/test_pinned.py

which rewrites `pinned_metrics.json` from the current code and then fails
every case with a message saying so (a re-pin never passes silently); rerun
without the variable and commit the new file together with the change that
explains it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.sim.simulator import simulate

# The pinned figures. To rewrite them on purpose:
#     WIREMOTE_REPIN=1 .venv/bin/python -m pytest tests/sim/test_pinned.py
PINNED = Path(__file__).with_name("pinned_metrics.json")
REPIN = os.environ.get("WIREMOTE_REPIN") == "1"
REPIN_COMMAND = "WIREMOTE_REPIN=1 .venv/bin/python -m pytest tests/sim/test_pinned.py"

SEED = 7
DURATION_S = 20.0
JITTERY_FIFO = "links.controller_robot=delay 20ms 15ms order fifo"
SCENARIOS = {
    "default": [],
    "jittery_fifo": [JITTERY_FIFO],
    # The adaptive sender moves its deadlines between sends: its skipped-slot path runs.
    "jittery_fifo_optimal": [JITTERY_FIFO, "sender.strategy=optimal"],
    # The robot's status stream with the optimiser, over a queueing reverse link: the
    # robot sends on its own schedule and the controller echoes it (StatusEcho).
    "status_optimal": ["links.robot_controller=service exp 4ms limit 5", "status_sender.strategy=optimal"],
}
CASES = [(scenario, cut) for scenario in SCENARIOS for cut in range(6)]
# Wall-clock figures are the only ones that are not a function of the seed.
NOT_PINNED = {"wall_s"}


def numeric_leaves(tree: dict, prefix: str = "") -> dict[str, float | int | None]:
    """Every number of a nested summary, by dotted key (booleans and strings left out)."""
    out: dict[str, float | int | None] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if name in NOT_PINNED:
            continue
        if isinstance(value, dict):
            out |= numeric_leaves(value, f"{name}.")
        elif value is None or (isinstance(value, int | float) and not isinstance(value, bool)):
            out[name] = value
    return out


def figures(scenario: str, cut: int) -> dict[str, float | int | None]:
    """The numeric figures of one pinned run, obtained as `wiremote sim --json` does."""
    overrides = [f"placement.architecture={cut}", *SCENARIOS[scenario]]
    config = resolve(overrides=overrides, seed=SEED, duration_s=DURATION_S)
    return numeric_leaves(sim_summary(simulate(config)))


def case_key(scenario: str, cut: int) -> str:
    return f"{scenario}/cut{cut}"


def same(a, b) -> bool:
    """Exact equality, with NaN equal to itself (an empty series gives NaN, deterministically)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


@pytest.fixture(scope="module")
def pinned() -> dict:
    if REPIN:
        cases = {case_key(s, c): figures(s, c) for s, c in CASES}
        document = {
            "_comment": f"Pinned by tests/sim/test_pinned.py; re-pin on purpose with: {REPIN_COMMAND}",
            "seed": SEED,
            "duration_s": DURATION_S,
            "cases": cases,
        }
        PINNED.write_text(json.dumps(document, indent=1, sort_keys=True) + "\n")
        return document
    return json.loads(PINNED.read_text())


@pytest.mark.parametrize(("scenario", "cut"), CASES, ids=[case_key(s, c) for s, c in CASES])
def test_figures_are_exactly_the_pinned_ones(pinned, scenario, cut):
    if REPIN:
        pytest.fail(f"re-pinned: rewrote {PINNED.name}; rerun without WIREMOTE_REPIN to check it")
    assert pinned["seed"] == SEED and pinned["duration_s"] == DURATION_S
    expected = pinned["cases"][case_key(scenario, cut)]
    actual = figures(scenario, cut)
    missing = sorted(set(expected) - set(actual))
    assert not missing, f"figures no longer in the summary: {missing}"
    changed = {k: (v, actual[k]) for k, v in expected.items() if not same(v, actual[k])}
    assert not changed, f"(pinned, now) differ; if meant, re-pin with {REPIN_COMMAND}: {changed}"


def test_every_case_is_pinned(pinned):
    assert sorted(pinned["cases"]) == sorted(case_key(s, c) for s, c in CASES)
