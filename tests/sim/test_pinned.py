"""The simulator's figures, pinned: one seed per cut and scenario, 20 s each.

A change meant to be a pure refactoring of the nodes, the pipeline, the
simulator or the metrics must leave every figure here the same. The expected
values live beside this module in `pinned_metrics.json`; each case compares the
numeric leaves of the `wiremote sim --json` summary (deviation mean/rms/p95/max,
sender period, delay and age figures, link delay p50/p99 and loss, robot tick
counts, ...): counts and other integers exactly, floats to a relative 1e-9
(`tests/pins.py` says why: numpy's reductions round differently on another CPU,
by about 1e-14; a real change moves a figure far more).

A change that is meant to move the figures re-pins them on purpose:

    WIREMOTE_REPIN=1 .venv/bin/python -m pytest tests/sim/test_pinned.py

which rewrites `pinned_metrics.json` from the current code and then fails
every case with a message saying so (a re-pin never passes silently); rerun
without the variable and commit the new file together with the change that
explains it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.pins import same_figure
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
    # The playout buffer: at cuts 3-5 the robot holds each stage until its planned time (cuts 0-2
    # do not change: their figures are the jittery_fifo ones, but for the robot's clock sync).
    "jittery_fifo_planned": [JITTERY_FIFO, "control.act_at=planned"],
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
def test_figures_are_the_pinned_ones(pinned, scenario, cut):
    if REPIN:
        pytest.fail(f"re-pinned: rewrote {PINNED.name}; rerun without WIREMOTE_REPIN to check it")
    assert pinned["seed"] == SEED and pinned["duration_s"] == DURATION_S
    expected = pinned["cases"][case_key(scenario, cut)]
    actual = figures(scenario, cut)
    missing = sorted(set(expected) - set(actual))
    assert not missing, f"figures no longer in the summary: {missing}"
    changed = {k: (v, actual[k]) for k, v in expected.items() if not same_figure(v, actual[k])}
    assert not changed, f"(pinned, now) differ; if meant, re-pin with {REPIN_COMMAND}: {changed}"


def test_every_case_is_pinned(pinned):
    assert sorted(pinned["cases"]) == sorted(case_key(s, c) for s, c in CASES)


def test_the_tolerance_takes_another_cpus_rounding_and_nothing_more():
    # The figures of jittery_fifo/cut0 on two x86-64 hosts (the pin, and an AMD EPYC's).
    assert same_figure(17.114984912797688, 17.114984912797787)
    assert same_figure(5.963903958966718, 5.9639039589667195)
    assert not same_figure(17.114984912797688, 17.114984912797688 * (1 + 1e-8))
    assert not same_figure(3, 3.0) and not same_figure(3, 4) and same_figure(None, None)
    assert same_figure(float("nan"), float("nan")) and not same_figure(float("inf"), 1e308)


def test_a_real_change_moves_the_figures_beyond_the_tolerance(pinned):
    # The lookahead moved by one part in a million, a change far smaller than anyone would make
    # on purpose: the deviation figures move by about 1e-6, and the pin catches it.
    expected = pinned["cases"][case_key("default", 5)]
    config = resolve(
        overrides=["placement.architecture=5", "control.lookahead_mm=40.00004"],
        seed=SEED,
        duration_s=DURATION_S,
    )
    actual = numeric_leaves(sim_summary(simulate(config)))
    changed = [k for k, v in expected.items() if not same_figure(v, actual[k])]
    assert "deviation_mm.rms" in changed, changed
