"""`wiremote measure`: a UDP prober that records a delay series the proxy can replay.

It sends sequence-numbered, timestamped probes at a fixed rate to a peer that
reflects them (`wiremote echo`), matches each echo to its probe and takes the
round-trip time on its own monotonic clock, so the two hosts' clocks never meet.

The trace (`--out`) is a CSV with a header line, `t_s,delay_ms`, one row per
probe that came back, in send order: `t_s` is the probe's send time in seconds
from the first probe, `delay_ms` the ONE-WAY delay estimated as RTT/2 (exact
for a symmetric path; an asymmetric path splits its sum evenly). Lost probes
have no row and are counted in the summary. This is the format netem's
`trace FILE` extension replays.

Probe layout (big-endian): magic `WMP1`, u64 sequence number, u64 send time in
ns, then zero padding up to `size_bytes`. Anything else that arrives, echoes of
unknown probes and duplicates are ignored and counted.

Always bounded: at most rate × duration probes, and it stops waiting for late
echoes `wait_s` after the last probe.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

PROBE = struct.Struct(">4sQQ")
MAGIC = b"WMP1"
MIN_PROBE_BYTES = PROBE.size
MAX_PROBE_BYTES = 65507
MAX_RATE_HZ = 100_000
MIN_RATE_HZ = 0.001  # a probe every 1000 s; a rate near 0 would make the period overflow (1e-320 Hz)


@dataclass(frozen=True)
class MeasureConfig:
    """A measurement: the echo peer (host, port), the probe rate (Hz), duration (s), size and wait."""

    peer: tuple[str, int]
    rate_hz: float = 100.0
    duration_s: float = 10.0
    size_bytes: int = 64
    wait_s: float = 1.0  # how long to wait for late echoes after the last probe

    def __post_init__(self) -> None:
        if not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate must be in [{MIN_RATE_HZ}, {MAX_RATE_HZ}] Hz")
        if not 0 < self.duration_s <= 86400:
            raise ValueError("duration must be in (0, 86400] s")
        if not MIN_PROBE_BYTES <= self.size_bytes <= MAX_PROBE_BYTES:
            raise ValueError(f"size must be in [{MIN_PROBE_BYTES}, {MAX_PROBE_BYTES}] bytes")
        if not 0 <= self.wait_s <= 60:
            raise ValueError("wait must be in [0, 60] s")

    @property
    def probe_count(self) -> int:
        """How many probes the measurement sends."""
        return max(1, math.floor(self.rate_hz * self.duration_s))


@dataclass
class MeasureResult:
    """Per probe, its send time and round-trip time (ns), with the run's counts."""

    send_ns: NDArray[np.int64]  # per probe, our clock; 0 for probes not sent (interrupted)
    rtt_ns: NDArray[np.int64]  # per probe; -1 when no echo came back
    sent: int = 0
    ignored: int = 0  # datagrams that were not the echo of an outstanding probe
    interrupted: bool = False
    start_ns: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def received(self) -> int:
        """Probes whose echo came back."""
        return int((self.rtt_ns[: self.sent] >= 0).sum())

    @property
    def lost(self) -> int:
        """Probes sent whose echo never came back."""
        return self.sent - self.received

    def one_way_ms(self) -> NDArray[np.float64]:
        """The one-way delay (ms) of each answered probe, as half its round trip."""
        got = self.rtt_ns[: self.sent] >= 0
        return self.rtt_ns[: self.sent][got] / 2e6

    def summary(self) -> str:
        """One line: counts, loss and the one-way delay's median and 99th percentile."""
        one_way = self.one_way_ms()
        loss_pct = 100.0 * self.lost / self.sent if self.sent else 0.0
        text = f"measure: sent {self.sent}, received {self.received}, lost {self.lost} ({loss_pct:.2f}%)"
        if len(one_way):
            p50, p99 = np.percentile(one_way, [50, 99])
            text += f", one-way delay (RTT/2) p50 {p50:.3f} ms p99 {p99:.3f} ms"
        if self.ignored:
            text += f", ignored {self.ignored}"
        return text + (" (interrupted)" if self.interrupted else "")

    def write_trace(self, path: Path) -> int:
        """Write the `t_s,delay_ms` CSV; returns the number of rows."""
        got = np.flatnonzero(self.rtt_ns[: self.sent] >= 0)
        with open(path, "w", encoding="ascii") as out:
            out.write("t_s,delay_ms\n")
            for i in got:
                t_s = (self.send_ns[i] - self.start_ns) / 1e9
                out.write(f"{t_s:.6f},{self.rtt_ns[i] / 2e6:.4f}\n")
        return len(got)


class Prober:
    """Sends the probes of a measurement at their rate and matches the echoes (blocking)."""

    def __init__(self, config: MeasureConfig, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config
        self.clock = clock
        self.stop_requested = False  # set from a signal handler to end early

    def run(self) -> MeasureResult:
        """Probe until done (or `stop_requested`), then wait `wait_s` for late echoes."""
        cfg = self.config
        n = cfg.probe_count
        result = MeasureResult(np.zeros(n, dtype=np.int64), np.full(n, -1, dtype=np.int64))
        family = socket.AF_INET6 if ":" in cfg.peer[0] else socket.AF_INET
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            sock.connect(cfg.peer)
            sock.setblocking(False)
            padding = bytes(cfg.size_bytes - PROBE.size)
            period_ns = int(1e9 / cfg.rate_hz)
            start_ns = result.start_ns = self.clock()
            last_wait_end_ns = start_ns + n * period_ns + int(cfg.wait_s * 1e9)
            outstanding = 0
            while not self.stop_requested:
                now_ns = self.clock()
                if result.sent < n:
                    due_ns = start_ns + result.sent * period_ns
                    if now_ns >= due_ns:
                        self._send(sock, result, padding)
                        outstanding += 1
                        continue
                    timeout_ns = due_ns - now_ns
                else:
                    wait_end_ns = result.send_ns[n - 1] + int(cfg.wait_s * 1e9)
                    if outstanding <= 0 or now_ns >= min(wait_end_ns, last_wait_end_ns):
                        break
                    timeout_ns = wait_end_ns - now_ns
                readable, _, _ = select.select([sock], [], [], timeout_ns / 1e9)
                if readable:
                    outstanding -= self._receive_all(sock, result)
            result.interrupted = self.stop_requested
        return result

    def _send(self, sock: socket.socket, result: MeasureResult, padding: bytes) -> None:
        seq = result.sent
        send_ns = self.clock()
        # A probe the socket refuses is counted as lost: it never comes back.
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            sock.send(PROBE.pack(MAGIC, seq, send_ns) + padding)
        result.send_ns[seq] = send_ns
        result.sent += 1

    def _receive_all(self, sock: socket.socket, result: MeasureResult) -> int:
        matched = 0
        while True:
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return matched
            except ConnectionRefusedError:  # ICMP from a peer not listening
                continue
            now_ns = self.clock()
            if len(data) < PROBE.size:
                result.ignored += 1
                continue
            magic, seq, send_ns = PROBE.unpack_from(data)
            if (
                magic != MAGIC
                or seq >= result.sent
                or result.send_ns[seq] != send_ns
                or result.rtt_ns[seq] >= 0
            ):
                result.ignored += 1  # not ours, or corrupted, or a duplicate
                continue
            result.rtt_ns[seq] = now_ns - send_ns
            matched += 1
