"""The `wiremote` command line: one console script, a subcommand per job."""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from netem.argtypes import bounded_int
from wiremote.cli.args import DURATION_S, SEED, bound_numbers, one_line_errors, out_dir
from wiremote.cli.version import version
from wiremote.config.resolution import resolve
from wiremote.config.schema import Config, ConfigError, default_toml, json_schema
from wiremote.runs.lock import DirectoryRefused, add_force_option
from wiremote.runs.writer import json_text

EXIT_FAILED = 1
EXIT_USAGE = 2

# The last simulated run's records, kept until the process ends: freeing its hundreds of
# thousands of events one by one when `cmd_sim` returns takes longer than the summary's
# arithmetic, and the process's end releases them at once. One run at most (a caller that
# runs `main` many times keeps only its latest).
_last_run: list = []


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """The options that resolve a command's config: --config, --set, --seed, --duration."""
    parser.add_argument("--config", metavar="FILE.toml", help="configuration file (TOML)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one key, dotted (e.g. placement.architecture=robot); repeatable",
    )
    parser.add_argument("--seed", type=SEED, help="seed of the run (overrides `seed`)")
    parser.add_argument(
        "--duration", type=DURATION_S, metavar="SECONDS", help="length of the run (overrides duration_s)"
    )


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options shared by run, sim and soak (DESIGN.md §3): the config's, and where the run
    goes and how it is printed."""
    add_config_options(parser)
    parser.add_argument(
        "--out", type=out_dir, metavar="DIR", help="write the run directory (config, logs, ground truth) here"
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout and nothing else"
    )
    parser.add_argument(
        "--print-config",
        action="store_true",
        help="print every key as resolved from --config/--set (the defaults without them), and exit",
    )
    parser.add_argument(
        "--format",
        dest="config_format",
        choices=("toml", "json-schema"),
        default="toml",
        help="with --print-config: the defaults as commented TOML (default), or a JSON Schema "
        "(draft 2020-12) of a config file: every key's type, range, default and meaning",
    )


def load_config(args: argparse.Namespace) -> Config:
    """The command's config: --config (else the file its `own_config` names: collect's run
    directory's), --set, --seed and --duration over the defaults."""
    file = args.config
    own_config = getattr(args, "own_config", None)
    if file is None and own_config is not None:
        file = own_config(args)
    return resolve(file, args.overrides, seed=args.seed, duration_s=args.duration)


def cmd_sim(args: argparse.Namespace) -> int:
    from wiremote.analysis.summary import format_table, sim_summary
    from wiremote.runs.lock import lock_run_directory, shown
    from wiremote.runs.writer import write_sim_run
    from wiremote.sim.simulator import simulate

    config = load_config(args)
    lock = None
    if args.out:  # claimed before simulating: a directory in use or unwritable is said at once
        lock = lock_run_directory(args.out, "sim", fresh=True, force=args.force)
    try:
        # The run's records are no cycles and live until the process ends: the cyclic collector
        # stays off while they are made and then leaves them be (it would scan them all once more).
        gc.disable()
        result = simulate(config, keep_events=True, wall_clock=time.perf_counter)
        gc.freeze()
        gc.enable()
        _last_run[:] = [result]
        summary = sim_summary(result)
        if lock is not None:
            try:
                write_sim_run(args.out, result, summary)
            except OSError as e:  # a full disk, a read-only directory: what was written is removed
                where = f" ({shown(e.filename)})" if e.filename else ""
                why = e.strerror or str(e)
                print(f"wiremote sim: cannot write {shown(args.out)}: {why}{where}", file=sys.stderr)
                return EXIT_FAILED
    finally:
        if lock is not None:
            lock.release()
    if args.json:
        print(json_text(summary))
    else:
        print(format_table(summary))
        if args.out:
            print(f"run directory      {args.out}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from wiremote.services.run import run
    from wiremote.wire.keys import KeyMissing, load_key

    config = load_config(args)
    metrics_base_port = getattr(args, "metrics_base_port", None)
    if metrics_base_port is not None:
        from netem.metrics import MISSING, available

        if not available():
            print(f"wiremote run: --metrics-base-port: {MISSING}", file=sys.stderr)
            return EXIT_USAGE
    if os.environ.get("WIREMOTE_KEY_FILE") or os.environ.get("WIREMOTE_KEY"):
        # The key the nodes will be given, checked here so that a bad one is one line, not
        # three nodes failing to start; without one, `run` makes a fresh random key.
        try:
            key = load_key(None, os.environ, insecure=False)
            if b"\0" in key or not _is_utf8(key):  # `run` hands the key to its nodes as text
                raise KeyMissing("key file: binary content, expected the key as text (e.g. 64 hex digits)")
        except KeyMissing as e:
            print(f"wiremote run: {e}", file=sys.stderr)
            return EXIT_USAGE
    control_token = None
    if args.control_token_file is not None:  # read before the run: a bad file is one line, no run
        from netem.cli import read_control_token

        try:
            control_token = read_control_token(args.control_token_file)
        except ValueError as e:
            print(f"wiremote run: --control-token-file: {e}", file=sys.stderr)
            return EXIT_USAGE
    return run(
        config,
        args.out,
        args.json,
        metrics_base_port,
        foxglove=args.foxglove,
        force=args.force,
        control_token=control_token,
    )


def _is_utf8(data: bytes) -> bool:
    try:
        data.decode()
    except UnicodeDecodeError:
        return False
    return True


def _with_config(main):
    """A service's entry point, main(args, config), as a command: the CLI resolves the config."""

    def command(args: argparse.Namespace) -> int:
        return main(args, load_config(args))

    return command


def _holding(name: str, dest: str, main):
    """A command that writes the directory `args.<dest>`, as one that holds its lock (wiremote.runs.lock)
    while it runs: a second writer of that directory is refused (one line, exit status 2)."""

    def command(args: argparse.Namespace, config: Config) -> int:
        from wiremote.runs.lock import lock_run_directory

        with lock_run_directory(getattr(args, dest), name):
            return main(args, config)

    return command


def _register_services(subparsers) -> None:
    from netem.cli import MIN_CONTROL_TOKEN_CHARS
    from wiremote.services import camera, controller, robot, soak, stack
    from wiremote.services.live import add_foxglove_option

    run = subparsers.add_parser(
        "run",
        help="the whole system in real time on this machine",
        description="Start camera, controller and robot as separate processes, with an impairment proxy "
        "on the camera-controller and controller-robot links (profiles from the config), real UDP on "
        "127.0.0.1, for --duration; gather every node's log into the run directory (--out, default a "
        "fresh directory under runs/) and print the metrics. A random key is generated unless "
        "WIREMOTE_KEY or WIREMOTE_KEY_FILE is set. Ctrl-C or SIGTERM stop everything cleanly: what was "
        "logged is kept and summarised, result.json records the run as interrupted, and the exit status "
        "is 128 + the signal's number (130, 143).",
    )
    add_run_options(run)
    run.add_argument(
        "--metrics-base-port",
        type=bounded_int(0, 65535 - 4),
        default=None,
        metavar="PORT",
        help="serve Prometheus /metrics on 127.0.0.1: camera, controller, robot, then the two proxies "
        "(on their control port, with the run's control token) on PORT..PORT+4; 0: any free ports. "
        "Each URL is printed on stderr and recorded in run.json",
    )
    run.add_argument(
        "--control-token-file",
        default=None,
        metavar="FILE",
        help="the proxies' control API token (their /metrics need it too), read from FILE (at least "
        f"{MIN_CONTROL_TOKEN_CHARS} visible ASCII characters) instead of a fresh one, so that a "
        "scrape config can name FILE before the run; the run directory's control.token holds a copy",
    )
    add_foxglove_option(run)
    add_force_option(run)
    run.set_defaults(func=cmd_run)
    for module in (camera, controller, robot, soak):
        module.register(subparsers, add_run_options)
    stack.register(subparsers, add_run_options, add_config_options)
    collect = subparsers.choices["collect"]
    collect.set_defaults(func=_holding("collect", "run_dir", collect.get_default("func")))
    for name in ("camera", "controller", "robot", "link", "collect", "soak"):
        parser = subparsers.choices[name]
        parser.set_defaults(func=_with_config(parser.get_default("func")))
    for action in subparsers.choices["collect"]._actions:
        if action.dest == "run_dir":  # waited on for the nodes' stats: a file would wait forever
            action.type = out_dir


class _VersionAction(argparse._VersionAction):
    """`--version`, its text looked up only when asked: the package metadata takes ~16 ms to
    read, which every other command (a `sim` of a few seconds among them) would pay at start."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        self.version = f"%(prog)s {version()}"
        super().__call__(parser, namespace, values, option_string)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser, every command in it; `only="sim"`: that command alone, whose
    start then imports none of the other commands' modules (asyncio, the proxy, the services,
    the sweep and the figures), which would cost a short simulation more than its loop."""
    parser = argparse.ArgumentParser(
        prog="wiremote",
        description="Where to place the control of a camera-observed robot reached over a wireless link: "
        "the networked prototype, its impairment proxy and a deterministic simulator.",
    )
    parser.add_argument("--version", action=_VersionAction)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sim = subparsers.add_parser(
        "sim",
        help="simulate a run in virtual time",
        description="Run camera, controller and robot in virtual time through the netem link models. "
        "Deterministic for a seed; far faster than real time.",
    )
    add_run_options(sim)
    add_force_option(sim)
    sim.set_defaults(func=cmd_sim)
    if only != "sim":
        from netem.cli import register as register_netem_commands
        from wiremote.cli import map, report, sweep

        _register_services(subparsers)
        register_netem_commands(subparsers)
        sweep.register(subparsers)
        map.register(subparsers)
        report.register(subparsers)
    one_line_errors(parser)
    for sub in subparsers.choices.values():
        bound_numbers(sub)
    return parser


def complete(parser: argparse.ArgumentParser) -> None:
    """Answer the shell's completion request and exit, if this process is one and argcomplete is installed.

    argcomplete's shell hook sets `_ARGCOMPLETE`; without it, nothing is imported, so a normal start
    pays nothing for completion (`pip install 'wiremote[completion]'`).
    """
    if "_ARGCOMPLETE" not in os.environ:
        return
    try:
        import argcomplete
    except ImportError:  # a hook left from an install with the extra: run the command as typed
        return
    argcomplete.autocomplete(parser)


# A command whose reader went away (`wiremote sim --json | head -c 10`) ends as `head`'s other
# writers do, quietly with 128 + SIGPIPE, never with a traceback.
EXIT_BROKEN_PIPE = 128 + 13


def main(argv: list[str] | None = None) -> int:
    """The command line: parse `argv` (sys.argv's without it), run the command, its exit status."""
    try:
        try:
            return _main(argv)
        finally:  # what is still buffered goes now, while a closed pipe can be caught here
            sys.stdout.flush()
    except BrokenPipeError:
        _drop_stdout()
        return EXIT_BROKEN_PIPE


def _drop_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush of what the closed pipe
    refused does not complain at exit (Python's docs, "Note on SIGPIPE")."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (a test's capture)
        pass


def _main(argv: list[str] | None) -> int:
    words = sys.argv[1:] if argv is None else argv
    completing = argv is None and "_ARGCOMPLETE" in os.environ  # completion needs every command
    parser = build_parser("sim" if words[:1] == ["sim"] and not completing else None)
    if argv is None:  # a shell's completion request comes through the environment, for sys.argv
        complete(parser)
    args = parser.parse_args(argv)
    try:
        if getattr(args, "print_config", False):
            if getattr(args, "config_format", "toml") == "json-schema":
                print(json_text(json_schema(), indent=2))
            else:
                # as resolved from --config/--set: the reverse links show what they copy
                print(default_toml(load_config(args)), end="")
            return 0
        return args.func(args)
    except ConfigError as e:
        print(f"wiremote: config: {e}", file=sys.stderr)
        return EXIT_USAGE
    except DirectoryRefused as e:  # every writer's lock (wiremote.runs.lock): one line, 2 or 1
        print(e.line, file=sys.stderr)
        return e.status
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
