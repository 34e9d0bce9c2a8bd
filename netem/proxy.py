"""The userspace UDP impairment proxy: the asyncio shell around `netem.model.LinkModel`.

    client ──(up: --netem)──▶ proxy ──▶ upstream
    client ◀─(down: --netem-down)── proxy ◀── upstream

Each client source address gets its own upstream socket, like a NAT: the
upstream sees one peer per client and its replies go back to that client.
Mappings idle for `idle_timeout_s` (no datagram either way) are closed.

Each direction is one link (`Link`): one LinkModel shared by every client, the
way one netem qdisc is shared by every flow on an interface. A read thread
(`ReadThread`) waits on every socket in one epoll, reads the datagrams, asks the
model when each copy leaves, and hands the copies to the `ReleaseScheduler`
thread, which sends them with the sockets' own `sendto` at the due time (see
netem.scheduler for why not asyncio timers). One thread reads both directions:
a reply that comes while it is still at work on the request finds it awake,
where a second thread would have to be woken (and wait for the interpreter's
lock). The event loop serves the control API and closes idle mappings; what it
changes that the reads use (profiles, mappings) it changes under the proxy's
lock, which the read thread holds for each wake-up's reads.

Reading: each socket has a read callback that drains it with `recvmsg_into`
into one preallocated buffer, up to `READ_BATCH` datagrams per wake-up, so a
burst costs one wake-up rather than one per datagram.
A datagram's arrival time is the kernel's receive timestamp (`SO_TIMESTAMPNS`),
not the moment the read thread got round to reading it: time spent in the socket's
receive queue counts as delay the proxy added, as a receiver on the wire sees
it. The kernel stamps CLOCK_REALTIME; `KernelClock` converts to the monotonic
clock the model and the scheduler use. Datagrams the kernel dropped at a full
receive queue are counted from the `SO_RXQ_OVFL` counter (and, at each
`/stats`, from /proc/net/udp) under the drop reason `socket_overflow`. Where
an option is missing, arrival falls back to the thread's read time and the
overflow count to what /proc shows; `/stats` says which (`rx_timestamps`).

The empty profile with nothing queued (`_forward_listen`) sends each datagram
from the receive buffer straight after reading it, with one clock read between;
the arrival stamp, the mapping's activity and the statistics are taken after the
send, so a datagram waits for its two system calls and little else. A send is
timed where the datagram crosses the interface, where a receiver's capture sees
it: by the kernel's transmit stamp of a release (at most one every 0.5 ms per
direction asks for one), else by the usual latency of the stamped sends, or the
middle of the call (`netem.send_path.SendPath`). The release thread begins each
copy's send early by a lead learnt from those stamps (one for both directions, the
one learnt last), so that the median copy crosses at its due time rather than a
send path's latency after it; copies then spread about the due time, early as well
as late, by that path's jitter (netem/SEMANTICS.md, "Send time and the release lead").

Bad input from the network never raises out of `datagram_received`: oversize
datagrams, send errors and ICMP errors are dropped, counted by reason in the
direction's statistics, and logged (rate-limited, one line, no traceback). A new
client in a full table (`max_clients`) evicts the idlest of the longest-open mappings
(EVICTION_SAMPLE), so a restarted node always gets in, at a cost that no flood of new
sources makes grow.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import dataclasses
import ipaddress
import itertools
import logging
import os
import select
import socket
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from netem.argtypes import check_address
from netem.buckets import DELAY_BOUNDS_MS
from netem.model import LinkModel, SharedServer
from netem.profile import Profile, parse_profile
from netem.scheduler import DEFAULT_SPIN_NS, DEFAULT_SWITCH_INTERVAL_S, ReleaseScheduler
from netem.send_path import (
    MSG_DONTWAIT,
    MSG_TRUNC,
    RX_STAMP_ANCILLARY_BYTES,
    TIMESPEC,
    SendPath,
    enable_tx_stamps,
    read_tx_stamp,
)

log = logging.getLogger(__name__)

# A socket address as the socket module gives it: (host, port) for IPv4, 4 fields for IPv6.
Sockaddr = tuple[Any, ...]

# The largest UDP payload over IPv4 (65535 − 8 UDP − 20 IP header bytes).
MAX_UDP_PAYLOAD_BYTES = 65507
# Large enough to ride out a stall of the host of tens of ms at tens of kpps.
SOCKET_BUFFER_BYTES = 16 << 20

# Fixed histogram bin edges of the realised delay (release − arrival), in ms: from 0, then the
# Prometheus histogram's bounds (netem.buckets, geometric: within 5% of a quantile); the last bin
# is open-ended.
DELAY_BIN_EDGES_MS = (0.0, *DELAY_BOUNDS_MS)
# Percentiles are computed over the most recent samples only, to bound memory.
RECENT_SAMPLES = 1 << 16
# A copy sent more than this after its due time counts as `late`: the proxy fell behind (a CPU
# taken by other work, a stalled host, a full socket), beyond the send path's own jitter (tens of
# µs) by far. /stats and the metrics count them, so that a soak beside other work says when the
# emulator's delays did not hold.
LATE_BOUND_MS = 1.0
EMPTY_PROFILE = parse_profile("")
# Datagrams read per wake-up of a socket's read callback before other sockets are read.
READ_BATCH = 256
# The read thread's wait when nothing comes (it wakes at once for a datagram or to stop).
IDLE_WAIT_S = 1.0

# Linux's socket option numbers (asm-generic; the same on x86, arm, riscv), which the
# socket module does not export: the receive timestamp as a timespec of CLOCK_REALTIME,
# and the counter of datagrams dropped at the socket since it was opened.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_U32 = struct.Struct("=I")
# (and room for a transmit-stamp option's copy where the kernel cannot leave it out: send_path)
ANCILLARY_BYTES = socket.CMSG_SPACE(TIMESPEC.size) + socket.CMSG_SPACE(_U32.size) + RX_STAMP_ANCILLARY_BYTES
# How often the realtime-to-monotonic offset is measured again (a step of the wall
# clock is then wrong for at most this long), and the change that counts as a step.
CLOCK_RESAMPLE_NS = 100_000_000
CLOCK_STEP_NS = 1_000_000


def clock_ns() -> int:
    """The proxy's one clock: monotonic, integer nanoseconds (the model's `now_ns`)."""
    return time.monotonic_ns()


def is_passthrough(profile: Profile) -> bool:
    """Whether `profile` leaves every datagram as it is, at once (a queue limit alone changes nothing)."""
    return dataclasses.replace(profile, seed=None, limit_packets=EMPTY_PROFILE.limit_packets) == EMPTY_PROFILE


class KernelClock:
    """Converts the kernel's receive timestamps (CLOCK_REALTIME) to the proxy's monotonic clock.

    The offset realtime − monotonic is measured by reading the wall clock between two
    monotonic reads and keeping, of a few tries, the one with the narrowest bracket (so a
    preemption between the reads does not enter it): it is then known to within half that
    width, a fraction of a microsecond. NTP slews both clocks alike, so the offset changes
    only when the wall clock is stepped; it is measured again every `CLOCK_RESAMPLE_NS`,
    a change of more than `CLOCK_STEP_NS` is counted in `steps`, and a converted time is
    never later than the moment the datagram was read (which a step forward would cause).
    """

    def __init__(self) -> None:
        self.offset_ns = self._measure()
        self._next_ns = time.monotonic_ns() + CLOCK_RESAMPLE_NS
        self.resamples = 0
        self.steps = 0
        self.bracket_ns = 0  # width of the best bracket last measured

    def _measure(self, tries: int = 5) -> int:
        best_width, best_offset = None, 0
        mono, wall = time.monotonic_ns, time.time_ns
        for _ in range(tries):
            m0 = mono()
            r = wall()
            m1 = mono()
            width = m1 - m0
            if best_width is None or width < best_width:
                best_width, best_offset = width, r - (m0 + m1) // 2
        self.bracket_ns = best_width or 0
        return best_offset

    def refresh(self, now_ns: int) -> None:
        """Measure the offset again if it is due (call once per wake-up, with the read time)."""
        if now_ns < self._next_ns:
            return
        self._next_ns = now_ns + CLOCK_RESAMPLE_NS
        offset_ns = self._measure()
        self.resamples += 1
        if abs(offset_ns - self.offset_ns) > CLOCK_STEP_NS:
            self.steps += 1
        self.offset_ns = offset_ns

    def to_monotonic(self, realtime_ns: int, read_ns: int) -> int:
        """The monotonic time of a kernel timestamp; at most `read_ns`, when it was read."""
        return min(realtime_ns - self.offset_ns, read_ns)


def enable_rx_options(sock: socket.socket) -> tuple[bool, bool]:
    """Ask for kernel receive timestamps and the drop counter on `sock`: which were granted."""
    granted = []
    for option in (SO_TIMESTAMPNS, SO_RXQ_OVFL):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, 1)
            granted.append(True)
        except OSError:
            granted.append(False)
    return granted[0], granted[1]


def proc_socket_drops() -> dict[int, int]:
    """Datagrams the kernel dropped at each UDP socket, by inode (/proc/net/udp{,6}); {} off Linux."""
    drops: dict[int, int] = {}
    for name in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(name) as f:
                next(f, None)
                for line in f:
                    fields = line.split()
                    if len(fields) >= 13:
                        drops[int(fields[9])] = int(fields[12])
        except (OSError, ValueError):
            continue
    return drops


class _RxSocket:
    """A socket the proxy reads: its inode and the kernel drop counter last seen on it."""

    __slots__ = ("sock", "inode", "drops_seen", "link")

    def __init__(self, sock: socket.socket, link: Link) -> None:
        self.sock = sock
        self.link = link
        self.drops_seen = 0
        try:
            self.inode = os.fstat(sock.fileno()).st_ino
        except OSError:
            self.inode = -1

    def arrival_ns(self, ancdata: list[tuple[int, int, bytes]], offset_ns: int, read_ns: int) -> int:
        """A datagram's arrival from its ancillary data: the kernel's receive timestamp in our
        clock (never after `read_ns`; `read_ns` without one), counting any kernel drops it reports."""
        arrival_ns = read_ns
        for _level, kind, cdata in ancdata:
            if kind == SO_TIMESTAMPNS and len(cdata) >= TIMESPEC.size:
                sec, nsec = TIMESPEC.unpack_from(cdata)
                arrival_ns = min(sec * 1_000_000_000 + nsec - offset_ns, read_ns)
            elif kind == SO_RXQ_OVFL and len(cdata) >= _U32.size:
                self.saw_drops(_U32.unpack_from(cdata)[0])
        return arrival_ns

    def saw_drops(self, total: int) -> None:
        """The kernel's cumulative drop count is `total`: count the new ones as overflow."""
        new = total - self.drops_seen
        if new > 0:
            self.drops_seen = total
            self.link.count_drop("socket_overflow", new)


class ProxyLoopError(OSError):
    """The upstream is the proxy's own listen socket: one datagram would loop it for ever."""


def _is_own_listen(upstream: Sockaddr, bound: Sockaddr) -> bool:
    """Whether datagrams sent to `upstream` reach the socket bound at `bound`."""
    (up_host, up_port), (host, port) = upstream[:2], bound[:2]
    if up_port != port:
        return False
    if up_host == host:
        return True
    if not ipaddress.ip_address(host).is_unspecified:
        return False
    # Bound to every address of the host: a loop if the upstream is one of them (then a
    # socket can be bound to it).
    family = socket.AF_INET6 if ":" in up_host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.bind((up_host, 0))
    except OSError:
        return False
    return True


# How many of a full table's mappings (the longest open) a new client's eviction looks at.
EVICTION_SAMPLE: Final = 64


@dataclass(frozen=True)
class Address:
    """A host and UDP port, as given on the command line."""

    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> Address:
        """`H:P`, `[v6]:P`; raises ValueError with a one-line message (a port of ASCII digits,
        a host a socket can use: netem.argtypes.check_address, for the Toxiproxy API's JSON too)."""
        host, sep, port = text.rpartition(":")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"expected HOST:PORT, got {text[:80]!r}")
        check_address(text)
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
    busy_poll_ns: int = 0  # keep polling the sockets this long after a datagram (0: sleep at once)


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
    """Counters of one direction; updated from the read and the release thread under one lock."""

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
        # Plain lists: a list store costs a tenth of a numpy scalar store, on the hot path.
        self._delay_ms = [0.0] * RECENT_SAMPLES
        self._lateness_ms = [0.0] * RECENT_SAMPLES
        self._samples = 0
        self._max_lateness_ms = 0.0
        self._min_lateness_ms: float | None = None  # how early a copy crossed, when negative
        self.late = 0  # copies sent more than LATE_BOUND_MS after their due time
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
        if lateness_ms > self._max_lateness_ms:
            self._max_lateness_ms = lateness_ms
        if lateness_ms > LATE_BOUND_MS:
            self.late += 1
        least = self._min_lateness_ms
        if least is None or lateness_ms < least:
            self._min_lateness_ms = lateness_ms
        # A bin holds [edge, next edge); a negative delay (never expected) goes to the first.
        self.delay_bins[max(bisect.bisect_right(DELAY_BIN_EDGES_MS, delay_ms) - 1, 0)] += 1

    def snapshot(self) -> dict[str, Any]:
        """The counters, the delay histogram and recent delay percentiles (ms), as JSON-ready data."""
        with self.lock:
            n = min(self._samples, RECENT_SAMPLES)
            delays = self._delay_ms[:n]  # copies; made arrays outside the lock
            lateness = self._lateness_ms[:n]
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
                "min_lateness_ms": self._min_lateness_ms,
                "late": self.late,
            }
        out["delay_ms"] = _percentiles(np.array(delays))
        out["lateness_ms"] = _percentiles(np.array(lateness))
        out["lateness_ms"]["max"] = out.pop("max_lateness_ms")
        out["lateness_ms"]["min"] = out.pop("min_lateness_ms")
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


# One datagram read for a link: payload, kernel arrival time, the socket it leaves by, the
# address it goes to (None: that socket is connected), and its client's mapping (up only).
Arrival = tuple[bytes, int, socket.socket, "Sockaddr | None", "Mapping | None"]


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
        kernel_clock: KernelClock | None = None,
        stray_stamps: dict[int, int] | None = None,
        lock: threading.RLock | None = None,
    ) -> None:
        self.name = name
        # Held by the read thread while it offers datagrams (the proxy's, shared by both links).
        self.lock = threading.RLock() if lock is None else lock
        self.stats = DirectionStats()
        self.scheduler = scheduler
        self.events = events
        self._arrival_seq = 0
        self._rng = rng
        self._profile = profile
        self.server = server  # the shared medium's server, or None for the model's own
        self.model = LinkModel(profile, rng, server)
        self._passthrough = is_passthrough(profile)
        self.path = SendPath(stray=stray_stamps)  # sends, and times each where it crosses the interface
        # Converts the kernel's transmit stamps (CLOCK_REALTIME); the proxy refreshes its offset.
        self.kernel_clock = kernel_clock if kernel_clock is not None else KernelClock()
        # Its proxy stopped while the release thread goes on for others (SharedThreads): a
        # copy still due is dropped, its socket is closed.
        self.closed = False

    @property
    def profile(self) -> Profile:
        """The profile in force."""
        return self._profile

    def set_profile(self, profile: Profile, rng: np.random.Generator | None = None) -> None:
        """Replace the profile; applies from the next datagram. Any thread (under `lock`).

        With `rng`, a new model starts from that generator (as at start); without, the model
        carries its state over (`LinkModel.set_profile`).
        """
        with self.lock:
            self._profile = profile
            self._passthrough = is_passthrough(profile)
            if rng is None and hasattr(self.model, "set_profile"):
                self.model.set_profile(profile)
            else:
                # (a model substituted in a test may have no set_profile: start afresh from the link's rng)
                self._rng = rng if rng is not None else self._rng
                self.model = LinkModel(profile, self._rng, self.server)

    def count_drop(self, reason: str, n: int = 1) -> None:
        """Count `n` datagrams dropped before the model saw them (oversize, socket overflow, ...)."""
        with self.stats.lock:
            self.stats.received += n
            self.stats.dropped[reason] += n

    def offer_many(self, batch: list[Arrival]) -> None:
        """The datagrams of one wake-up, in arrival order. Under `lock` (the read thread)."""
        if self.can_forward_now():
            self._forward_now(batch)
            return
        due: list[tuple[int, _Copy]] = []
        for data, arrival_ns, sock, addr, mapping in batch:
            self.offer(data, arrival_ns, sock, addr, mapping, due)
        if due:
            self.scheduler.submit_many(due, self._release, self._dropped)

    def can_forward_now(self) -> bool:
        """Whether a datagram may leave at once from the read thread (see `send_now`)."""
        return self._passthrough and type(self.model) is LinkModel and self.scheduler.idle()

    def _forward_now(self, batch: list[Arrival]) -> None:
        """`send_now` each of `batch`, then `record_sent_now`."""
        results: list[tuple[int, int] | str] = []
        for data, arrival_ns, sock, addr, _mapping in batch:
            self.send_now(data, arrival_ns, sock, addr, results)
        self.record_sent_now(results)

    def send_now(
        self,
        data: bytes,
        arrival_ns: int,
        sock: socket.socket,
        addr: Sockaddr | None,
        results: list[tuple[int, int] | str],
    ) -> None:
        """The empty profile with nothing queued: send at once, from this thread (under `lock`).

        What the model would say (one copy, due on arrival) is known, so the model and the
        scheduler are skipped; the outcome goes onto `results` ((arrival_ns, sent_ns) or a
        drop reason) for `record_sent_now`, which takes the statistics once per wake-up.
        """
        try:
            results.append((arrival_ns, self._send(sock, data, addr)))
        except BlockingIOError:
            results.append("send_buffer_full")
        except OSError as exc:
            results.append("send_error")
            self.events.warning("send_error", "%s: %s", self.name, exc)

    def record_sent_now(self, results: list[tuple[int, int] | str]) -> None:
        """Count what `send_now` did, under one acquisition of the statistics' lock."""
        if not results:
            return
        stats = self.stats
        seq = self._arrival_seq
        self._arrival_seq += len(results)
        with stats.lock:
            stats.received += len(results)
            for result in results:
                if isinstance(result, str):
                    stats.dropped[result] += 1
                else:
                    delay_ms = (result[1] - result[0]) / 1e6
                    stats.record_sent(seq, delay_ms, delay_ms)
                seq += 1

    def offer(
        self,
        data: bytes,
        now_ns: int,
        sock: socket.socket,
        addr: Sockaddr | None,
        mapping: Mapping | None,
        due: list[tuple[int, _Copy]] | None = None,
    ) -> None:
        """A datagram arrived for this direction at `now_ns`. Under `lock` (the read thread).

        Its copies go to the scheduler, or with `due` onto that list for the caller to submit.
        """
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
            if due is None:
                self.scheduler.submit(due_ns, self._release, copy, self._dropped)
            else:
                due.append((due_ns, copy))

    def _dropped(self, copy: _Copy, reason: str) -> None:
        """The scheduler will not release `copy` (a release error): count it as dropped."""
        stats = self.stats
        with stats.lock:
            stats.queue_depth -= 1
            stats.dropped["release_error"] += 1
            if copy.mapping is not None:
                copy.mapping.pending -= 1

    def _send(
        self, sock: socket.socket, data: bytes, addr: Sockaddr | None, due_ns: int | None = None
    ) -> int:
        """Send one datagram; when it crossed the interface (`SendPath`). A connected UDP socket
        reports an ICMP error about an *earlier* datagram (the peer's port was closed: a node not
        up yet, or restarting) on the next call, which then sends nothing; that error is noted
        and the datagram sent again, once."""
        try:
            return self.path.send(sock, data, addr, self.kernel_clock.offset_ns, due_ns)
        except ConnectionRefusedError as exc:
            self.events.warning("icmp_error", "%s: an earlier datagram: %s", self.name, exc)
        return self.path.send(sock, data, addr, self.kernel_clock.offset_ns, due_ns)

    def _release(self, copy: _Copy, due_ns: int) -> None:
        """Runs on the release thread (or inline when already due): send, then count."""
        if self.closed:
            return
        reason = None
        try:
            sent_ns = self._send(copy.sock, copy.data, copy.addr, due_ns)
        except BlockingIOError:
            reason = "send_buffer_full"
        except OSError as exc:
            reason = "send_error"
            self.events.warning("send_error", "%s: %s", self.name, exc)
        # The next release's send begins this far ahead of its due time, to cross at it.
        self.scheduler.lead_ns = self.path.lead_ns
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


class ReadThread:
    """The proxy's sockets, read by a thread of its own that waits on them in one epoll.

    Not the event loop: a datagram that wakes the loop passes through the loop's epoll, its
    dispatch and a second epoll before its read (needed under uvloop, which stops polling a
    socket for good once it polls as an error, as a transmit stamp in its error queue makes
    it: netem.send_path), 9 µs more at the median than this thread's one wait (a capture
    at 1 kpps). One thread for both directions: a reply that comes while it is still at work
    on the request finds it awake. A second one, the listen socket's own blocked in its read,
    was tried: 10-20 µs quicker one way, but an echoed reply then waited for that thread's
    wake-up and for the interpreter's lock, 120 µs instead of 60 at the median. This
    thread's wait returns the sockets with datagrams, and each is read at once by its
    callback. One that polls as an error alone has its error queue drained (a stamp no send
    picked up, which would otherwise wake the thread again at once) and its pending error
    cleared.

    A wake-up's reads run under `lock`, which whatever changes what they use (a profile, the
    mappings) takes too. With `busy_poll_ns` the thread polls without waiting for that long
    after each datagram: a datagram then waits for no wake-up of the thread (tens of µs on a
    virtual machine), at the cost of a core while traffic flows. Without epoll (not Linux)
    each socket is watched by the event loop instead, whose thread then runs the callbacks.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        events: RateLimitedLog,
        lock: threading.RLock | None = None,
        stray: dict[int, int] | None = None,
        busy_poll_ns: int = 0,
    ) -> None:
        self._loop = loop
        self._events = events
        self.lock = threading.RLock() if lock is None else lock
        self.busy_poll_ns = busy_poll_ns
        self._busy_until_ns = 0
        self.stray: dict[int, int] = {} if stray is None else stray  # for the send that asked
        self.stray_stamps = 0  # stamps drained here, not by the send that asked
        self._watched: dict[int, tuple[socket.socket, Any, tuple[Any, ...]]] = {}
        self._epoll = select.epoll() if hasattr(select, "epoll") else None
        self._thread: threading.Thread | None = None
        self._running = False
        if self._epoll is not None:
            self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)  # close() wakes the wait
            self._epoll.register(self._wake_fd, select.EPOLLIN)
            self._running = True
            self._thread = threading.Thread(target=self._run, name="netem-read", daemon=True)
            self._thread.start()

    @property
    def busy_polling(self) -> bool:
        """Whether the thread polls without waiting now (a datagram came within `busy_poll_ns`)."""
        return clock_ns() < self._busy_until_ns

    def watch(self, sock: socket.socket, callback: Any, *args: Any) -> None:
        """Call `callback(*args)` whenever `sock` has datagrams to read."""
        fd = sock.fileno()
        with self.lock:
            self._watched[fd] = (sock, callback, args)
            if self._epoll is None:
                self._loop.add_reader(fd, callback, *args)
            else:
                self._epoll.register(fd, select.EPOLLIN)

    def unwatch(self, sock: socket.socket) -> None:
        """Stop watching `sock` (before it is closed)."""
        fd = sock.fileno()
        with self.lock:
            if self._watched.pop(fd, None) is None or fd < 0:
                return
            if self._epoll is None:
                self._loop.remove_reader(fd)
            else:
                with contextlib.suppress(OSError, ValueError):
                    self._epoll.unregister(fd)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (not holding `lock`, which a last wake-up may wait for), stop watching."""
        if self._thread is not None:
            self._running = False
            os.eventfd_write(self._wake_fd, 1)
            self._thread.join(timeout_s)
            self._thread = None
        for sock, _, _ in list(self._watched.values()):
            self.unwatch(sock)
        if self._epoll is not None and not self._epoll.closed:
            self._epoll.close()
            os.close(self._wake_fd)

    def _run(self) -> None:
        epoll, lock = self._epoll, self.lock
        assert epoll is not None  # the thread runs only where there is one
        while self._running:
            wait_s = 0.0 if self.busy_poll_ns and clock_ns() < self._busy_until_ns else IDLE_WAIT_S
            try:
                ready = epoll.poll(wait_s, READ_BATCH)
                if not ready or not self._running:
                    continue
                with lock:
                    got = self._read(ready)
                if got and self.busy_poll_ns:
                    self._busy_until_ns = clock_ns() + self.busy_poll_ns
            except Exception as exc:  # whatever went wrong, the thread reads on
                self._events.warning("internal_error", "read thread: %s: %s", type(exc).__name__, exc)

    def _read(self, ready: list[tuple[int, int]]) -> bool:
        """Run the callbacks of the sockets in `ready`; whether any had datagrams."""
        got = False
        for fd, mask in ready:
            entry = self._watched.get(fd)
            if entry is None:
                continue  # the wake-up's descriptor, or a socket closed since the wait returned
            sock, callback, args = entry
            try:
                if mask & select.EPOLLIN:
                    got = True
                    callback(*args)
                elif mask & select.EPOLLERR:
                    stamp = read_tx_stamp(sock)
                    if stamp is not None:
                        self.stray[fd] = stamp
                        self.stray_stamps += 1
                    sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)  # reading it clears it
            except Exception as exc:  # one socket's trouble must not stop the others' reads
                self._events.warning("internal_error", "reading fd %d: %s: %s", fd, type(exc).__name__, exc)
        return got


class SharedThreads:
    """One read thread and one release thread, with their lock, for the proxies of one process
    that are created at run time (the Toxiproxy API's): the threads do not grow in number with
    the proxies (each had its own two: 64 proxies, 129 threads). They start with the first
    proxy that starts and stop with the last that stops.

    What the proxies then share: the lock (one proxy's reads wait for another's), the release
    thread's error counts and its lead (every proxy sends on the same host), and the fast path
    of a link without impairment, which leaves from the read thread only while no copy of any
    proxy is due (else it goes through the release thread, in order)."""

    def __init__(self, spin_ns: int = DEFAULT_SPIN_NS, busy_poll_ns: int = 0) -> None:
        self.scheduler = ReleaseScheduler(spin_ns=spin_ns, clock=clock_ns)
        self.lock = threading.RLock()
        self.events = RateLimitedLog(log)
        self.stray: dict[int, int] = {}  # transmit stamps the read thread drained, by descriptor
        self.busy_poll_ns = busy_poll_ns
        self._reader: ReadThread | None = None
        self.users = 0  # proxies started and not yet stopped

    def acquire(self, loop: asyncio.AbstractEventLoop) -> ReadThread:
        """The read thread for one more proxy (both threads started if they are not)."""
        if self._reader is None:
            self._reader = ReadThread(loop, self.events, self.lock, self.stray, self.busy_poll_ns)
        self.scheduler.start()
        self.users += 1
        return self._reader

    def release(self) -> None:
        """One proxy fewer; the last one stops both threads."""
        self.users -= 1
        if self.users <= 0 and self._reader is not None:
            self._reader.close()
            self._reader = None
            self.scheduler.stop()


class Mapping:
    """One client's NAT entry: its own upstream socket."""

    def __init__(self, client_addr: Sockaddr, sock: socket.socket, now_ns: int) -> None:
        self.client_addr = client_addr
        self.sock = sock
        self.last_active_ns = now_ns
        self.pending = 0  # copies in the scheduler that use this mapping's socket
        self.reading = False  # its socket is watched for reading (`ReadThread`)
        self.rx: _RxSocket | None = None


class UdpProxy:
    """The proxy. `await start()`, then `await stop()`; runs on the current event loop."""

    def __init__(self, config: ProxyConfig, threads: SharedThreads | None = None) -> None:
        self.config = config
        self.events = RateLimitedLog(log)
        self.threads = threads  # shared with other proxies of this process, or None: its own
        self.scheduler = (
            ReleaseScheduler(spin_ns=config.spin_ns, clock=clock_ns) if threads is None else threads.scheduler
        )
        # Held by the read thread for each wake-up's reads, and by whatever else changes what
        # they use (profiles, mappings) or reads it whole (statistics): reentrant, as those nest.
        self.lock = threading.RLock() if threads is None else threads.lock
        self.kernel_clock = KernelClock()
        # Transmit stamps the read thread drained, by descriptor.
        self._stray_stamps: dict[int, int] = {} if threads is None else threads.stray
        up_rng, down_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(2))
        # One process carries both directions, so a shared medium is one server object.
        server = SharedServer() if config.shared_medium else None
        self.up, self.down = (
            Link(
                name,
                profile,
                rng,
                self.scheduler,
                self.events,
                server,
                self.kernel_clock,
                self._stray_stamps,
                self.lock,
            )
            for name, profile, rng in (
                ("up", config.up_profile, up_rng),
                ("down", config.down_profile, down_rng),
            )
        )
        self.mappings: dict[Sockaddr, Mapping] = {}
        self.expired_mappings = 0
        self.evicted_mappings = 0  # closed to make room for a new client in a full table
        self.started_ns = clock_ns()
        self.kernel_timestamps = False  # every socket so far granted SO_TIMESTAMPNS
        self.kernel_drop_counter = False  # ... and SO_RXQ_OVFL
        self._listen_sock: socket.socket | None = None
        self._listen_rx: _RxSocket | None = None
        # The read thread's one receive buffer: datagrams are copied out of it at their size.
        self._rx_view = memoryview(bytearray(min(config.max_datagram_bytes, MAX_UDP_PAYLOAD_BYTES) + 1))
        self._upstream_sockaddr: Sockaddr | None = None
        self._upstream_family: int = socket.AF_INET
        self._expiry_task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._watch: ReadThread | None = None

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
        self.kernel_timestamps, self.kernel_drop_counter = enable_rx_options(sock)
        sock.bind(sockaddr)
        if _is_own_listen(self._upstream_sockaddr, sock.getsockname()):
            sock.close()
            upstream = self.config.upstream
            raise ProxyLoopError(
                f"upstream {upstream.host}:{upstream.port} is this proxy's own listen address: "
                "every datagram would come back to it, forever"
            )
        self._listen_sock = sock
        if self.threads is not None:
            self._watch = self.threads.acquire(self._loop)
        else:
            self.scheduler.start()
            self._watch = ReadThread(
                self._loop, self.events, self.lock, self._stray_stamps, self.config.busy_poll_ns
            )
        self._listen_rx = _RxSocket(sock, self.up)
        self._watch.watch(sock, self._read_listen)
        self._expiry_task = asyncio.create_task(self._expire_idle_mappings())

    async def stop(self) -> None:
        """Stop releasing (copies still due are not sent) and close every socket."""
        if self._expiry_task is not None:
            self._expiry_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._expiry_task
        if self.threads is not None:
            await self._stop_shared()
            return
        if self._watch is not None:
            self._watch.close()  # first: no read may use a socket closed below
        self.scheduler.stop()
        with self.lock:
            for mapping in list(self.mappings.values()):
                self._close_mapping(mapping)
        if self._listen_sock is not None and self._listen_sock.fileno() >= 0:
            self._listen_sock.close()

    async def _stop_shared(self) -> None:
        """`stop` with threads shared: this proxy's sockets leave the read thread and close, its
        copies still due are dropped when their time comes; the threads go on for the others."""
        assert self.threads is not None
        with self.lock:
            for link in self.links.values():
                link.closed = True
            for mapping in list(self.mappings.values()):
                self._close_mapping(mapping)
            if self._listen_sock is not None and self._listen_sock.fileno() >= 0:
                if self._watch is not None:
                    self._watch.unwatch(self._listen_sock)
                self._listen_sock.close()
        if self._watch is not None:
            self._watch = None
            self.threads.release()

    # -- reading --------------------------------------------------------------

    def _drain(self, rx: _RxSocket) -> Iterator[tuple[bytes, Sockaddr, int]]:
        """Read up to READ_BATCH datagrams from `rx`: each with its sender and kernel arrival time.

        A generator, so that a datagram that may leave at once does so before the next read
        (the last of which finds the socket empty: a system call and an exception).
        """
        read_ns = clock_ns()
        kclock = self.kernel_clock
        kclock.refresh(read_ns)
        offset_ns = kclock.offset_ns
        view = self._rx_view
        limit = self.config.max_datagram_bytes
        for nbytes, ancdata, flags, addr in self._received(rx):
            arrival_ns = rx.arrival_ns(ancdata, offset_ns, read_ns)
            if nbytes > limit or flags & MSG_TRUNC:
                rx.link.count_drop("oversize")
                self.events.warning("oversize", "more than %d bytes on the %s socket", limit, rx.link.name)
                continue
            yield bytes(view[:nbytes]), addr, arrival_ns

    def _received(self, rx: _RxSocket) -> Iterator[tuple[int, list[tuple[int, int, bytes]], int, Any]]:
        """What `rx` holds, READ_BATCH datagrams at most, as `recvmsg_into` gives them: each read
        into the receive buffer when the one before is done with."""
        recv, buffers = rx.sock.recvmsg_into, [self._rx_view]
        for _ in range(READ_BATCH):
            try:
                yield recv(buffers, ANCILLARY_BYTES, MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                # An ICMP error (port unreachable when the upstream is down) is reported on
                # the next read: not a datagram, just noted.
                self.events.warning("icmp_error", "%s socket: %s", rx.link.name, exc)

    def _offer_batch(self, link: Link, batch: list[Arrival]) -> None:
        try:
            link.offer_many(batch)
        except Exception as exc:  # nothing a peer sends may stop the proxy
            link.count_drop("internal_error", len(batch))
            self.events.warning("internal_error", "%s batch: %s: %s", link.name, type(exc).__name__, exc)

    def _forward_listen(self, rx: _RxSocket) -> None:
        """The empty profile with nothing queued: each datagram is sent on before anything else.

        The send comes straight after its read, from the receive buffer (no copy), with one
        clock read between them (the send time, which also bounds the kernel's arrival stamp);
        the bookkeeping (arrival stamp, mapping activity, statistics) follows the send, so a
        datagram waits only for its own two system calls, as through a bare relay.
        """
        mono = time.monotonic_ns  # clock_ns() without the call through it
        offset_ns = self.kernel_clock.offset_ns
        view = self._rx_view
        limit = self.config.max_datagram_bytes
        mappings = self.mappings
        upstream = self._upstream_sockaddr
        assert upstream is not None  # resolved by start, before any datagram is read
        up = self.up
        results: list[tuple[int, int] | str] = []
        read_ns = 0
        for nbytes, ancdata, flags, addr in self._received(rx):
            read_ns = mono()
            mapping = mappings.get(addr)
            outcome: str | None = "unsent"
            if mapping is not None and nbytes <= limit and not flags & MSG_TRUNC:
                try:
                    mapping.sock.sendto(view[:nbytes], upstream)
                    sent_ns = (read_ns + mono()) // 2  # the middle of the call (see SendPath.estimate)
                    outcome = None
                except BlockingIOError:
                    outcome = "send_buffer_full"
                except OSError:
                    pass  # sent again below, through the path that handles errors
            arrival_ns = rx.arrival_ns(ancdata, offset_ns, read_ns)
            if outcome is None:
                mapping.last_active_ns = arrival_ns  # type: ignore[union-attr]  # sent: it exists
                results.append((arrival_ns, sent_ns))
                continue
            if nbytes > limit or flags & MSG_TRUNC:
                up.count_drop("oversize")
                self.events.warning("oversize", "more than %d bytes on the %s socket", limit, rx.link.name)
                continue
            if outcome == "send_buffer_full":
                results.append(outcome)
                continue
            try:
                if mapping is None:
                    mapping = self._open_mapping(addr, arrival_ns)
                    if mapping is None:
                        continue
                mapping.last_active_ns = arrival_ns
                up.send_now(bytes(view[:nbytes]), arrival_ns, mapping.sock, upstream, results)
            except Exception as exc:  # nothing a peer sends may stop the proxy
                up.count_drop("internal_error")
                self.events.warning(
                    "internal_error", "client datagram from %s: %s: %s", addr, type(exc).__name__, exc
                )
        up.record_sent_now(results)
        if read_ns:
            self.kernel_clock.refresh(read_ns)  # after the sends: this wake-up used the last offset

    def _read_listen(self) -> None:
        assert self._listen_rx is not None  # registered by start()
        up = self.up
        if up.can_forward_now():
            self._forward_listen(self._listen_rx)
            return
        arrivals: list[Arrival] = []
        for data, addr, arrival_ns in self._drain(self._listen_rx):
            try:
                mapping = self.mappings.get(addr)
                if mapping is None:
                    if arrivals:  # a new client's socket: what came before goes first
                        self._offer_batch(up, arrivals)
                        arrivals = []
                    mapping = self._open_mapping(addr, arrival_ns)
                    if mapping is None:
                        continue
                mapping.last_active_ns = arrival_ns
                arrivals.append((data, arrival_ns, mapping.sock, self._upstream_sockaddr, mapping))
            except Exception as exc:  # nothing a peer sends may stop the proxy
                self.up.count_drop("internal_error")
                self.events.warning(
                    "internal_error", "client datagram from %s: %s: %s", addr, type(exc).__name__, exc
                )
        if arrivals:
            self._offer_batch(up, arrivals)

    def _read_upstream(self, mapping: Mapping, rx: _RxSocket) -> None:
        assert self._listen_sock is not None  # replies come only once started
        listen, client = self._listen_sock, mapping.client_addr
        upstream = self._upstream_sockaddr
        assert upstream is not None  # resolved by start
        arrivals: list[Arrival] = []
        for data, source, arrival_ns in self._drain(rx):
            if source[:2] != upstream[:2]:  # only the upstream's replies go back to the client
                self.down.count_drop("foreign_source")
                continue
            arrivals.append((data, arrival_ns, listen, client, None))
        if arrivals:
            mapping.last_active_ns = arrivals[-1][1]
            self._offer_batch(self.down, arrivals)

    # -- datagrams ------------------------------------------------------------

    def from_client(self, data: bytes, addr: Sockaddr, arrival_ns: int | None = None) -> None:
        """A datagram from a client (arrived at `arrival_ns`, default now): into the up direction."""
        with self.lock:
            now_ns = clock_ns() if arrival_ns is None else arrival_ns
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
            self.up.offer(data, now_ns, mapping.sock, self._upstream_sockaddr, mapping)

    def from_upstream(self, data: bytes, mapping: Mapping, arrival_ns: int | None = None) -> None:
        """A reply from the upstream on a mapping's socket: into the down direction, to its client."""
        with self.lock:
            now_ns = clock_ns() if arrival_ns is None else arrival_ns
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
            # The idlest of the EVICTION_SAMPLE longest open (the table keeps the order they
            # opened in): a scan of the whole table for every new client made a flood of
            # spoofed sources cost O(table) a datagram, and the proxy fell seconds behind
            # every real client (100% loss for 10 s after 20k sources in 2 s).
            oldest = itertools.islice(self.mappings.values(), EVICTION_SAMPLE)
            idlest = min(oldest, key=lambda m: (m.pending > 0, m.last_active_ns))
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
            stamps, counter = enable_rx_options(sock)
            self.kernel_timestamps &= stamps
            self.kernel_drop_counter &= counter
            # Not connected: a connected UDP socket takes the upstream's ICMP errors (port
            # unreachable while it restarts) as socket errors that fail its next read or send;
            # replies from anyone but the upstream are dropped when read instead.
        except OSError as exc:
            self.up.count_drop("upstream_unreachable")
            self.events.warning("upstream_unreachable", "%s", exc)
            return None
        mapping = Mapping(addr, sock, now_ns)
        mapping.rx = _RxSocket(sock, self.down)
        self.mappings[addr] = mapping
        assert self._watch is not None  # set by start(), before any mapping opens
        self._watch.watch(sock, self._read_upstream, mapping, mapping.rx)
        mapping.reading = True
        return mapping

    def _close_mapping(self, mapping: Mapping) -> None:
        self.mappings.pop(mapping.client_addr, None)
        if mapping.reading and self._watch is not None:
            self._watch.unwatch(mapping.sock)
        mapping.reading = False
        mapping.sock.close()

    def expire_idle(self, now_ns: int) -> int:
        """Close mappings idle longer than the timeout (none with copies still due)."""
        with self.lock:
            limit_ns = int(self.config.idle_timeout_s * 1e9)
            idle = [
                m for m in self.mappings.values() if now_ns - m.last_active_ns > limit_ns and m.pending == 0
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

    # -- control --------------------------------------------------------------

    def reset(self) -> None:
        """Zero the statistics and restore the profiles (and seeds) the proxy started with."""
        with self.lock:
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

    def sync_socket_drops(self) -> None:
        """Count drops the kernel made at the sockets since their last datagram (/proc/net/udp).

        The `SO_RXQ_OVFL` counter rides on the next datagram read, so drops at the end of a
        burst would wait for one; /proc shows them at once.
        """
        drops = proc_socket_drops()
        if not drops:
            return
        sockets = [self._listen_rx] + [m.rx for m in self.mappings.values()]
        for rx in sockets:
            if rx is not None and rx.inode in drops:
                rx.saw_drops(drops[rx.inode])

    def stats(self) -> dict[str, Any]:
        """Uptime, mappings and both directions' statistics, as JSON-ready data."""
        with self.lock:  # the read thread opens mappings and counts drops
            self.sync_socket_drops()
        kclock = self.kernel_clock
        return {
            "rx_timestamps": "kernel" if self.kernel_timestamps else "event_loop",
            "rx_drop_counter": "kernel" if self.kernel_drop_counter else "proc",
            "clock_offset": {
                "realtime_minus_monotonic_ns": kclock.offset_ns,
                "bracket_ns": kclock.bracket_ns,
                "resamples": kclock.resamples,
                "steps": kclock.steps,
            },
            "uptime_s": round((clock_ns() - self.started_ns) / 1e9, 3),
            "mappings": len(self.mappings),
            "expired_mappings": self.expired_mappings,
            "evicted_mappings": self.evicted_mappings,
            "events_logged": dict(self.events.counts),
            "release_errors": self.scheduler.errors,
            "release_errors_by_reason": self.scheduler.error_counts(),
            "send_path": {name: link.path.snapshot() for name, link in self.links.items()},
            "stray_tx_stamps": 0 if self._watch is None else self._watch.stray_stamps,
            "up": self.up.stats.snapshot(),
            "down": self.down.stats.snapshot(),
        }

    def profiles(self) -> dict[str, str]:
        """Both directions' profiles in canonical netem syntax."""
        return {"up": self.up.profile.text, "down": self.down.profile.text}


def _udp_socket(family: int) -> socket.socket:
    sock = socket.socket(family, socket.SOCK_DGRAM)
    sock.setblocking(False)
    enable_tx_stamps(sock)  # where refused, the stamped sends find none and stop asking
    # The *FORCE options pass net.core.[rw]mem_max (privileged); else the plain ones, capped.
    for forced, option in ((getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF),
                           (getattr(socket, "SO_SNDBUFFORCE", 32), socket.SO_SNDBUF)):  # fmt: skip
        try:
            sock.setsockopt(socket.SOL_SOCKET, forced, SOCKET_BUFFER_BYTES)
        except OSError:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER_BYTES)
    return sock
