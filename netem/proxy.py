"""The userspace UDP impairment proxy: the asyncio shell around `netem.model.LinkModel`.

    client ──(up: --netem)──▶ proxy ──▶ upstream
    client ◀─(down: --netem-down)── proxy ◀── upstream

Each client source address gets its own upstream socket, like a NAT: the
upstream sees one peer per client and its replies go back to that client.
Mappings idle for `idle_timeout_s` (no datagram either way) are closed.

Each direction is one link (`Link`): one LinkModel shared by every client, the
way one netem qdisc is shared by every flow on an interface. The event loop
reads datagrams, asks the model when each copy leaves, and hands the copies to
the `ReleaseScheduler` thread, which sends them with the sockets' own `sendto`
at the due time (see netem.scheduler for why not asyncio timers).

Bad input from the network never raises out of `datagram_received`: oversize
datagrams, send errors and ICMP errors are dropped, counted by reason in the
direction's statistics, and logged (rate-limited, one line, no traceback). A new
client in a full table (`max_clients`) evicts the idlest mapping, so a restarted
node always gets in.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from netem.model import LinkModel, SharedServer
from netem.profile import Profile, parse_profile
from netem.scheduler import DEFAULT_SPIN_NS, DEFAULT_SWITCH_INTERVAL_S, ReleaseScheduler

log = logging.getLogger(__name__)

# A socket address as the socket module gives it: (host, port) for IPv4, 4 fields for IPv6.
Sockaddr = tuple[Any, ...]

# The largest UDP payload over IPv4 (65535 − 8 UDP − 20 IP header bytes).
MAX_UDP_PAYLOAD_BYTES = 65507
SOCKET_BUFFER_BYTES = 4 << 20

# Fixed histogram bin edges of the realised delay (release − arrival), in ms;
# the last bin is open-ended.
DELAY_BIN_EDGES_MS = (0, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
# Percentiles are computed over the most recent samples only, to bound memory.
RECENT_SAMPLES = 1 << 16


def clock_ns() -> int:
    """The proxy's one clock: monotonic, integer nanoseconds (the model's `now_ns`)."""
    return time.monotonic_ns()


@dataclass(frozen=True)
class Address:
    """A host and UDP port, as given on the command line."""

    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> Address:
        """`H:P`, `[v6]:P`; raises ValueError with a one-line message."""
        host, sep, port = text.rpartition(":")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"expected HOST:PORT, got {text!r}")
        host = host.strip("[]") or "127.0.0.1"
        return cls(host, int(port))

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


@dataclass(frozen=True)
class ProxyConfig:
    """Everything a proxy is started with: addresses, the two directions' profiles, seed and limits."""

    listen: Address
    upstream: Address
    up_profile: Profile = field(default_factory=lambda: parse_profile(""))
    down_profile: Profile = field(default_factory=lambda: parse_profile(""))
    seed: int = 0
    max_datagram_bytes: int = MAX_UDP_PAYLOAD_BYTES
    idle_timeout_s: float = 60.0
    max_clients: int = 4096
    spin_ns: int = DEFAULT_SPIN_NS
    switch_interval_s: float | None = DEFAULT_SWITCH_INTERVAL_S  # None: leave the interpreter's
    shared_medium: bool = False  # both directions' `service` stages queue at one server


class RateLimitedLog:
    """Logs the first few events of each kind, then one in every thousand."""

    def __init__(self, logger: logging.Logger, first: int = 5, every: int = 1000) -> None:
        self.logger, self.first, self.every = logger, first, every
        self.counts: Counter[str] = Counter()

    def warning(self, kind: str, msg: str, *args: object) -> None:
        """Log an event of `kind` (with %-style `msg` and `args`) if it is among those kept."""
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= self.first or n % self.every == 0:
            self.logger.warning("%s (#%d): " + msg, kind, n, *args)


class DirectionStats:
    """Counters of one direction; updated from the loop and the release thread under one lock."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        """Zero every counter and forget the recent delays."""
        self.received = 0
        self.sent = 0
        self.dropped: Counter[str] = Counter()
        self.duplicated = 0
        self.reordered = 0
        self.corrupted = 0
        self.queue_depth = 0  # copies scheduled and not yet sent
        self.delay_bins = [0] * len(DELAY_BIN_EDGES_MS)
        self.delay_sum_ms = 0.0  # of every copy sent: the Prometheus histogram's sum
        self._delay_ms = np.zeros(RECENT_SAMPLES)
        self._lateness_ms = np.zeros(RECENT_SAMPLES)
        self._samples = 0
        self._max_lateness_ms = 0.0
        self._highest_sent_seq = -1

    def record_sent(self, arrival_seq: int, delay_ms: float, lateness_ms: float) -> None:
        """Called with `lock` held."""
        self.sent += 1
        if arrival_seq < self._highest_sent_seq:
            self.reordered += 1
        else:
            self._highest_sent_seq = arrival_seq
        i = self._samples % RECENT_SAMPLES
        self._delay_ms[i] = delay_ms
        self._lateness_ms[i] = lateness_ms
        self._samples += 1
        self.delay_sum_ms += delay_ms
        self._max_lateness_ms = max(self._max_lateness_ms, lateness_ms)
        # Bins: linear search is fine, the edges are few and most delays land early.
        b = 0
        edges = DELAY_BIN_EDGES_MS
        while b + 1 < len(edges) and delay_ms >= edges[b + 1]:
            b += 1
        self.delay_bins[b] += 1

    def snapshot(self) -> dict[str, Any]:
        """The counters, the delay histogram and recent delay percentiles (ms), as JSON-ready data."""
        with self.lock:
            n = min(self._samples, RECENT_SAMPLES)
            delays = self._delay_ms[:n].copy()
            lateness = self._lateness_ms[:n].copy()
            out: dict[str, Any] = {
                "received": self.received,
                "sent": self.sent,
                "dropped": dict(self.dropped),
                "dropped_total": sum(self.dropped.values()),
                "duplicated": self.duplicated,
                "reordered": self.reordered,
                "corrupted": self.corrupted,
                "queue_depth": self.queue_depth,
                "delay_histogram_ms": {
                    "edges": list(DELAY_BIN_EDGES_MS),
                    "counts": list(self.delay_bins),
                },
                "delay_sum_ms": self.delay_sum_ms,
                "max_lateness_ms": self._max_lateness_ms,
            }
        out["delay_ms"] = _percentiles(delays)
        out["lateness_ms"] = _percentiles(lateness)
        out["lateness_ms"]["max"] = out.pop("max_lateness_ms")
        return out


def _percentiles(samples: NDArray[np.float64]) -> dict[str, Any]:
    if len(samples) == 0:
        return {"p50": None, "p99": None, "samples": 0}
    p50, p99 = np.percentile(samples, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4), "samples": len(samples)}


class _Copy:
    """One copy of a datagram on its way out (a duplicate is a second copy)."""

    __slots__ = ("data", "sock", "addr", "arrival_ns", "arrival_seq", "mapping")

    def __init__(
        self,
        data: bytes,
        sock: socket.socket,
        addr: Sockaddr | None,
        arrival_ns: int,
        arrival_seq: int,
        mapping: Mapping | None,
    ) -> None:
        self.data = data
        self.sock = sock
        self.addr = addr  # None: the socket is connected
        self.arrival_ns = arrival_ns
        self.arrival_seq = arrival_seq
        self.mapping = mapping


class Link:
    """One direction: its profile, its model, its statistics."""

    def __init__(
        self,
        name: str,
        profile: Profile,
        rng: np.random.Generator,
        scheduler: ReleaseScheduler,
        events: RateLimitedLog,
        server: SharedServer | None = None,
    ) -> None:
        self.name = name
        self.stats = DirectionStats()
        self.scheduler = scheduler
        self.events = events
        self._arrival_seq = 0
        self._rng = rng
        self._profile = profile
        self.server = server  # the shared medium's server, or None for the model's own
        self.model = LinkModel(profile, rng, server)

    @property
    def profile(self) -> Profile:
        """The profile in force."""
        return self._profile

    def set_profile(self, profile: Profile, rng: np.random.Generator | None = None) -> None:
        """Replace the profile; applies from the next datagram. Loop thread only.

        With `rng`, a new model starts from that generator (as at start); without, the model
        carries its state over (`LinkModel.set_profile`).
        """
        self._profile = profile
        if rng is None and hasattr(self.model, "set_profile"):
            self.model.set_profile(profile)
        else:
            # (a model substituted in a test may have no set_profile: start afresh from the link's rng)
            self._rng = rng if rng is not None else self._rng
            self.model = LinkModel(profile, self._rng, self.server)

    def count_drop(self, reason: str) -> None:
        """Count a datagram dropped before the model saw it (oversize, too many clients, ...)."""
        with self.stats.lock:
            self.stats.received += 1
            self.stats.dropped[reason] += 1

    def offer(
        self, data: bytes, now_ns: int, sock: socket.socket, addr: Sockaddr | None, mapping: Mapping | None
    ) -> None:
        """A datagram arrived for this direction at `now_ns`. Loop thread only."""
        try:
            verdict = self.model.submit(now_ns, len(data))
            dropped = verdict.dropped
            releases = [] if dropped is not None else list(verdict.releases)
            dropped = None if dropped is None else dropped if isinstance(dropped, str) else "model"
        except Exception as exc:  # a model error loses this datagram, not the link
            self.count_drop("model_error")
            self.scheduler.count_error("model_raised", f"{self.name}: {type(exc).__name__}: {exc}")
            return
        stats = self.stats
        seq = self._arrival_seq
        self._arrival_seq += 1
        with stats.lock:
            stats.received += 1
            if dropped is not None or not releases:
                stats.dropped[dropped or "model"] += 1
                return
            stats.duplicated += len(releases) - 1
            stats.queue_depth += len(releases)
            if mapping is not None:
                mapping.pending += len(releases)
        for release in releases:
            copy = _Copy(data, sock, addr, now_ns, seq, mapping)
            try:
                bit = release.corrupt_bit  # the model names one only for a non-empty datagram
                if bit is not None:
                    flipped = bytearray(data)
                    flipped[(bit // 8) % len(data)] ^= 1 << (bit % 8)
                    copy.data = bytes(flipped)
                    with stats.lock:
                        stats.corrupted += 1
                due_ns = release.at_ns
            except Exception as exc:
                self.scheduler.count_error("bad_release", f"{self.name}: {type(exc).__name__}: {exc}")
                self._dropped(copy, "bad_release")
                continue
            self.scheduler.submit(due_ns, self._release, copy, self._dropped)

    def _dropped(self, copy: _Copy, reason: str) -> None:
        """The scheduler will not release `copy` (a release error): count it as dropped."""
        stats = self.stats
        with stats.lock:
            stats.queue_depth -= 1
            stats.dropped["release_error"] += 1
            if copy.mapping is not None:
                copy.mapping.pending -= 1

    def _release(self, copy: _Copy, due_ns: int) -> None:
        """Runs on the release thread (or inline when already due): send, then count."""
        reason = None
        try:
            sent_ns = clock_ns()
            if copy.addr is None:
                copy.sock.send(copy.data)
            else:
                copy.sock.sendto(copy.data, copy.addr)
        except BlockingIOError:
            reason = "send_buffer_full"
        except OSError as exc:
            reason = "send_error"
            self.events.warning("send_error", "%s: %s", self.name, exc)
        stats = self.stats
        with stats.lock:
            stats.queue_depth -= 1
            if reason is None:
                stats.record_sent(
                    copy.arrival_seq, (sent_ns - copy.arrival_ns) / 1e6, (sent_ns - due_ns) / 1e6
                )
            else:
                stats.dropped[reason] += 1
            if copy.mapping is not None:
                copy.mapping.pending -= 1


class Mapping:
    """One client's NAT entry: its own upstream socket."""

    def __init__(self, client_addr: Sockaddr, sock: socket.socket, now_ns: int) -> None:
        self.client_addr = client_addr
        self.sock = sock
        self.last_active_ns = now_ns
        self.pending = 0  # copies in the scheduler that use this mapping's socket
        self.transport: asyncio.DatagramTransport | None = None


class _ListenProtocol(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpProxy) -> None:
        self.proxy = proxy

    def datagram_received(self, data: bytes, addr: Sockaddr) -> None:
        try:
            self.proxy.from_client(data, addr)
        except Exception as exc:  # nothing a peer sends may stop the proxy
            self.proxy.up.count_drop("internal_error")
            self.proxy.events.warning(
                "internal_error", "client datagram from %s: %s: %s", addr, type(exc).__name__, exc
            )

    def error_received(self, exc: Exception) -> None:
        self.proxy.events.warning("icmp_error", "listen socket: %s", exc)


class _UpstreamProtocol(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpProxy, mapping: Mapping) -> None:
        self.proxy = proxy
        self.mapping = mapping

    def datagram_received(self, data: bytes, addr: Sockaddr) -> None:
        try:
            self.proxy.from_upstream(data, self.mapping)
        except Exception as exc:
            self.proxy.down.count_drop("internal_error")
            self.proxy.events.warning("internal_error", "upstream datagram: %s: %s", type(exc).__name__, exc)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when the upstream is down: not a datagram, just noted.
        self.proxy.events.warning("icmp_error", "upstream socket: %s", exc)


class UdpProxy:
    """The proxy. `await start()`, then `await stop()`; runs on the current event loop."""

    def __init__(self, config: ProxyConfig) -> None:
        self.config = config
        self.events = RateLimitedLog(log)
        self.scheduler = ReleaseScheduler(spin_ns=config.spin_ns, clock=clock_ns)
        up_rng, down_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(2))
        # One process carries both directions, so a shared medium is one server object.
        server = SharedServer() if config.shared_medium else None
        self.up = Link("up", config.up_profile, up_rng, self.scheduler, self.events, server)
        self.down = Link("down", config.down_profile, down_rng, self.scheduler, self.events, server)
        self.mappings: dict[Sockaddr, Mapping] = {}
        self.expired_mappings = 0
        self.evicted_mappings = 0  # closed to make room for a new client in a full table
        self.started_ns = clock_ns()
        self._listen_sock: socket.socket | None = None
        self._listen_transport: asyncio.DatagramTransport | None = None
        self._upstream_sockaddr: Sockaddr | None = None
        self._upstream_family: int = socket.AF_INET
        self._expiry_task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def links(self) -> dict[str, Link]:
        """The two directions by name: up (client → upstream) and down."""
        return {"up": self.up, "down": self.down}

    @property
    def listen_address(self) -> Address:
        """The address clients send to (its port when 0 was asked)."""
        if self._listen_sock is None:
            raise RuntimeError("the proxy is not started")
        host, port = self._listen_sock.getsockname()[:2]
        return Address(host, port)

    # -- lifecycle -----------------------------------------------------------

    async def start(self) -> None:
        """Resolve the upstream, bind the listen socket and start releasing."""
        self._loop = asyncio.get_running_loop()
        if self.config.switch_interval_s is not None:
            sys.setswitchinterval(self.config.switch_interval_s)
        infos = await self._loop.getaddrinfo(
            self.config.upstream.host, self.config.upstream.port, type=socket.SOCK_DGRAM
        )
        self._upstream_family, _, _, _, self._upstream_sockaddr = infos[0]
        infos = await self._loop.getaddrinfo(
            self.config.listen.host, self.config.listen.port, type=socket.SOCK_DGRAM
        )
        family, _, _, _, sockaddr = infos[0]
        sock = _udp_socket(family)
        sock.bind(sockaddr)
        self._listen_sock = sock
        assert self._loop is not None  # set by start(), before any mapping opens
        transport, _ = await self._loop.create_datagram_endpoint(lambda: _ListenProtocol(self), sock=sock)
        self._listen_transport = transport
        self.scheduler.start()
        self._expiry_task = asyncio.create_task(self._expire_idle_mappings())

    async def stop(self) -> None:
        """Stop releasing (copies still due are not sent) and close every socket."""
        if self._expiry_task is not None:
            self._expiry_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._expiry_task
        self.scheduler.stop()
        for mapping in list(self.mappings.values()):
            self._close_mapping(mapping)
        if self._listen_transport is not None:
            self._listen_transport.close()

    # -- datagrams ------------------------------------------------------------

    def from_client(self, data: bytes, addr: Sockaddr) -> None:
        """A datagram from a client: through its mapping, into the up direction."""
        now_ns = clock_ns()
        if len(data) > self.config.max_datagram_bytes:
            self.up.count_drop("oversize")
            self.events.warning("oversize", "%d bytes from %s", len(data), addr)
            return
        mapping = self.mappings.get(addr)
        if mapping is None:
            mapping = self._open_mapping(addr, now_ns)
            if mapping is None:
                return
        mapping.last_active_ns = now_ns
        self.up.offer(data, now_ns, mapping.sock, None, mapping)

    def from_upstream(self, data: bytes, mapping: Mapping) -> None:
        """A reply from the upstream on a mapping's socket: into the down direction, to its client."""
        now_ns = clock_ns()
        if len(data) > self.config.max_datagram_bytes:
            self.down.count_drop("oversize")
            self.events.warning("oversize", "%d bytes from upstream", len(data))
            return
        mapping.last_active_ns = now_ns
        assert self._listen_sock is not None  # replies come only once started
        self.down.offer(data, now_ns, self._listen_sock, mapping.client_addr, None)

    # -- NAT mappings -----------------------------------------------------------

    def _open_mapping(self, addr: Sockaddr, now_ns: int) -> Mapping | None:
        if len(self.mappings) >= self.config.max_clients:
            # A full table makes room rather than refuse: a restarted node (a new
            # source port) must always get in, even past a flood of spoofed ports.
            # Ones with copies still due go last: their socket is about to send.
            idlest = min(self.mappings.values(), key=lambda m: (m.pending > 0, m.last_active_ns))
            self._close_mapping(idlest)
            self.evicted_mappings += 1
            self.events.warning(
                "mapping_evicted",
                "table full (%d): evicted %s for %s",
                self.config.max_clients,
                idlest.client_addr,
                addr,
            )
        try:
            assert self._upstream_sockaddr is not None  # resolved by start
            sock = _udp_socket(self._upstream_family)
            sock.connect(self._upstream_sockaddr)  # replies from anyone else are refused
        except OSError as exc:
            self.up.count_drop("upstream_unreachable")
            self.events.warning("upstream_unreachable", "%s", exc)
            return None
        mapping = Mapping(addr, sock, now_ns)
        self.mappings[addr] = mapping
        # The socket sends at once; its reading side is attached asynchronously
        # (replies wait in the kernel buffer meanwhile).
        task = asyncio.ensure_future(self._attach_upstream(mapping))
        task.add_done_callback(self._log_task_error)
        return mapping

    async def _attach_upstream(self, mapping: Mapping) -> None:
        if self.mappings.get(mapping.client_addr) is not mapping:
            return  # evicted before its reading side was attached; the socket is closed
        assert self._loop is not None  # set by start(), before any mapping opens
        transport, _ = await self._loop.create_datagram_endpoint(
            lambda: _UpstreamProtocol(self, mapping), sock=mapping.sock
        )
        if self.mappings.get(mapping.client_addr) is not mapping:
            transport.close()  # expired while attaching
        else:
            mapping.transport = transport

    def _close_mapping(self, mapping: Mapping) -> None:
        self.mappings.pop(mapping.client_addr, None)
        if mapping.transport is not None:
            mapping.transport.close()
        else:
            mapping.sock.close()

    def expire_idle(self, now_ns: int) -> int:
        """Close mappings idle longer than the timeout (none with copies still due)."""
        limit_ns = int(self.config.idle_timeout_s * 1e9)
        idle = [
            m
            for m in self.mappings.values()
            if now_ns - m.last_active_ns > limit_ns and m.pending == 0 and m.transport is not None
        ]
        for mapping in idle:
            self._close_mapping(mapping)
        self.expired_mappings += len(idle)
        return len(idle)

    async def _expire_idle_mappings(self) -> None:
        period_s = min(max(self.config.idle_timeout_s / 4, 0.05), 5.0)
        while True:
            await asyncio.sleep(period_s)
            self.expire_idle(clock_ns())

    def _log_task_error(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            self.events.warning("task_error", "attaching a mapping failed: %r", task.exception())

    # -- control --------------------------------------------------------------

    def reset(self) -> None:
        """Zero the statistics and restore the profiles (and seeds) the proxy started with."""
        up_rng, down_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(self.config.seed).spawn(2)
        )
        if self.config.shared_medium:
            self.up.server = self.down.server = SharedServer()  # idle again, as at start
        self.up.set_profile(self.config.up_profile, up_rng)
        self.down.set_profile(self.config.down_profile, down_rng)
        self.scheduler.reset_errors()
        self.scheduler.start()  # a no-op while the release thread runs, as it always should
        for link in self.links.values():
            with link.stats.lock:
                queued = link.stats.queue_depth
                link.stats.reset()
                link.stats.queue_depth = queued  # copies still due are still queued

    def stats(self) -> dict[str, Any]:
        """Uptime, mappings and both directions' statistics, as JSON-ready data."""
        return {
            "uptime_s": round((clock_ns() - self.started_ns) / 1e9, 3),
            "mappings": len(self.mappings),
            "expired_mappings": self.expired_mappings,
            "evicted_mappings": self.evicted_mappings,
            "events_logged": dict(self.events.counts),
            "release_errors": self.scheduler.errors,
            "release_errors_by_reason": self.scheduler.error_counts(),
            "up": self.up.stats.snapshot(),
            "down": self.down.stats.snapshot(),
        }

    def profiles(self) -> dict[str, str]:
        """Both directions' profiles in canonical netem syntax."""
        return {"up": self.up.profile.text, "down": self.down.profile.text}


def _udp_socket(family: int) -> socket.socket:
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.setblocking(False)
    for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER_BYTES)
    return sock
