"""The pieces a deployment on separate hosts or containers needs beyond the three services.

- `wiremote link LINK`: the impairment proxy of one link with its profiles taken from the
  configuration (`links.<LINK>` up, its reverse down), its upstream given by host name or
  address (looked up until it exists, as a compose service name only resolves once its
  container runs), an optional control API, a --duration after which it stops by itself, and
  its statistics written to the run directory (`link_<LINK>.stats.json`) when it stops.
- `wiremote collect RUN_DIR`: waits until camera, controller and robot have stopped (each
  writes `<node>.stats.json` last) and computes the run's metrics from their logs alone,
  as `wiremote run` does, into `RUN_DIR/result.json`. The measured window is the time the
  loop was closed: from the latest of the three nodes' first datagram sent to the earliest
  of their last, capped at `duration_s`.

Both read the hosts' shared monotonic clock through the logs only: containers on one host
share it, so the true one-way delays in the result are exact there. On separate hosts run
`collect` on the robot's run directory for deviation; the link delays then mix clocks.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

import tomli_w

from netem.cli import _run_loop, _wait_for_signal, control_token
from netem.profile import ProfileError, parse_profile
from netem.proxy import Address, ProxyConfig, UdpProxy
from services.base import address, resolve_udp
from services.run import realtime_summary
from wiremote.config.schema import Config
from wiremote.runs import layout
from wiremote.runs.reader import RunDirectoryError, closed_loop_window
from wiremote.runs.writer import json_text, write_facts, write_result
from wiremote.topology import FORWARD_LINKS, NODES, REVERSE_OF, proxy_seed

RESOLVE_TIMEOUT_S = 120.0
POLL_S = 0.5


# --- wiremote link ------------------------------------------------------------------------------


def link_main(args: argparse.Namespace, config: Config) -> int:
    forward, reverse = args.link, REVERSE_OF[args.link]
    try:
        up, down = parse_profile(config.link(forward)), parse_profile(config.link(reverse))
    except ProfileError as e:  # the config validated them already; a trace file may be missing here
        print(f"wiremote link: bad profile: {e}", file=sys.stderr)
        return 2
    try:
        token = control_token(args.control, args.control_token_file)
    except ValueError as e:  # a TraceError (unreadable token file) is a ValueError too
        print(f"wiremote link: {e}", file=sys.stderr)
        return 2
    try:
        return _run_loop(_serve_link(args, config, up, down, token))
    except TimeoutError:
        print(f"wiremote link: cannot resolve {args.upstream}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"wiremote link: {e}", file=sys.stderr)
        return 1


async def _serve_link(args, config: Config, up, down, token: str | None = None) -> int:
    from netem.control import ControlServer

    started = time.monotonic()
    host, port = await asyncio.wait_for(
        resolve_udp(args.upstream.host, args.upstream.port), RESOLVE_TIMEOUT_S
    )
    proxy = UdpProxy(
        ProxyConfig(
            listen=args.listen,
            upstream=Address(host, port),
            up_profile=up,
            down_profile=down,
            seed=proxy_seed(config["seed"], args.link),
            shared_medium=config[f"links.{args.link}_medium"] == "shared",
        )
    )
    await proxy.start()
    server = None
    try:
        if args.control is not None:
            server = ControlServer(proxy, args.control, token, name=args.link)
            await server.start()
        control = f" control={server.bound_address}" if server else ""
        print(
            f"link {args.link} ready: listen={proxy.listen_address} upstream={host}:{port}{control}",
            flush=True,
        )
        remaining = None if args.duration is None else max(0.0, args.duration - (time.monotonic() - started))
        await _wait_for_signal(remaining)
    finally:
        if server is not None:
            await server.stop()
        stats = proxy.stats()
        await proxy.stop()
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / f"link_{args.link}.stats.json").write_text(json_text(stats, indent=2) + "\n")
    return 0


# --- wiremote collect ---------------------------------------------------------------------------


def wait_for_nodes(out: Path, since: float, timeout_s: float) -> list[str]:
    """Wait until each node has written its stats (it does so last, when it stops); the missing ones."""
    deadline = time.monotonic() + timeout_s
    while True:
        missing = [
            n
            for n in NODES
            if not (stats := out / layout.stats_file(n)).exists() or stats.stat().st_mtime < since
        ]
        if not missing or time.monotonic() > deadline:
            return missing
        time.sleep(POLL_S)


def collect_main(args: argparse.Namespace, config: Config) -> int:
    from wiremote.analysis.summary import format_table

    out = Path(args.run_dir)
    started = time.time() - args.since_s
    missing = wait_for_nodes(out, started, args.timeout)
    if missing:
        print(
            f"wiremote collect: no stats from {', '.join(missing)} after {args.timeout:.0f} s",
            file=sys.stderr,
        )
        return 1
    try:
        go, end = closed_loop_window(out, config)
        (out / layout.CONFIG).write_text(tomli_w.dumps(config.as_tree()))
        measured_s = (end - go) * 1e-9
        write_facts(out, fresh=True, mode="realtime", measured_s=measured_s)
        summary = realtime_summary(config, out, go, end, measured_s)
    except RunDirectoryError as e:  # the nodes' logs, read bounded: one line naming the file
        print(f"wiremote collect: {e}", file=sys.stderr)
        return 1
    write_result(out, summary)
    if args.json:
        print(json_text(summary))
    else:
        print(format_table(summary))
        print(f"run directory      {out}")
    return 0


# --- registration -------------------------------------------------------------------------------


def register(subparsers, add_run_options) -> None:
    p = subparsers.add_parser(
        "link",
        help="the impairment proxy of one link, its profiles from the config (for separate hosts)",
        description="Forward UDP from --listen to --upstream through the profile of links.LINK "
        "(and back through its reverse), as `wiremote run` places on each link. The upstream may be "
        "a host or compose service name: it is looked up until it resolves.",
    )
    p.add_argument("link", choices=sorted(FORWARD_LINKS), help="which link this proxy carries")
    add_run_options(p)
    p.add_argument("--listen", type=address, required=True, metavar="H:P", help="where the sender sends")
    p.add_argument("--upstream", type=address, required=True, metavar="H:P", help="the receiver")
    p.add_argument("--control", type=address, default=None, metavar="H:P", help="serve the control API here")
    p.add_argument(
        "--control-token-file",
        default=None,
        metavar="FILE",
        help="the control API's bearer token (required when --control is not a loopback address)",
    )
    p.set_defaults(func=link_main)

    c = subparsers.add_parser(
        "collect",
        help="the metrics of a run whose services ran separately (compose), from their logs",
        description="Wait until camera, controller and robot have written their stats into RUN_DIR, "
        "then compute the run's metrics from the logs into RUN_DIR/result.json and print them.",
    )
    c.add_argument("run_dir", metavar="RUN_DIR")
    add_run_options(c)
    c.add_argument(
        "--timeout", type=float, default=3600.0, metavar="S", help="give up waiting after this (default 3600)"
    )
    c.add_argument(
        "--since-s",
        type=float,
        default=60.0,
        metavar="S",
        help="stats files older than this many seconds before the start are a previous run's (default 60)",
    )
    c.set_defaults(func=collect_main)
