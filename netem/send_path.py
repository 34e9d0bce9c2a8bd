"""When a datagram the proxy sends crosses the interface: the kernel's transmit stamp.

A capture (tcpdump) stamps a datagram inside the sender's `sendto`, where the kernel hands
it to the device: on `lo` here 4-12 µs after the call begins at 1 kpps, 17-22 µs under a
capture in immediate mode (netem.capture), tens of µs on a loaded host. Two things need
that moment:

- `/stats`: a copy's delay is arrival to crossing, as a receiver on the wire sees it;
- the release: a copy due at t should cross at t, so its release begins `lead_ns` earlier.

The kernel reports it when asked (`SO_TIMESTAMPING`, the software transmit stamp, taken in
the device's transmit routine beside the capture's tap: on `lo` the two agree to 0.1-1 µs).
A stamp costs a system call on the sending thread and wakes the event loop (it queues on
the socket's error queue, which polls as an error), so a path asks for one at most every
`STAMP_EVERY_NS`: every datagram at 1 kpps, a sample at higher rates. A send without a
stamp crossed its call's start plus the median latency of the recent stamped sends
(before any: the middle of its call). Should the event loop drain a stamp first (it
polled as an error before the sending thread got back), it hands it over (`stray`).

The lead is feedback on what the stamps measure: each window of `LEAD_WINDOW` stamped
releases moves it by their median lateness (crossing − due), so that the median copy
crosses at its due time, where a receiver's capture sees it. The lead then covers all a
release takes from its begin to the wire (the release thread's work, the kernel's send
path, a capture's tap: 10-40 µs on this host), whatever makes it up; the copies spread
about the due time by that path's jitter, early as well as late, and none crosses more
than the lead before it (at most `MAX_LEAD_NS`). Only releases whose send began by their
due time (plus `ON_TIME_SLACK_NS`) inform it: one late for another reason (a late
wake-up, a queue) says nothing of the path. Where stamps are missing (an older kernel, a
device that stamps after the call returns), the lead stays 0 and every copy's release
begins at its due time, as netem's does.
"""

from __future__ import annotations

import errno
import socket
import struct
import time
from typing import Any

# Linux's socket option and flags (include/uapi/linux/net_tstamp.h); the socket module
# exports none of them.
SO_TIMESTAMPING = getattr(socket, "SO_TIMESTAMPING", 37)
SOF_TIMESTAMPING_TX_SOFTWARE = 1 << 1
SOF_TIMESTAMPING_SOFTWARE = 1 << 4
SOF_TIMESTAMPING_OPT_TSONLY = 1 << 11  # the stamp alone, not a copy of the datagram
SOF_TIMESTAMPING_OPT_RX_FILTER = 1 << 17  # no stamp on received datagrams (Linux 5.12+)
# Plain ints, not the socket module's MsgFlag members: an operator on an IntFlag runs the enum
# module's Python code (0.6 µs warm here, several after a wake-up), on every datagram.
MSG_ERRQUEUE = int(getattr(socket, "MSG_ERRQUEUE", 0x2000))
# Every send is non-blocking whatever the socket's mode: a full send buffer must drop a datagram
# (counted), never stall the thread that sends.
MSG_DONTWAIT = int(getattr(socket, "MSG_DONTWAIT", 0x40))
MSG_TRUNC = int(getattr(socket, "MSG_TRUNC", 0x20))  # a datagram longer than the buffer
# The per-send request (a control message of sendmsg, Linux 4.17+).
TX_STAMP_REQUEST = [(socket.SOL_SOCKET, SO_TIMESTAMPING, struct.pack("=I", SOF_TIMESTAMPING_TX_SOFTWARE))]
# A stamp's error-queue message: a timestamp, the three stamps and the extended error with
# the offender's address (IPv6 the largest), with room to spare.
ERRQUEUE_ANCILLARY_BYTES = 512
TIMESPEC = struct.Struct("@ll")  # a struct timespec: two native longs
# A received datagram's extra control message (three timespecs) where the kernel cannot
# filter it out.
RX_STAMP_ANCILLARY_BYTES = socket.CMSG_SPACE(3 * TIMESPEC.size)

STAMP_EVERY_NS = 500_000
LEAD_WINDOW = 32
ON_TIME_SLACK_NS = 50_000
MAX_LEAD_NS = 200_000
# A stamp more than this outside its call belongs to another send (or the clock's offset moved).
STAMP_SLACK_NS = 5_000
# Stamped sends that found no stamp of their own, none ever found, before a path stops asking.
GIVE_UP_AFTER = 64

_monotonic_ns = time.monotonic_ns


def enable_tx_stamps(sock: socket.socket) -> bool:
    """Let `sock` report software transmit stamps of the sends that ask (`TX_STAMP_REQUEST`)."""
    base = SOF_TIMESTAMPING_SOFTWARE | SOF_TIMESTAMPING_OPT_TSONLY
    for flags in (base | SOF_TIMESTAMPING_OPT_RX_FILTER, base):
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPING, flags)
            return True
        except OSError:
            continue
    return False


def read_tx_stamp(sock: socket.socket) -> int | None:
    """Drain `sock`'s error queue; the newest software transmit stamp in it (CLOCK_REALTIME ns)."""
    stamp = None
    for _ in range(8):  # a few stale ones at most (a send that was stamped after its call)
        try:
            _, ancdata, _, _ = sock.recvmsg(1, ERRQUEUE_ANCILLARY_BYTES, MSG_ERRQUEUE | MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:
            break  # a queued socket error (ICMP) is the next read's to report, as before
        for level, kind, cdata in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPING and len(cdata) >= TIMESPEC.size:
                sec, nsec = TIMESPEC.unpack_from(cdata)  # [0]: software; [1], [2]: hardware
                if sec or nsec:
                    stamp = sec * 1_000_000_000 + nsec
    return stamp


def _median_of_full_window(window: list[int], value: int) -> int | None:
    """Add `value` to `window`; once it holds LEAD_WINDOW values, their median, and it starts afresh."""
    window.append(value)
    if len(window) < LEAD_WINDOW:
        return None
    window.sort()
    median = window[len(window) // 2]
    window.clear()
    return median


class SendPath:
    """Sends a link's datagrams and says when each crossed; learns the lead of its releases.

    Used by one thread at a time (the release thread, or a reading thread when the link
    forwards at once, which it does only while nothing is queued).
    """

    __slots__ = (
        "lead_ns",
        "latency_ns",
        "stamped",
        "missed",
        "enabled",
        "stray",
        "_next_stamp_ns",
        "_latencies",
        "_lateness",
    )

    def __init__(self, enabled: bool = True, stray: dict[int, int] | None = None) -> None:
        self.lead_ns = 0  # how long before its due time a release begins
        self.latency_ns = 0  # median call start to crossing of the recent stamped sends; 0: none yet
        self.stamped = 0  # sends timed by the kernel's stamp
        self.missed = 0  # sends that asked for a stamp and found none of their own
        self.enabled = enabled  # whether sends still ask
        # Stamps the read thread drained, by socket descriptor (netem.proxy.ReadThread).
        self.stray: dict[int, int] = {} if stray is None else stray
        self._next_stamp_ns = 0
        self._latencies: list[int] = []
        self._lateness: list[int] = []

    def send(
        self, sock: socket.socket, data: Any, addr: Any, offset_ns: int, due_ns: int | None = None
    ) -> int:
        """Send `data` to `addr` (None: the socket is connected); when it crossed, monotonic ns.

        `offset_ns` is CLOCK_REALTIME − CLOCK_MONOTONIC (the proxy's `KernelClock`); `due_ns`,
        a release's due time: only a release asks for stamps (they time it and teach the
        lead); a send without one (the loop's at-once forwarding) is estimated. Raises what
        the send raises, having sent nothing.
        """
        before_ns = _monotonic_ns()
        if due_ns is None or not self.enabled or before_ns < self._next_stamp_ns:
            if addr is None:
                sock.send(data, MSG_DONTWAIT)
            else:
                sock.sendto(data, MSG_DONTWAIT, addr)
            return self.estimate(before_ns, _monotonic_ns() - before_ns)
        self._next_stamp_ns = before_ns + STAMP_EVERY_NS
        try:
            if addr is None:
                sock.sendmsg([data], TX_STAMP_REQUEST, MSG_DONTWAIT)
            else:
                sock.sendmsg([data], TX_STAMP_REQUEST, MSG_DONTWAIT, addr)
        except OSError as exc:
            if exc.errno not in (errno.EINVAL, errno.EOPNOTSUPP):
                raise
            self.enabled = False  # the kernel takes no per-send request: send as before
            return self.send(sock, data, addr, offset_ns, due_ns)
        after_ns = _monotonic_ns()
        realtime_ns = read_tx_stamp(sock)
        if realtime_ns is None:
            realtime_ns = self.stray.pop(sock.fileno(), None)
        if realtime_ns is not None:
            crossed_ns = realtime_ns - offset_ns
            if before_ns - STAMP_SLACK_NS <= crossed_ns <= after_ns + STAMP_SLACK_NS:
                self.stamped += 1
                self.learn(max(crossed_ns - before_ns, 0))
                if before_ns <= due_ns + ON_TIME_SLACK_NS:
                    self.learn_lateness(crossed_ns - due_ns)
                return crossed_ns
        self.missed += 1
        if not self.stamped and self.missed >= GIVE_UP_AFTER:
            self.enabled = False  # stamps never come inside the call here: stop paying for them
        return self.estimate(before_ns, after_ns - before_ns)

    def estimate(self, before_ns: int, call_ns: int) -> int:
        """When a send without a stamp crossed: its start plus the usual latency (within the call)."""
        latency_ns = self.latency_ns
        if latency_ns and latency_ns < call_ns:
            return before_ns + latency_ns
        return before_ns + call_ns // 2

    def learn(self, latency_ns: int) -> None:
        """A stamped send crossed `latency_ns` after its call began."""
        if not self.latency_ns:
            self.latency_ns = latency_ns
        median_ns = _median_of_full_window(self._latencies, latency_ns)
        if median_ns is not None:
            self.latency_ns = median_ns

    def learn_lateness(self, lateness_ns: int) -> None:
        """A release whose send began on time crossed `lateness_ns` after its due time (< 0: early)."""
        median_ns = _median_of_full_window(self._lateness, lateness_ns)
        if median_ns is not None:
            self.lead_ns = min(max(self.lead_ns + median_ns, 0), MAX_LEAD_NS)

    def snapshot(self) -> dict[str, int | bool]:
        """What `/stats` shows of the path."""
        return {
            "tx_stamps": self.enabled,
            "stamped": self.stamped,
            "missed": self.missed,
            "latency_ns": self.latency_ns,
            "lead_ns": self.lead_ns,
        }
