"""What the three services share: the clock, the UDP endpoint, the timer, the run logs.

A service is a thin shell around one node's wire endpoint (wiremote.wire.endpoint:
the sans-IO node and its codec), in the manner of aioquic's asyncio protocol
around its QuicConnection: it feeds the endpoint datagrams with their arrival
time and timer firings, and moves its datagrams to the socket and its events to
the log. It makes no decision of its own: the checks on what arrives and the
peers' addresses are the endpoint's, as in the simulator.

- Clock: the host's monotonic clock seen through an injected offset and drift
  (`clocks.<node>.offset_s/drift_ppm`), so that nothing can rely on the nodes
  sharing a clock. Timestamps given to the node and put on the wire are this clock.
- Peers are known by the authenticated sender name in each datagram, not by
  source address (datagrams cross NAT-ing proxies). A peer's address is the one
  given on the command line, replaced by the source of its latest authenticated
  datagram, as WireGuard does: replies then take the path the peer's traffic came by.
- Nothing received can raise out of `datagram_received`: rejected datagrams are
  counted by reason, written to the node's Rejected log and (rate-limited) to stderr.
- Logs: one CSV per record type in the run directory, flushed every 100 ms in
  whole lines, so a killed process leaves every flushed record readable. A log
  that cannot be written (a full disk, an unwritable directory) stops all
  logging, says so on one stderr line and stops the service with exit status 1:
  a run whose records are incomplete must not look like a finished one.
- Rejected datagrams are all counted (the codec's `rejected`, the service's
  `counts`), but at most REJECT_LOG_PER_S a second and REJECT_LOG_CAP in all are
  written to `<node>.Rejected.csv`; the rest are counted in `rejected_unlogged`
  (stats), which the summary adds back.
- The run directory is held with a lock file per node (`.<node>.lock`, flock):
  a second process of the same node on one directory is refused.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fcntl
import ipaddress
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

from netem.argtypes import bounded_int, one_line_errors
from netem.proxy import Address, RateLimitedLog
from wiremote.config.schema import Config
from wiremote.nodes import events as ev
from wiremote.nodes.clock import ClockSpec
from wiremote.nodes.events import Event
from wiremote.runs import layout
from wiremote.runs.layout import RX_COLUMNS, TX_COLUMNS
from wiremote.runs.writer import CsvLog, LogWriteError
from wiremote.services.args import address
from wiremote.wire.codec import REASONS, Codec
from wiremote.wire.endpoint import Endpoint
from wiremote.wire.keys import KeyMissing, load_key

log = logging.getLogger("wiremote.services")

FLUSH_INTERVAL_S = 0.1
SOCKET_BUFFER_BYTES = 1 << 20
SPIN_BELOW_NS = 300_000  # a loop timer this close to its deadline finishes by spinning
EXIT_USAGE = 2
RESOLVE_RETRY_S = 0.2  # a peer given by name (compose service, host name) is looked up until found
EXIT_FAILED = 1
# Rejected.csv under a flood: every rejection is counted, at most this many a second and in all logged.
REJECT_LOG_PER_S = 100
REJECT_LOG_CAP = 10_000
# What an epoch may be: the wire carries it as a non-negative int64.
MAX_EPOCH = (1 << 63) - 1
MAX_SPIN_US = 1_000_000


class ServiceClock:
    """local = offset + (1 + drift)·monotonic, integer ns (wiremote.clock.ClockSpec)."""

    def __init__(self, spec: ClockSpec):
        self.spec = spec

    def now_ns(self) -> int:
        return self.spec.local_ns(time.monotonic_ns())

    def true_ns(self) -> int:
        """The host's monotonic clock: the world's time (the robot integrates it, the camera
        extrapolates on it). The shells read it here, so that a test can drive them on a fake."""
        return time.monotonic_ns()

    def local_of(self, true_ns: int) -> int:
        return self.spec.local_ns(true_ns)

    def true_deadline_ns(self, local_ns: int) -> int:
        """The first monotonic time at which this clock reads at least local_ns."""
        t = self.spec.true_ns(local_ns)
        for _ in range(4):  # float rounding: at most a few ns off
            if self.spec.local_ns(t) >= local_ns:
                break
            t += 1
        return t


class RunLogs:
    """The node's CSV logs; safe to write from the loop and the robot's tick thread.

    The first write that fails stops every log of the node (`failed` says why) and calls
    `on_failure(message)` once; later rows are dropped. OSError from the constructor: the
    directory cannot be made."""

    def __init__(self, directory: Path | None, node: str):
        self.directory = directory
        self.node = node
        self.lock = threading.Lock()
        self._logs: dict[str, CsvLog] = {}
        self.live: Any = None  # a wiremote.services.live.LiveView that also gets every row (--foxglove)
        self.failed: str | None = None
        self.on_failure: Callable[[str], object] = lambda message: None
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)

    def _fail(self, e: OSError) -> None:
        if self.failed is None:
            self.failed = str(e) if isinstance(e, LogWriteError) else f"cannot write logs: {e}"
            self.on_failure(self.failed)

    def write(self, table: str, columns: tuple[str, ...], row, file_name: str | None = None) -> None:
        """One row of the node's table (`<node>.<table>.csv`, or `file_name` in the run directory)."""
        if self.live is not None:
            self.live.row(self.node, table, dict(zip(columns, row, strict=True)))
        if self.directory is None or self.failed is not None:
            return
        with self.lock:
            try:
                csv = self._logs.get(table)
                if csv is None:
                    path = self.directory / (file_name or layout.node_file(self.node, table))
                    csv = self._logs[table] = CsvLog(path, columns, 4096)
                csv.write(row)
            except OSError as e:
                self._fail(e)

    def event(self, event) -> None:
        self.write(type(event).__name__, event._fields, event)

    def flush(self) -> None:
        with self.lock:
            for csv in self._logs.values():
                try:
                    csv.flush()
                except OSError as e:
                    self._fail(e)

    def close(self) -> None:
        with self.lock:
            for csv in self._logs.values():
                try:
                    csv.close()
                except OSError as e:
                    self._fail(e)
            self._logs.clear()


def lock_directory(directory: Path, name: str) -> int:
    """Hold `directory/.<name>.lock` (flock, exclusive) for the life of the process; its fd.

    OSError with one line if another process holds it (the directory is in use)."""
    path = directory / f".{name}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OSError(f"{directory} is in use by another {name} process ({path.name} is locked)") from None
    return fd


class DatagramReceiver(asyncio.DatagramProtocol):
    """A service's socket: each datagram to `receive(data, addr)` (the service's `on_datagram`, or
    the camera's `on_truth`). What a peer sends is refused by the endpoint's checks, counted by
    reason; an exception beyond those is a bug of the node or the endpoint, whose state may now
    be half changed: it is counted and stops the service loudly (exit status 1, named by `run`),
    never a process that goes on half alive."""

    def __init__(self, service: Service, receive: Callable[[bytes, Any], None]):
        self.service = service
        self.receive = receive

    def datagram_received(self, data: bytes, addr) -> None:
        try:
            self.receive(data, addr)
        except Exception as e:
            self.service.count_internal(e)
            self.service.fail(f"internal error handling a datagram from {addr}: {e!r}"[:300])

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable: the peer (or its proxy) is not up. Not a datagram.
        self.service.events_log.warning("icmp_error", "%s", exc)


class Service:
    """A node on a UDP socket. Subclasses say how timers fire (`on_timer`)."""

    name = "node"
    metrics = None  # a ServiceMetrics with --metrics (wiremote.services.metrics)

    def __init__(
        self,
        node,
        config: Config,
        codec: Codec,
        clock: ServiceClock,
        listen: Address,
        peers: dict[str, Address | None],
        logs: RunLogs,
    ):
        self.node = node
        self.config = config
        self.endpoint = Endpoint(node, codec, {n: (a.host, a.port) for n, a in peers.items() if a})
        self.codec = codec
        self.clock = clock
        self.listen = listen
        # The endpoint's: a peer's given address, then the source of its latest accepted datagram.
        self.addresses: dict[str, Any] = self.endpoint.addresses
        self.logs = logs
        self.lock = threading.RLock()  # the node: loop thread and (robot) tick thread
        self.counts: Counter[str] = Counter()
        self.events_log = RateLimitedLog(log)
        self.sock: socket.socket | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = asyncio.Event()
        self.exit_status = 0
        self.rejected_unlogged: Counter[str] = Counter()
        self._reject_second = -1
        self._reject_logged_in_second = 0
        self._reject_logged = 0

    # --- lifecycle ----------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        loop = self._loop
        self.logs.on_failure = lambda message: loop.call_soon_threadsafe(self.fail, message)
        self.sock = bind_udp(self.listen)
        self._transport, _ = await self._loop.create_datagram_endpoint(
            lambda: DatagramReceiver(self, self.on_datagram), sock=self.sock
        )
        self._flusher = asyncio.create_task(self._flush_periodically())
        # Peers given by name are resolved once, in the background (the peer's host or container
        # may not exist yet); until then sends to them count as no_route.
        self._resolving = [
            asyncio.create_task(self._resolve_peer(peer, *self.addresses.pop(peer)))
            for peer in [p for p, (host, _) in self.addresses.items() if not is_ip(host)]
        ]
        self.arm_timer()

    async def _resolve_peer(self, peer: str, host: str, port: int) -> None:
        assert self.sock is not None  # bound by start, which starts this task
        resolved = await resolve_udp(host, port, self.sock.family)
        self.addresses.setdefault(peer, resolved)  # an address learned meanwhile wins

    @property
    def bound(self) -> Address:
        if self.sock is None:
            raise RuntimeError(f"{self.name} is not started")
        host, port = self.sock.getsockname()[:2]
        return Address(host, port)

    def ready_line(self) -> str:
        return f"{self.name} ready: listen={self.bound}"

    async def stop(self) -> None:
        for task in getattr(self, "_resolving", ()):
            task.cancel()
        if self._timer is not None:
            self._timer.cancel()
        self._flusher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._flusher
        if self._transport is not None:
            self._transport.close()
        self.write_stats()
        if self.metrics is not None and self.logs.directory is not None:  # the run's last values
            path = self.logs.directory / f"{self.name}.metrics.prom"
            try:
                path.write_bytes(self.metrics.render())
            except OSError as e:
                if self.logs.failed is None:
                    self.fail(f"cannot write {path}: {e.strerror or e}")
        self.logs.close()

    def fail_from_thread(self, message: str) -> None:
        """`fail`, from a thread other than the event loop's (the robot's tick thread)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            self.fail(message)
        else:
            loop.call_soon_threadsafe(self.fail, message)

    def fail(self, message: str) -> None:
        """Stop the service with exit status 1, saying why on one stderr line (once)."""
        self._stop.set()
        if self.exit_status == 0:
            self.exit_status = EXIT_FAILED
            with contextlib.suppress(OSError):  # stderr may be a file on the disk that just filled
                print(f"wiremote {self.name}: {message}", file=sys.stderr, flush=True)

    async def _flush_periodically(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_INTERVAL_S)
            self.logs.flush()

    def write_stats(self) -> None:
        if self.logs.directory is None:
            return
        stats = {
            "node": self.name,
            "accepted": self.codec.accepted,
            "rejected": dict(self.codec.rejected),
            "rejected_unlogged": dict(self.rejected_unlogged),
            "counts": dict(self.counts),
            "log_failure": self.logs.failed,
        }
        path = self.logs.directory / layout.stats_file(self.name)
        tmp = path.with_name(path.name + ".tmp")
        try:  # whole or not at all: `collect` takes this file as the node's last word
            tmp.write_text(json.dumps(stats, indent=2) + "\n")
            os.replace(tmp, path)
        except OSError as e:
            with contextlib.suppress(OSError):
                tmp.unlink()
            if self.logs.failed is None:
                self.fail(f"cannot write {path}: {e.strerror or e}")

    # --- input ----------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr) -> None:
        now_ns = self.clock.now_ns()
        with self.lock:  # the node: the loop thread and (robot) the tick thread
            accepted = self.endpoint.receive(data, addr[:2], now_ns)
            self.drain(now_ns)  # a refusal is an event of the endpoint's
        if accepted is None:
            return
        sender, message = accepted
        self.logs.write(
            layout.RX,
            RX_COLUMNS,
            (now_ns, sender, type(message).__name__, message.seq, message.sent_ns, len(data)),
        )
        self.arm_timer()

    def reject(self, now_ns: int, reason: str, detail: str) -> None:
        """Count a refused datagram; log it unless over REJECT_LOG_PER_S this second or REJECT_LOG_CAP."""
        self.counts[f"rejected_{reason}"] += 1
        second = now_ns // 1_000_000_000  # the node clock's seconds: deterministic under a fake clock
        if second != self._reject_second:
            self._reject_second, self._reject_logged_in_second = second, 0
        if self._reject_logged_in_second < REJECT_LOG_PER_S and self._reject_logged < REJECT_LOG_CAP:
            self._reject_logged_in_second += 1
            self._reject_logged += 1
            self.logs.event(ev.Rejected(now_ns, reason, detail))
        else:
            self.rejected_unlogged[reason] += 1
        self.events_log.warning(reason, "%s", detail)

    def count_internal(self, exc: Exception) -> None:
        self.counts["internal_error"] += 1
        self.logs.event(ev.Rejected(self.clock.now_ns(), "internal", repr(exc)[:200]))
        log.exception("dropping a datagram after an internal error")

    # --- output ---------------------------------------------------------------------
    def drain(self, now_ns: int) -> Sequence[Event]:
        """Send what the endpoint produced and log its events (returned). Caller holds `lock`.

        The endpoint's refusals of datagrams (a Rejected event with a wire reason) go through
        `reject`, counted and rate-limited; the node's own events are all logged."""
        for peer, data, (_, _, _, message) in self.endpoint.datagrams_to_send():
            self.send(peer, message, data, now_ns)
        events = self.endpoint.take_events()
        for event in events:
            if type(event) is ev.Rejected and event.reason in REASONS:
                self.reject(event.t_ns, event.reason, event.detail)
            else:
                self.logs.event(event)
        if self.metrics is not None:
            self.metrics.observe(events)
        return events

    def send(self, peer: str, message, data: bytes, now_ns: int) -> None:
        addr = self.addresses.get(peer)
        if addr is None:  # not heard from yet and no address given
            self.counts["no_route"] += 1
            return
        assert self.sock is not None  # nodes send only once started
        try:
            self.sock.sendto(data, addr)  # a plain syscall: safe from the tick thread too
        except (BlockingIOError, InterruptedError):
            self.counts["send_buffer_full"] += 1
            return
        except OSError as e:
            self.counts["send_error"] += 1
            self.events_log.warning("send_error", "%s: %s", peer, e)
            return
        self.counts["sent"] += 1
        self.logs.write(
            layout.TX,
            TX_COLUMNS,
            (now_ns, peer, type(message).__name__, message.seq, message.sent_ns, len(data)),
        )

    # --- the one timer ----------------------------------------------------------------
    def arm_timer(self) -> None:
        """(Re)arm the loop timer for the node's next_timer_ns()."""
        if self._loop is None:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        with self.lock:
            due = self.node.next_timer_ns()
        if due is None:
            return
        delay_s = (self.clock.true_deadline_ns(due) - time.monotonic_ns()) * 1e-9
        self._timer = self._loop.call_later(max(0.0, delay_s), self._fire, due)

    def _fire(self, due_ns: int) -> None:
        self._timer = None
        try:
            deadline = self.clock.true_deadline_ns(due_ns)
            remaining = deadline - time.monotonic_ns()
            if remaining > SPIN_BELOW_NS:  # the loop timer fired early: wait again
                assert self._loop is not None  # armed only with a loop
                self._timer = self._loop.call_later(remaining * 1e-9, self._fire, due_ns)
                return
            while time.monotonic_ns() < deadline:
                pass
            now_ns = self.clock.now_ns()
            with self.lock:
                self.on_timer(now_ns)
                self.drain(now_ns)
        except Exception as e:  # a bug of the node: loudly, as on the robot's tick thread
            self.count_internal(e)
            self.fail(f"internal error in the node's timer: {e!r}"[:300])
            return
        self.arm_timer()

    def on_timer(self, now_ns: int) -> None:
        self.node.handle_timer(now_ns)

    # --- running ----------------------------------------------------------------------
    async def run_until_stopped(self, duration_s: float | None = None) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self._stop.set)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), duration_s)


def is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


async def resolve_udp(host: str, port: int, family: int = socket.AF_INET) -> tuple[str, int]:
    """The first address of host:port for `family`, retrying until the name exists (cancel to stop)."""
    loop = asyncio.get_running_loop()
    while True:
        try:
            infos = await loop.getaddrinfo(host, port, family=family, type=socket.SOCK_DGRAM)
            if infos:
                # AF_INET and AF_INET6 addresses begin with (host, port).
                return cast(tuple[str, int], infos[0][4][:2])
        except OSError:
            pass
        await asyncio.sleep(RESOLVE_RETRY_S)


def bind_udp(address: Address) -> socket.socket:
    infos = socket.getaddrinfo(address.host, address.port, type=socket.SOCK_DGRAM)
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.setblocking(False)
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER_BYTES)
    sock.bind(sockaddr)
    return sock


# --- command-line plumbing shared by the three services -------------------------------------


def add_service_options(parser: argparse.ArgumentParser, peers: tuple[str, ...]) -> None:
    """--listen, peer addresses, key, log directory (the config options come from add_run_options)."""
    parser.add_argument(
        "--listen",
        type=address,
        default=Address("127.0.0.1", 0),
        metavar="H:P",
        help="UDP address to receive on (default 127.0.0.1:0, any free port)",
    )
    for peer in peers:
        parser.add_argument(
            f"--{peer}",
            type=address,
            default=None,
            metavar="H:P",
            help=f"where to send to the {peer} (else: where its datagrams come from)",
        )
    parser.add_argument(
        "--key-file", metavar="FILE", help="shared HMAC key (else $WIREMOTE_KEY_FILE or $WIREMOTE_KEY)"
    )
    parser.add_argument(
        "--insecure", action="store_true", help="run without a key (a published key: authenticates nothing)"
    )
    parser.add_argument(
        "--metrics",
        type=address,
        default=None,
        metavar="H:P",
        help='serve Prometheus metrics at http://H:P/metrics (":9100" is 127.0.0.1:9100; read-only, '
        "no token); needs prometheus-client (pip install 'wiremote[metrics]')",
    )
    parser.add_argument(
        "--epoch",
        type=bounded_int(0, MAX_EPOCH),
        default=None,
        help=f"this process's protocol epoch, 0 … {MAX_EPOCH} (default: the wall clock in ns)",
    )
    from wiremote.services.live import add_foxglove_option

    add_foxglove_option(parser)
    one_line_errors(parser)


def serve_main(name: str, args: argparse.Namespace, config: Config, make) -> int:
    """Run one service until SIGINT/SIGTERM (or --duration): `make(codec, clock, logs) -> Service`.

    A missing key is a clear one-line refusal (exit 2) unless --insecure.
    """
    logging.basicConfig(level=logging.WARNING, format=f"{name} %(levelname)s: %(message)s")
    try:
        key = load_key(args.key_file, os.environ, args.insecure)
    except KeyMissing as e:
        print(f"wiremote {name}: refusing to start: {e}", file=sys.stderr)
        return EXIT_USAGE
    metrics_at = getattr(args, "metrics", None)
    if metrics_at is not None:
        from netem.metrics import MISSING, available

        if not available():
            print(f"wiremote {name}: --metrics: {MISSING}", file=sys.stderr)
            return EXIT_USAGE
    clock = ServiceClock(ClockSpec(config[f"clocks.{name}.offset_s"], config[f"clocks.{name}.drift_ppm"]))
    live = None
    if args.foxglove is not None:
        from wiremote.services.live import LiveView, LiveViewUnavailable

        try:
            live = LiveView(config, args.foxglove)
        except LiveViewUnavailable as e:
            print(f"wiremote {name}: {e}", file=sys.stderr)
            return EXIT_USAGE
        where = f"ws://{args.foxglove.host}:{live.port}"
        print(f"wiremote {name}: Foxglove live view on {where}", file=sys.stderr, flush=True)
    try:
        logs = RunLogs(Path(args.out) if args.out else None, name)
        lock_fd = lock_directory(logs.directory, name) if logs.directory is not None else None
    except OSError as e:
        print(f"wiremote {name}: {e}", file=sys.stderr)
        if live is not None:
            live.close()
        return EXIT_FAILED
    logs.live = live
    epoch = args.epoch if args.epoch is not None else time.time_ns()  # only has to grow across restarts

    async def serve() -> int:
        service = make(Codec(name, key, epoch), clock, logs)  # its endpoint judges staleness
        server = None
        if metrics_at is not None:
            from netem.metrics import MetricsServer
            from wiremote.services.metrics import ServiceMetrics

            # Before start: the robot's tick thread ticks from then on, and a tick the metrics
            # did not see would leave the final exposition one short of the tick log.
            service.metrics = ServiceMetrics(service)
        await service.start()
        if metrics_at is not None:
            server = MetricsServer(metrics_at, service.metrics.render)
            await server.start()
        ready = service.ready_line() + ("" if server is None else f" metrics={server.bound_address}")
        print(ready, flush=True)
        try:
            await service.run_until_stopped(args.duration)
        finally:
            if server is not None:
                await server.stop()
            await service.stop()
            if logs.live is not None:
                logs.live.close()
            if logs.failed is not None:  # the last flush, at stop, may be the one that failed
                service.fail(logs.failed)
        return service.exit_status

    loop_factory = None  # asyncio.run's own loop
    try:
        import uvloop

        loop_factory = uvloop.new_event_loop
    except ImportError:  # not on every platform; the stock loop works, less precisely
        pass
    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            return runner.run(serve())
    except OSError as e:
        print(f"wiremote {name}: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        return 0
    finally:
        if lock_fd is not None:
            os.close(lock_fd)
