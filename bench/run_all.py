"""`make bench`: run every bench/bench_*.py and rewrite BENCHMARKS.md from what they print.

Each benchmark script prints one Markdown section (a heading, the command that
produced it, the figures). They run one after another, never in parallel, so
that they do not disturb each other's timing on a 2-core machine.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    only = set(sys.argv[1:])
    scripts = sorted((ROOT / "bench").glob("bench_*.py"))
    if only:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in only]
    sections = []
    failed = 0
    for script in scripts:
        print(f"== {script.name}", file=sys.stderr, flush=True)
        result = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True)
        sys.stderr.write(result.stderr)
        if result.returncode != 0:
            failed += 1
            last = (result.stderr.strip().splitlines() or [""])[-1]
            print(f"{script.name} failed (exit {result.returncode}): its section keeps the last figures",
                  file=sys.stderr)  # fmt: skip
            sections.append(f"## {script.stem}\n\nFAILED (exit {result.returncode}): {last}\n")
        else:
            sections.append(result.stdout.strip() + "\n")
    header = (
        "# Benchmarks\n\n"
        "Written by `make bench` (`python bench/run_all.py [NAME ...]`); each section "
        "gives the command that produced it.\n\n"
        f"Machine: {os.cpu_count()} cores, {platform.machine()}, Python "
        f"{platform.python_version()}; run {datetime.date.today().isoformat()}.\n\n"
    )
    target = ROOT / "BENCHMARKS.md"
    if only and target.exists():
        # Replace only the sections that were rerun, keep the others.
        kept = _split_sections(target.read_text())
        for script, text in zip(scripts, sections, strict=True):
            # A failed rerun does not wipe the section's last good figures.
            if not (text.startswith(f"## {script.stem}\n\nFAILED") and script.stem in kept):
                kept[script.stem] = text
        sections = [kept[k] for k in sorted(kept)]
    # One blank line between sections, however many a kept section brought along.
    target.write_text(header + "\n".join(section.strip() + "\n" for section in sections))
    print(target.read_text())
    return 1 if failed else 0


def _split_sections(text: str) -> dict[str, str]:
    """Sections of an existing BENCHMARKS.md keyed by the bench script that wrote them."""
    sections: dict[str, str] = {}
    current, lines = None, []
    for line in text.splitlines(keepends=True):
        if line.startswith("<!-- bench: "):
            if current:
                sections[current] = "".join(lines)
            current, lines = line.split()[2], []
        if current:
            lines.append(line)
    if current:
        sections[current] = "".join(lines)
    return sections


if __name__ == "__main__":
    sys.exit(main())
