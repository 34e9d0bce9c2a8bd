"""The optional mypyc build (`make compiled`, build/compiled/) simulates bit for bit what the
pure-Python code does. Skipped where the compiled build is absent."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.runs.writer import json_text
from wiremote.sim.simulator import simulate

ROOT = Path(__file__).resolve().parents[2]
COMPILED = ROOT / "build" / "compiled"


def _build_state() -> str | None:
    """Why the compiled build cannot be compared (absent, or built from other sources); None: it can."""
    if not sorted((COMPILED / "wiremote" / "nodes").glob("pipeline*.so")):
        return "no compiled build (make compiled)"
    sys.path.insert(0, str(ROOT / "deploy"))
    try:
        from build_compiled import source_digest
    finally:
        sys.path.pop(0)
    digest = COMPILED / "SOURCE_DIGEST"
    if not digest.exists() or digest.read_text() != source_digest(ROOT):
        return "the compiled build is of other sources (make compiled again)"
    return None


_why_not = _build_state()
pytestmark = pytest.mark.skipif(_why_not is not None, reason=_why_not or "")

CASES = {
    "controller": [],
    "robot": ["placement.architecture=robot"],
    "cut2, lossy wireless": [
        "placement.architecture=2",
        "links.controller_robot=delay 5ms 3ms loss 5% duplicate 2%",
    ],
}

PROBE = """
import json, sys
from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.nodes import pipeline
from wiremote.runs.writer import json_text
from wiremote.sim import simulator
from wiremote.sim.simulator import simulate
assert pipeline.__file__.endswith(".so") and simulator.__file__.endswith(".so"), "not the compiled build"
r = simulate(resolve(overrides=json.loads(sys.argv[1]), seed=7, duration_s=20.0))
truth = {k: v.tolist() for k, v in r.truth.items()}
summary = json.loads(json_text(sim_summary(r)))
print(json.dumps({"summary": summary, "truth": truth, "events": repr(r.events)}))
"""


@pytest.mark.parametrize("overrides", CASES.values(), ids=CASES.keys())
def test_compiled_build_simulates_the_same(overrides: list[str]) -> None:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(overrides)],
        env={**os.environ, "PYTHONPATH": str(COMPILED)},
        cwd=COMPILED,  # not the source tree, which `-c` would put first on the path
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    compiled = json.loads(out)
    r = simulate(resolve(overrides=overrides, seed=7, duration_s=20.0))
    summary = json.loads(json_text(sim_summary(r)))
    summary.pop("wall_s", None)
    compiled["summary"].pop("wall_s", None)
    assert compiled["summary"] == summary
    # Every true pose and every logged event, exactly: floats through JSON keep all their bits.
    assert compiled["truth"] == {k: v.tolist() for k, v in r.truth.items()}
    assert compiled["events"] == repr(r.events)
