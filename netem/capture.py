"""What a receiver on the wire sees of the proxy: a tcpdump capture on loopback, matched by payload.

The proxy's own `/stats` time a datagram from its kernel receive timestamp to where
its copy crossed the interface (the kernel's transmit stamp, netem.send_path); a capture times it
from the moment the sender's datagram crossed the loopback interface to the moment the
proxy's copy did, with one clock (the kernel's) for both. Each datagram sent through
carries a unique payload, so its two appearances in the capture are paired by payload
alone.

`Capture` runs `tcpdump -i lo` (root, or CAP_NET_RAW) writing nanosecond timestamps
to a pcap file. Not in immediate mode: there, every packet wakes tcpdump from inside the
sender's system call, which on a virtual machine adds 10-35 µs to the very send path being
measured (a bare `sendto` reaches the capture 22 µs after the call begins, 12 µs without
it, at 1 kpps here). Buffered, the kernel hands tcpdump whole blocks, stamping each packet
as it passes all the same; a block is handed over when full or after libpcap's timeout,
so stopping waits `FLUSH_S` first. On `lo` a datagram is stamped where the kernel queues
it for receipt, the same stamp the receiving socket's `SO_TIMESTAMPNS` reads.
`read_pcap` reads the file (Ethernet or Linux "cooked" framing, IPv4/IPv6,
UDP only); `match_delays` pairs datagrams to the proxy with those it sent on.
"""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

_PCAP_MAGIC_NS = 0xA1B23C4D  # pcap with nanosecond timestamps
_PCAP_MAGIC_US = 0xA1B2C3D4
_LINKTYPE_ETHERNET = 1
_LINKTYPE_LINUX_SLL = 113
_LINKTYPE_NULL = 0
_LINKTYPE_RAW = 101
# libpcap's block timeout under tcpdump is 1 s: after that the kernel hands over a part-full
# block, so nothing captured is left behind when the capture stops.
FLUSH_S = 1.2


@dataclass(frozen=True)
class Datagram:
    """One UDP datagram in a capture: when (ns since the epoch, the kernel's clock), ports, payload."""

    ts_ns: int
    src_port: int
    dst_port: int
    payload: bytes


def unavailable_reason() -> str | None:
    """Why a capture cannot be taken here (no tcpdump, not root), or None when it can."""
    if shutil.which("tcpdump") is None:
        return "tcpdump is not installed (apt-get install tcpdump)"
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        return "capturing on loopback needs root"
    return None


class Capture:
    """`with Capture(ports) as cap:` … traffic …; then `cap.datagrams()`. Bounded: `max_s`."""

    def __init__(self, ports: list[int], snap_bytes: int = 512, max_s: float = 120.0) -> None:
        self.ports = ports
        self.snap_bytes = snap_bytes
        self.max_s = max_s
        self._dir = tempfile.TemporaryDirectory(prefix="netem-capture-")
        self.path = Path(self._dir.name) / "lo.pcap"
        self._proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Capture:
        expression = " or ".join(f"port {p}" for p in self.ports)
        # -U: each block is written as it comes; no --immediate-mode (see the module's docstring);
        # -B: a large capture buffer, so the capture itself drops nothing at tens of kpps.
        args = ["timeout", str(int(self.max_s)), "tcpdump", "-i", "lo", "-n", "-U",
                "-B", "65536", "--time-stamp-precision=nano", "-s", str(self.snap_bytes),
                "-w", str(self.path),
                f"udp and ({expression})"]  # fmt: skip
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        # tcpdump says "listening on lo" once the capture is armed.
        assert self._proc.stderr is not None
        deadline = time.monotonic() + 10
        line = b""
        while time.monotonic() < deadline:
            line = self._proc.stderr.readline()
            if b"listening on" in line or not line:
                break
        if b"listening on" not in line:
            self._stop()
            raise RuntimeError(f"tcpdump did not start: {line.decode(errors='replace').strip()}")
        return self

    def _stop(self) -> None:
        if self._proc is None:
            return
        if self._proc.poll() is None:
            time.sleep(FLUSH_S)  # the last block handed over (see FLUSH_S)
            self._proc.send_signal(signal.SIGINT)  # tcpdump flushes and closes the file on SIGINT
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        if self._proc.stderr is not None:
            self._proc.stderr.close()

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.05)  # the last packets reach the file
        self._stop()

    def datagrams(self) -> list[Datagram]:
        """The UDP datagrams captured, in capture order."""
        return read_pcap(self.path)

    def close(self) -> None:
        """Remove the capture file."""
        self._dir.cleanup()


def read_pcap(path: Path) -> list[Datagram]:
    """The UDP datagrams of a pcap file (classic format, microsecond or nanosecond timestamps)."""
    data = path.read_bytes()
    if len(data) < 24:
        return []
    magic = struct.unpack_from("<I", data)[0]
    endian = "<"
    if magic not in (_PCAP_MAGIC_NS, _PCAP_MAGIC_US):
        endian = ">"
        magic = struct.unpack_from(">I", data)[0]
    if magic not in (_PCAP_MAGIC_NS, _PCAP_MAGIC_US):
        raise ValueError(f"{path}: not a pcap file")
    frac_ns = 1 if magic == _PCAP_MAGIC_NS else 1000
    linktype = struct.unpack_from(endian + "I", data, 20)[0] & 0xFFFF
    record = struct.Struct(endian + "IIII")
    out: list[Datagram] = []
    offset = 24
    while offset + record.size <= len(data):
        sec, frac, caplen, _ = record.unpack_from(data, offset)
        offset += record.size
        frame = data[offset : offset + caplen]
        offset += caplen
        parsed = _udp(frame, linktype)
        if parsed is not None:
            out.append(Datagram(sec * 1_000_000_000 + frac * frac_ns, *parsed))
    return out


def _udp(frame: bytes, linktype: int) -> tuple[int, int, bytes] | None:
    if linktype == _LINKTYPE_ETHERNET:
        ethertype, ip = struct.unpack_from(">H", frame, 12)[0], frame[14:]
    elif linktype == _LINKTYPE_LINUX_SLL:
        ethertype, ip = struct.unpack_from(">H", frame, 14)[0], frame[16:]
    elif linktype in (_LINKTYPE_RAW, _LINKTYPE_NULL):
        ip = frame if linktype == _LINKTYPE_RAW else frame[4:]
        ethertype = 0x86DD if ip and ip[0] >> 4 == 6 else 0x0800
    else:
        return None
    if ethertype == 0x0800 and len(ip) >= 20 and ip[9] == 17:
        udp = ip[(ip[0] & 0x0F) * 4 :]
    elif ethertype == 0x86DD and len(ip) >= 40 and ip[6] == 17:
        udp = ip[40:]
    else:
        return None
    if len(udp) < 8:
        return None
    src, dst, length = struct.unpack_from(">HHH", udp)
    return src, dst, udp[8:length]


def match_delays(datagrams: list[Datagram], proxy_port: int, upstream_port: int) -> dict[bytes, int]:
    """Delay (ns) from each datagram sent to `proxy_port` to its copy sent on to `upstream_port`.

    Keyed by payload; a payload seen more than once on the way in is left out (it cannot be
    paired), and so is one that never came out (lost).
    """
    arrived: dict[bytes, int] = {}
    repeated: set[bytes] = set()
    for d in datagrams:
        if d.dst_port == proxy_port:
            if d.payload in arrived:
                repeated.add(d.payload)
            arrived[d.payload] = d.ts_ns
    delays: dict[bytes, int] = {}
    for d in datagrams:
        key = d.payload
        if d.dst_port == upstream_port and key in arrived and key not in delays and key not in repeated:
            delays[key] = d.ts_ns - arrived[key]
    return delays


def wait_floor_ms(count: int = 300, period_s: float = 0.001) -> list[float]:
    """The machine's floor: how late (ms) a bare loop wakes for `count` deadlines `period_s` apart.

    The same wait as the release thread's (timer slack lowered, a timed sleep), with no
    sockets and no event loop: whatever it shows is the host's scheduling, which no
    process here beats. Ratios to it say what the proxy adds beyond the machine.
    """
    from netem.scheduler import lower_timer_slack

    lower_timer_slack()
    lateness_ms = []
    start_ns = time.monotonic_ns() + int(period_s * 1e9)
    for i in range(count):
        due_ns = start_ns + int(i * period_s * 1e9)
        remaining_ns = due_ns - time.monotonic_ns()
        if remaining_ns > 0:
            time.sleep(remaining_ns / 1e9)
        lateness_ms.append((time.monotonic_ns() - due_ns) / 1e6)
    return lateness_ms


_RELAY_SOURCE = """
import socket, sys, time
upstream = ("127.0.0.1", int(sys.argv[1]))
inbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
inbound.bind(("127.0.0.1", 0))
outbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print(inbound.getsockname()[1], flush=True)
inbound.settimeout(float(sys.argv[2]))
deadline = time.monotonic() + float(sys.argv[3])
while time.monotonic() < deadline:
    try:
        data = inbound.recv(65536)
    except socket.timeout:
        break
    outbound.sendto(data, upstream)
"""


class BareRelay:
    """The floor of any userspace UDP relay here: a bare Python loop, blocking `recv` then `sendto`.

    Its own process, as the proxy is, forwarding to 127.0.0.1:`upstream_port`; it exits
    after `idle_s` without a datagram or `max_s` in all. A capture of it says what the
    host costs a datagram that must wake a process and go through its two system calls.
    """

    def __init__(self, upstream_port: int, idle_s: float = 10.0, max_s: float = 120.0) -> None:
        self.args = [sys.executable, "-c", _RELAY_SOURCE, str(upstream_port), str(idle_s), str(max_s)]
        self.port = 0
        self._proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> BareRelay:
        self._proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout is not None
        self.port = int(self._proc.stdout.readline())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
            if self._proc.stdout is not None:
                self._proc.stdout.close()
