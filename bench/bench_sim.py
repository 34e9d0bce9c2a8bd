"""Simulator speed: simulated seconds per CPU second of the default 600 s run, whole process.

Runs `wiremote sim --duration 600 --json` as a fresh process (interpreter start,
imports, configuration, simulation, metrics) and takes its CPU time (user +
system, from the child's resource usage: wall time on a loaded 2-core machine
measures the other processes too), best of REPEATS. The same run of a
reference revision's code (default `main`, exported with `git archive` into a
temporary directory) is interleaved with it, so that a noisy machine still
gives a ratio; `--reference none` skips it. Where `make compiled` has built
build/compiled/ from the sources as they are, that build runs too. The simulation loop alone is the
JSON's `wall_s` (wall time), shown for where the time goes.

    python bench/bench_sim.py [--reference REV|none] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DURATION_S = 600.0
REPEATS = 3
GOAL = 300.0


def _cpu_of_run(tree: Path) -> tuple[float, float]:
    """(CPU seconds of the whole process, its simulation loop's wall seconds) of one run of `tree`'s code."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(
        [sys.executable, "-m", "wiremote", "sim", "--duration", str(DURATION_S), "--json"],
        env={**os.environ, "PYTHONPATH": str(tree)},
        cwd=tree,  # `-m` puts the working directory first on the path
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu_s, float(json.loads(out)["wall_s"])


def _export(rev: str, into: Path) -> bool:
    """`rev`'s tree exported into `into`; False when git cannot (no repository, unknown revision)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True)
    if archive.returncode != 0:
        return False
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", default="main", help="revision to compare with, or 'none'")
    parser.add_argument("--repeats", type=int, default=REPEATS)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"this tree": ROOT}
        compiled = ROOT / "build" / "compiled"
        digest = compiled / "SOURCE_DIGEST"
        sys.path.insert(0, str(ROOT / "deploy"))
        from build_compiled import source_digest

        if digest.exists() and digest.read_text() == source_digest(ROOT):  # built from these sources
            trees["this tree, compiled (`make compiled`)"] = compiled
        if args.reference != "none" and _export(args.reference, Path(tmp)):
            trees[f"reference: `{args.reference}`"] = Path(tmp)
        for tree in trees.values():
            _cpu_of_run(tree)  # warms the ideal run's cache of each tree's code
        best = {name: (float("inf"), float("inf")) for name in trees}
        for _ in range(args.repeats):
            for name, tree in trees.items():  # interleaved: both see the same load
                cpu_s, loop_s = _cpu_of_run(tree)
                best[name] = (min(best[name][0], cpu_s), min(best[name][1], loop_s))
    ours = best["this tree"][0]
    print("<!-- bench: bench_sim -->")
    print("## Simulator speed\n")
    print(
        "Command: `python bench/bench_sim.py` (the default"
        f" `wiremote sim --duration {DURATION_S:.0f} --json`, a fresh process each time;"
        f" CPU time of the whole process, best of {args.repeats},"
        " interleaved with the reference revision's code).\n"
    )
    print(
        "| code | whole process, CPU (s) | simulated s per CPU s | simulation loop, wall (s)"
        " | CPU ÷ this tree's |"
    )
    print("|---|---|---|---|---|")
    for name, (cpu_s, loop_s) in best.items():
        print(f"| {name} | {cpu_s:.2f} | {DURATION_S / cpu_s:.0f}× | {loop_s:.2f} | {cpu_s / ours:.2f} |")
    speed = DURATION_S / ours
    verdict = "met" if speed >= GOAL else "not met"
    goal = f"\nGoal: ≥ {GOAL:.0f}× real time, whole process: {verdict} ({speed:.0f}×)"
    compiled_name = next((name for name in best if "compiled" in name), None)
    if compiled_name is not None:  # the goal allows the optional compiled build
        compiled_speed = DURATION_S / best[compiled_name][0]
        compiled_verdict = "met" if compiled_speed >= GOAL else "not met"
        goal += f"; with the compiled build: {compiled_verdict} ({compiled_speed:.0f}×)"
    print(goal + ".")
    print(
        "\nWhere the time goes (cProfile of the pure tree; `perf record` of the compiled one,"
        " `python -X importtime`), compiled build: imports ≈ 0.12 s (numpy ≈ 0.07 s; `sim` builds"
        " its own parser alone and imports neither asyncio, the proxy, the services nor the sweep),"
        " the summary ≈ 0.15 s (the monotonic path tracking of every robot tick ≈ 0.1 s of it),"
        " the rest the event loop, a flat profile: the run's records are no longer freed one by"
        " one at the end (≈ 0.06 s), the process's end releases them. In the loop about two"
        " thirds of the samples are in the interpreter's runtime (allocating and freeing tuples,"
        " floats and records, attribute and dict look-ups), not in compiled code: the nodes'"
        " events (NamedTuples) and messages (frozen dataclasses, which the wire codec reads by"
        " their annotations) are made in Python; the compiled code's own share is led by the"
        " loop's dispatch, the prediction (step 3) and the controller's stage and status"
        " handling. What stands between this and 1000× (0.6 s for the whole process): the"
        " interpreter's start, imports and summary alone take ≈ 0.3 s of that; the loop would"
        " have to drop from ≈ 1.6 s to ≈ 0.3 s, i.e. run without Python objects at all: native"
        " records in place of NamedTuples and dataclasses (a codec that does not read"
        " annotations), native heaps and queues, no dict-keyed dispatch by node name, numpy out"
        " of the loop; and the summary's tracking would have to be native too."
    )


if __name__ == "__main__":
    main()
