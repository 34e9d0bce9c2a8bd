"""Command-line entry points of the netem package: `proxy`, `echo`, `measure`.

`register(subparsers)` adds them to the `wiremote` command; `python -m netem` runs
the proxy alone.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Coroutine
from pathlib import Path
from types import FrameType
from typing import Any

from netem.argtypes import EXIT_USAGE, bounded_float, bounded_int, check_address, one_line_errors
from netem.measure import MAX_PROBE_BYTES, MAX_RATE_HZ, MIN_PROBE_BYTES, MIN_RATE_HZ
from netem.profile import ProfileError, parse_profile, propagation
from netem.proxy import MAX_UDP_PAYLOAD_BYTES, Address, ProxyConfig, UdpProxy
from netem.scheduler import DEFAULT_SPIN_NS
from netem.traces import TraceError, read_bounded_text

# Bounds of the command-line numbers, checked where they are parsed.
MAX_SEED = 2**63  # exclusive: numpy's SeedSequence takes any int >= 0, the config keeps int64
MAX_CLIENTS = 65_536  # each mapping is a socket
MAX_IDLE_TIMEOUT_S = 7 * 86_400.0
MAX_DURATION_S = 86_400.0
MAX_SPIN_US = 1_000_000
MAX_BUSY_POLL_US = 10_000_000  # 10 s: beyond that the proxy would never sleep between bursts
MAX_ECHO_DATAGRAM_BYTES = MAX_UDP_PAYLOAD_BYTES - 8  # room for the stamp
MAX_MEASURE_WAIT_S = 60.0
MIN_CONTROL_TOKEN_CHARS = 16

PROXY_DESCRIPTION = """\
A userspace UDP impairment proxy with Linux netem's syntax.

Clients send to --listen; each client source address gets its own socket
towards --upstream (a NAT mapping), and the upstream's replies go back to that
client. "up" is client -> upstream, impaired by --netem; "down" is upstream ->
client, impaired by --netem-down, which defaults to the propagation of --netem
(as for link profiles in the config: an unstated reverse direction takes its
delay, jitter, distribution, trace, loss, duplicate, corrupt, reorder and order,
never its queue: rate, service, limit, slot; pass --netem-down "" for an
unimpaired return path). Each direction is one link shared by all clients;
with --shared-medium both directions' `service` stages queue at one server. Packets are released by a
dedicated thread that sleeps until shortly before each due time and spins the
rest (--spin-us), so releases are precise to tens of microseconds; each begins
early by a lead learnt from the kernel's transmit stamps, so that the median copy
crosses the interface at its due time (netem/SEMANTICS.md). --busy-poll-us keeps
polling after each datagram instead of sleeping: less latency, a busy core.

Datagrams longer than --max-datagram are dropped and counted. A new client
beyond --max-clients takes the place of the idlest mapping (counted in
evicted_mappings). Mappings idle (no traffic either way) for --idle-timeout
seconds are closed.

With --control H:P (loopback by default: ":8474" is 127.0.0.1:8474), an HTTP/JSON
API; --control-token-file FILE makes every request need "Authorization: Bearer
TOKEN" (401 otherwise), and is required for a non-loopback --control:
  GET /profile, PUT /profile/up|down {"netem": "..."} (400 and no change if it
  does not parse), GET /stats, POST /reset (zero statistics, restore the
  startup profiles and seeds); GET /metrics (Prometheus text format, with
  prometheus-client installed; the token applies to it too); and a
  Toxiproxy-compatible API (/version, /proxies, /proxies/NAME/toxics, /populate;
  see netem/TOXIPROXY.md). With --control and neither --listen nor --upstream,
  the proxy starts with no link and hosts up to 64 created through /proxies.
  The API is for programs: a browser's request (Origin, Sec-Fetch-Site, a
  "Mozilla/" User-Agent) or one to another Host gets 403, a body declared other
  than application/json 415 (unless it carries the token); netem/SEMANTICS.md.
SIGINT/SIGTERM stop the proxy and print a statistics summary on stderr.
"""

PROFILE_EPILOG = """\
profile examples: "delay 20ms", "delay 20ms 5ms order fifo", "delay 10ms loss 1%",
"" (no impairment). The full grammar is netem's (see `man tc-netem`).
"""


def _address(text: str) -> Address:
    try:
        check_address(text)
        return Address.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_positive_float = bounded_float(0.0, MAX_DURATION_S)


def read_control_token(path: str) -> str:
    """The bearer token in file `path` (surrounding whitespace stripped); ValueError with one line."""
    text = read_bounded_text(path, max_bytes=4096).strip()
    if len(text) < MIN_CONTROL_TOKEN_CHARS or not all("!" <= c <= "~" for c in text):
        raise ValueError(
            f"{path}: a control token is at least {MIN_CONTROL_TOKEN_CHARS} visible ASCII "
            "characters, no spaces"
        )
    return text


def control_token(address: Address | None, token_file: str | None) -> str | None:
    """The control API's token; ValueError when a non-loopback address has none."""
    from netem.control import is_loopback

    token = None if token_file is None else read_control_token(token_file)
    if address is not None and token is None and not is_loopback(address.host):
        raise ValueError(
            f"--control {address} is not loopback: give --control-token-file FILE to expose the API"
        )
    return token


def add_proxy_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the proxy's options (addresses, profiles, seed, limits, control API) to a parser."""
    parser.add_argument(
        "--listen",
        type=_address,
        default=None,
        metavar="H:P",
        help="address the clients send to (port 0: any free port); without --listen and --upstream, "
        "the proxy starts with no link and hosts those created through --control's Toxiproxy API",
    )
    parser.add_argument(
        "--upstream",
        type=_address,
        default=None,
        metavar="H:P",
        help="address the datagrams are forwarded to",
    )
    parser.add_argument(
        "--name",
        default="proxy",
        metavar="NAME",
        help="the link's name in the Toxiproxy API and the metrics' `proxy` label (default proxy)",
    )
    parser.add_argument(
        "--netem",
        default="",
        metavar="PROFILE",
        help='profile of the up direction (client -> upstream); default "" (none)',
    )
    parser.add_argument(
        "--netem-down",
        default=None,
        metavar="PROFILE",
        help="profile of the down direction (upstream -> client); default: the propagation of "
        "--netem, never its queue (with --shared-medium, its service too)",
    )
    parser.add_argument(
        "--shared-medium",
        action="store_true",
        help="a half-duplex medium: both directions queue at one server, each packet for its own "
        "direction's `service` time (both profiles need a service)",
    )
    parser.add_argument(
        "--control",
        type=_address,
        default=None,
        metavar="H:P",
        help="serve the HTTP/JSON control API here (e.g. 127.0.0.1:8474)",
    )
    parser.add_argument(
        "--control-token-file",
        default=None,
        metavar="FILE",
        help="require `Authorization: Bearer TOKEN` on every control request, TOKEN this file's "
        f"content (at least {MIN_CONTROL_TOKEN_CHARS} visible ASCII characters); required when "
        "--control is not a loopback address",
    )
    parser.add_argument(
        "--seed",
        type=bounded_int(0, MAX_SEED - 1),
        default=0,
        help="seed of the impairment draws (a profile's own `seed N` wins)",
    )
    parser.add_argument(
        "--max-datagram",
        type=bounded_int(1, MAX_UDP_PAYLOAD_BYTES),
        default=MAX_UDP_PAYLOAD_BYTES,
        metavar="BYTES",
        help=f"longest datagram forwarded; longer ones are dropped and counted "
        f"(default {MAX_UDP_PAYLOAD_BYTES}, the IPv4 UDP maximum)",
    )
    parser.add_argument(
        "--idle-timeout",
        type=bounded_float(0.0, MAX_IDLE_TIMEOUT_S),
        default=60.0,
        metavar="S",
        help="close a client's mapping after this long without traffic (default 60)",
    )
    parser.add_argument(
        "--max-clients",
        type=bounded_int(1, MAX_CLIENTS),
        default=4096,
        metavar="N",
        help="most concurrent client mappings (default 4096)",
    )
    parser.add_argument(
        "--spin-us",
        type=bounded_int(0, MAX_SPIN_US),
        default=DEFAULT_SPIN_NS // 1000,
        metavar="US",
        help="busy-wait this long before each release for precision "
        f"(default {DEFAULT_SPIN_NS // 1000}; 0 saves CPU, costs precision)",
    )
    parser.add_argument(
        "--busy-poll-us",
        type=bounded_int(0, MAX_BUSY_POLL_US),
        default=0,
        metavar="US",
        help="after each datagram, poll the sockets this long instead of sleeping (default 0: "
        "sleep; a value above the gap between datagrams keeps a core busy while traffic flows "
        "and spares each datagram its reading thread's wake-up, tens of µs on a virtual "
        "machine; for a host with a core to spare)",
    )
    parser.add_argument(
        "--log-level",
        default="warning",
        choices=["debug", "info", "warning", "error"],
        help="default warning",
    )


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add netem's commands to a parent parser's subcommands."""
    fmt = argparse.RawDescriptionHelpFormatter
    proxy = subparsers.add_parser(
        "proxy",
        help="the UDP impairment proxy (netem syntax)",
        description=PROXY_DESCRIPTION,
        epilog=PROFILE_EPILOG,
        formatter_class=fmt,
    )
    add_proxy_arguments(proxy)
    proxy.set_defaults(func=run_proxy_command, prog=proxy.prog)
    one_line_errors(proxy)

    echo = subparsers.add_parser(
        "echo",
        help="a UDP reflector (pairs with `measure`)",
        formatter_class=fmt,
        description="Send every datagram received on --listen back to its source.\n"
        "With --stamp, append the receive time (8 bytes, big-endian ns of this host's\n"
        "monotonic clock). Runs until SIGINT/SIGTERM or --duration, then prints counts.",
    )
    echo.add_argument("--listen", type=_address, required=True, metavar="H:P")
    echo.add_argument("--stamp", action="store_true", help="append the receive time")
    echo.add_argument(
        "--duration",
        type=_positive_float,
        default=None,
        metavar="S",
        help="stop after this many seconds (default: run until stopped)",
    )
    echo.add_argument(
        "--max-datagram",
        type=bounded_int(1, MAX_ECHO_DATAGRAM_BYTES),
        default=MAX_ECHO_DATAGRAM_BYTES,
        metavar="BYTES",
        help="drop longer datagrams (default 65499, room for the stamp)",
    )
    echo.set_defaults(func=run_echo_command, prog=echo.prog)
    one_line_errors(echo)

    measure = subparsers.add_parser(
        "measure",
        help="probe a UDP echo peer and record a delay trace",
        formatter_class=fmt,
        description="Send sequence-numbered, timestamped probes at --rate for --duration to\n"
        "--peer (a `wiremote echo`, directly or through a proxy), match the echoes and\n"
        "record each round-trip time on this host's clock.\n\n"
        "--out writes a CSV with the header `t_s,delay_ms`: t_s is the probe's send\n"
        "time from the first probe, delay_ms the ONE-WAY delay estimated as RTT/2.\n"
        "Lost probes have no row. The file replays with the profile `trace FILE`.\n"
        "Prints one summary line: sent, received, lost, one-way p50/p99.\n"
        "Bounded: rate x duration probes, then at most --wait seconds for late echoes.",
    )
    measure.add_argument("--peer", type=_address, required=True, metavar="H:P")
    measure.add_argument(
        "--rate",
        type=bounded_float(MIN_RATE_HZ, MAX_RATE_HZ, low_open=False),
        default=100.0,
        metavar="HZ",
        help=f"probes per second, {MIN_RATE_HZ:g} to {MAX_RATE_HZ} (default 100)",
    )
    measure.add_argument(
        "--duration",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="seconds of probing (default 10)",
    )
    measure.add_argument(
        "--size",
        type=bounded_int(MIN_PROBE_BYTES, MAX_PROBE_BYTES),
        default=64,
        metavar="BYTES",
        help=f"probe size, at least {MIN_PROBE_BYTES} (default 64)",
    )
    measure.add_argument(
        "--wait",
        type=bounded_float(0.0, MAX_MEASURE_WAIT_S, low_open=False),
        default=1.0,
        metavar="S",
        help="wait this long for late echoes after the last probe (default 1)",
    )
    measure.add_argument(
        "--out", type=Path, default=None, metavar="FILE", help="write the t_s,delay_ms trace here"
    )
    measure.set_defaults(func=run_measure_command, prog=measure.prog)
    one_line_errors(measure)


# -- proxy ----------------------------------------------------------------------


def proxy_config_from_args(args: argparse.Namespace) -> ProxyConfig:
    """Raises ProfileError naming the token of a bad profile. Needs --listen and --upstream."""
    up = parse_profile(args.netem)
    if args.netem_down is None:
        down = propagation(up, keep_service=args.shared_medium)
    else:
        down = parse_profile(args.netem_down)
    return ProxyConfig(
        listen=args.listen,
        upstream=args.upstream,
        up_profile=up,
        down_profile=down,
        seed=args.seed,
        max_datagram_bytes=args.max_datagram,
        idle_timeout_s=args.idle_timeout,
        max_clients=args.max_clients,
        spin_ns=max(0, args.spin_us) * 1000,
        shared_medium=args.shared_medium,
        busy_poll_ns=args.busy_poll_us * 1000,
    )


def run_proxy_command(args: argparse.Namespace) -> int:
    """`proxy`: run the proxy until a signal; the exit status (2: a bad profile)."""
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    if (args.listen is None) != (args.upstream is None) or (args.listen is None and args.control is None):
        print(
            f"{_prog(args, 'proxy')}: give --listen and --upstream,"
            " or --control alone (a Toxiproxy-style server)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        config = None if args.listen is None else proxy_config_from_args(args)
    except ProfileError as exc:
        which = "--netem" if _fails(args.netem) else "--netem-down"
        print(f"{_prog(args, 'proxy')}: bad {which} profile: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if config is not None and config.shared_medium:
        for flag, profile in (("--netem", config.up_profile), ("--netem-down", config.down_profile)):
            if profile.service is None:
                print(f"{_prog(args, 'proxy')}: --shared-medium needs a service in {flag} (the server "
                      "both directions queue at), e.g. service exp 2ms", file=sys.stderr)  # fmt: skip
                return EXIT_USAGE
    try:
        token = control_token(args.control, args.control_token_file)
    except (ValueError, TraceError) as exc:
        print(f"{_prog(args, 'proxy')}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return run_loop(serve_proxy(config, args.control, token, args.name, args.seed))
    except KeyboardInterrupt:  # a second Ctrl-C while shutting down
        return 0
    except OSError as exc:  # e.g. the address is in use
        print(f"{_prog(args, 'proxy')}: {exc}", file=sys.stderr)
        return 1


def _fails(text: str) -> bool:
    try:
        parse_profile(text)
    except ProfileError:
        return True
    return False


async def serve_proxy(
    config: ProxyConfig | None,
    control: Address | None,
    token: str | None = None,
    name: str = "proxy",
    seed: int = 0,
) -> int:
    """Run until SIGINT/SIGTERM; print the ready line on stdout and a summary on stderr.

    `config` None: no startup link, only the control API (whose Toxiproxy routes add links)."""
    from netem.control import ControlServer

    proxy = None if config is None else UdpProxy(config)
    if proxy is not None:
        await proxy.start()
    server = None
    try:
        if control is not None:
            server = ControlServer(proxy, control, token, name=name, seed=seed)
            await server.start()
        if proxy is None:
            assert server is not None  # the command line asks for --control then
            print(f"proxy ready: control={server.bound_address} (no link: create them through /proxies)")
        else:
            assert config is not None
            ready = f"proxy ready: listen={proxy.listen_address} upstream={config.upstream}"
            if server is not None:
                ready += f" control={server.bound_address}"
            print(ready + f' up="{proxy.up.profile.text}" down="{proxy.down.profile.text}"', flush=True)
        await wait_for_signal()
    finally:
        if server is not None:
            await server.stop()
            if server.startup is not None:  # a disable/enable through the API replaces the startup proxy
                if server.startup.proxy is not proxy and server.startup.proxy is not None:
                    await server.startup.proxy.stop()
                proxy = server.startup.proxy or proxy
        if proxy is not None:
            summary = format_summary(proxy.stats())
            await proxy.stop()
            print(summary, file=sys.stderr, flush=True)
    return 0


def format_summary(stats: dict[str, Any]) -> str:
    """The proxy's statistics (`UdpProxy.stats()`) as a few human-readable lines."""
    lines = [f"proxy: {stats['uptime_s']:.1f} s, {stats['mappings']} mappings open"]
    for name in ("up", "down"):
        s = stats[name]
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(s["dropped"].items())) or "none"
        delay = s["delay_ms"]
        late = s["lateness_ms"]
        text = (
            f"  {name}: received {s['received']}, sent {s['sent']}, dropped {dropped}, "
            f"duplicated {s['duplicated']}, reordered {s['reordered']}, "
            f"corrupted {s['corrupted']}, late {s['late']}, queued {s['queue_depth']}"
        )
        if delay["p50"] is not None:
            text += (
                f"; delay p50 {delay['p50']:.3f} ms p99 {delay['p99']:.3f} ms; "
                f"lateness p99 {late['p99']:.3f} ms max {late['max']:.3f} ms"
            )
        lines.append(text)
    return "\n".join(lines)


async def wait_for_signal(duration_s: float | None = None) -> None:
    """Until SIGINT or SIGTERM, or duration_s (None: no limit), whichever comes first."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        if duration_s is None:
            await stop.wait()
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration_s)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def run_loop(coro: Coroutine[Any, Any, int]) -> int:
    """Run `coro` to its exit status on uvloop's event loop where it is installed, else asyncio's."""
    try:
        import uvloop
    except ImportError:  # uvloop is not on every platform; asyncio's loop works, less fast
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


# -- echo -----------------------------------------------------------------------


def run_echo_command(args: argparse.Namespace) -> int:
    """`echo`: reflect datagrams until a signal or `--duration`; the exit status."""
    try:
        return run_loop(_serve_echo(args))
    except OSError as exc:
        print(f"{_prog(args, 'echo')}: {exc}", file=sys.stderr)
        return 1


async def _serve_echo(args: argparse.Namespace) -> int:
    from netem.echo import start_echo

    transport, protocol = await start_echo(args.listen.host, args.listen.port, args.stamp, args.max_datagram)
    host, port = transport.get_extra_info("sockname")[:2]
    print(f"echo ready: listen={Address(host, port)}", flush=True)
    try:
        await wait_for_signal(args.duration)
    finally:
        transport.close()
        print(protocol.summary(), file=sys.stderr, flush=True)
    return 0


# -- measure --------------------------------------------------------------------


def run_measure_command(args: argparse.Namespace) -> int:
    """`measure`: probe an echo peer and print (and optionally write) the delays; the exit status."""
    from netem.measure import MeasureConfig, Prober

    try:
        config = MeasureConfig(
            peer=(args.peer.host, args.peer.port),
            rate_hz=args.rate,
            duration_s=args.duration,
            size_bytes=args.size,
            wait_s=args.wait,
        )
    except ValueError as exc:
        print(f"{_prog(args, 'measure')}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.out is not None and args.out.is_dir():
        print(f"{_prog(args, 'measure')}: --out {args.out} is a directory", file=sys.stderr)
        return EXIT_USAGE
    prober = Prober(config)

    def request_stop(signum: int, frame: FrameType | None) -> None:
        prober.stop_requested = True

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = prober.run()
    except OSError as exc:
        print(f"{_prog(args, 'measure')}: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if args.out is not None:
        try:
            rows = result.write_trace(args.out)
        except OSError as exc:  # /dev/full, a directory, a read-only place
            print(
                f"{_prog(args, 'measure')}: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr
            )
            return 1
        print(f"measure: wrote {rows} rows to {args.out}", file=sys.stderr)
    print(result.summary(), flush=True)
    return 0


def _prog(args: argparse.Namespace, command: str) -> str:
    """The command's name in its messages: as it was run (`wiremote proxy`, `netem`)."""
    return str(getattr(args, "prog", command))


# -- python -m netem -------------------------------------------------------------


def proxy_main(argv: list[str] | None = None) -> int:
    """`python -m netem`: the proxy alone, with the same options as `wiremote proxy`."""
    parser = argparse.ArgumentParser(
        prog="python -m netem",
        description=PROXY_DESCRIPTION,
        epilog=PROFILE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_proxy_arguments(parser)
    parser.set_defaults(prog="netem")
    one_line_errors(parser)
    return run_proxy_command(parser.parse_args(argv))
