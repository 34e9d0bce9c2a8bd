"""`wiremote echo`: a UDP reflector that sends each datagram back to its source.

With `stamp=True` it appends its receive time (8 bytes, big-endian unsigned
nanoseconds of its own monotonic clock) to the reflected datagram, so a prober
that wants four timestamps has the third. Datagrams longer than
`max_datagram_bytes` are dropped and counted; nothing a peer sends stops it.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from collections import Counter
from typing import Any, cast

log = logging.getLogger(__name__)

STAMP = struct.Struct(">Q")


class EchoProtocol(asyncio.DatagramProtocol):
    """Sends every datagram back to its sender, optionally with our receive time appended."""

    def __init__(self, stamp: bool = False, max_datagram_bytes: int = 65499) -> None:
        self.stamp = stamp
        self.max_datagram_bytes = max_datagram_bytes
        self.reflected = 0
        self.dropped: Counter[str] = Counter()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        """Keep the datagram transport to reply on."""
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        """Reflect one datagram; a failure is counted, never raised."""
        try:
            assert self.transport is not None  # connection_made comes first
            if len(data) > self.max_datagram_bytes:
                self.dropped["oversize"] += 1
                return
            if self.stamp:
                data = data + STAMP.pack(time.monotonic_ns())
            self.transport.sendto(data, addr)
            self.reflected += 1
        except Exception as exc:  # a peer must not be able to stop the reflector
            self.dropped["send_error"] += 1
            if self.dropped["send_error"] <= 5:
                log.warning("echo to %s failed: %s", addr, exc)

    def error_received(self, exc: Exception) -> None:
        """Count an ICMP error (a peer that went away)."""
        self.dropped["icmp_error"] += 1

    def summary(self) -> str:
        """One line: datagrams reflected and dropped by reason."""
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "none"
        return f"echo: reflected {self.reflected}, dropped {dropped}"


async def start_echo(
    host: str, port: int, stamp: bool = False, max_datagram_bytes: int = 65499
) -> tuple[asyncio.DatagramTransport, EchoProtocol]:
    """Start a reflector on host:port on the running loop."""
    loop = asyncio.get_running_loop()
    return await loop.create_datagram_endpoint(
        lambda: EchoProtocol(stamp, max_datagram_bytes), local_addr=(host, port)
    )
