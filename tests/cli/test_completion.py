"""Shell completion of `wiremote` with argcomplete, driven as its shell hook drives it.

The hook runs the command with `_ARGCOMPLETE`, `COMP_LINE` and `COMP_POINT` set, its stdout and
stderr muted, and reads the candidates from file descriptor 8, separated by `_ARGCOMPLETE_IFS`
(argcomplete's bash_completion.d/_python-argcomplete: `"$@" 8>&1 9>&2 1>/dev/null 2>&1`).
"""

import argparse
import os
import subprocess
import sys
from pathlib import Path

import argcomplete  # noqa: F401  (the `completion` extra, part of `test`: missing, these tests fail)

from wiremote.cli.main import build_parser, main

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
HOOK = '"$@" 8>&1 9>&2 1>/dev/null 2>&1'  # what the shell hook runs: fd 8 is the answer


def completions(line: str) -> list[str]:
    """The candidates the shell would offer with the cursor at the end of `line`."""
    env = dict(os.environ, _ARGCOMPLETE="1", COMP_LINE=line, COMP_POINT=str(len(line)), _ARGCOMPLETE_IFS="\n")
    env.pop("_ARC_DEBUG", None)
    result = subprocess.run(["bash", "-c", HOOK, "hook", *WIREMOTE], env=env, capture_output=True, text=True)
    assert result.returncode == 0, result
    return sorted(word.strip() for word in result.stdout.split("\n") if word.strip())


def test_a_command_completes():
    assert completions("wiremote si") == ["sim"]


def test_a_flag_of_a_command_completes():
    assert completions("wiremote sim --du") == ["--duration"]


def test_every_command_and_the_top_flags_are_offered():
    parser = build_parser()
    (commands,) = (a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {"sim", "run", "sweep", "report", "camera"} <= set(commands)
    assert completions("wiremote ") == sorted([*commands, "--help", "--version", "-h"])


def test_no_completion_request_imports_nothing_of_it():
    # A normal start pays nothing for completion: argcomplete is not even imported.
    code = "import sys\nfrom wiremote.cli.main import main\ntry:\n    main()\nexcept SystemExit:\n    pass\n"
    code += "print('argcomplete' in sys.modules)"
    env = {k: v for k, v in os.environ.items() if k != "_ARGCOMPLETE"}
    argv = [sys.executable, "-c", code, "--version"]
    result = subprocess.run(argv, env=env, capture_output=True, text=True)
    assert result.stdout.splitlines() == [result.stdout.splitlines()[0], "False"], result


def test_without_argcomplete_a_completion_request_runs_the_command(monkeypatch, capsys):
    # The shell hook left from an install with the extra, then argcomplete uninstalled: no traceback,
    # the command runs as typed.
    monkeypatch.setenv("_ARGCOMPLETE", "1")
    monkeypatch.setitem(sys.modules, "argcomplete", None)  # `import argcomplete` raises ImportError
    monkeypatch.setattr(sys, "argv", ["wiremote", "sim", "--print-config", "--format", "json-schema"])
    assert main() == 0
    assert capsys.readouterr().out.startswith("{")


def test_the_entry_modules_carry_the_marker():
    # Global completion (activate-global-python-argcomplete) completes only a console script whose
    # entry module (`wiremote.cli:main`: its __init__) or `python -m`'s __main__ says
    # PYTHON_ARGCOMPLETE_OK in its first 1024 bytes.
    cli = Path(__file__).resolve().parents[2] / "wiremote" / "cli"
    for name in ("__init__.py", "__main__.py"):
        assert "PYTHON_ARGCOMPLETE_OK" in (cli / name).read_text()[:1024], name
