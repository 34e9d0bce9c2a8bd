"""The size of a message's datagram, computed without encoding it.

`datagram_bytes(sender, message)` equals `len(Codec(sender, key, epoch).encode(message))`
for every message the codec accepts (tests/wire/test_sizes.py checks it against the
codec), at a fraction of the cost: the simulator sizes every datagram it puts on a
link, and packing plus an HMAC per datagram would slow it by several percent.

It counts the UDP payload only, as the proxy does: the proxy's `rate` serialises
`len(data)` of each datagram it receives (netem/proxy.py → LinkModel.submit), so a
simulated and a real-time run load a link with the same bytes. A profile adds the
UDP/IP (and link-layer) headers with netem's own PACKETOVERHEAD, `rate 64kbit 28`
(netem/SEMANTICS.md), in both modes alike.

The arithmetic follows the codec and msgpack's packer, which picks the shortest form:
the envelope `[version, sender, stream, epoch, seq, sent_ns, payload]`, each float a
float64 (9 bytes), each int 1, 2, 3, 5 or 9 bytes by its value, each array a 1-byte
header under 16 items and 3 bytes up to 65535, each name a fixstr (1 byte + its
characters), and the 32-byte MAC.

Sizes depend on values: a simulated clock starts at 0, so its times pack 4 bytes
shorter (uint32) for a run's first 4.3 s, where the services' monotonic clocks are
always past 2**32 ns; a `clocks.*.offset_s` of 5 s or more removes the difference.
"""

from __future__ import annotations

import dataclasses
from typing import Final

from wiremote.nodes.messages import Message
from wiremote.wire.codec import MAC_BYTES, STREAM_OF, STREAMS
from wiremote.wire.codec import Message as WireMessage

__all__ = ["REALTIME_EPOCH", "array_header_bytes", "datagram_bytes", "int_bytes"]

# The services' default epoch is the wall clock in ns (services/base.py), which
# msgpack packs as a uint64 like any value of 2**32 and above.
REALTIME_EPOCH: Final = 1 << 62

# Per field annotation: how its value is sized.
_FLOAT, _INT, _FLOATS, _INTS, _APPLIED = range(5)
_KIND = {
    "float": _FLOAT,
    "int": _INT,
    "tuple[float, ...]": _FLOATS,
    "tuple[int, ...]": _INTS,
    "tuple[AppliedCommand, ...]": _APPLIED,
}
_FLOAT_BYTES = 9
_APPLIED_FIXED_BYTES = 1 + 2 * _FLOAT_BYTES  # an applied command's array header and its two speeds


# msgpack's length of an integer by its bit length: a non-negative v by v.bit_length()
# (fixint up to 7 bits, then uint8, 16, 32, 64), a negative one by (~v).bit_length()
# (fixint down to -32, i.e. 5 bits, then int8, 16, 32, 64). A table lookup and one C
# call per int, where a chain of comparisons in Python costs several times that.
_UINT_BYTES = tuple(
    1 if n <= 7 else 2 if n <= 8 else 3 if n <= 16 else 5 if n <= 32 else 9 for n in range(65)
)
_NINT_BYTES = tuple(
    1 if n <= 5 else 2 if n <= 7 else 3 if n <= 15 else 5 if n <= 31 else 9 for n in range(64)
)


def int_bytes(value: int) -> int:
    """msgpack's length of an int64: fixint, (u)int8, 16, 32 or 64."""
    return _UINT_BYTES[value.bit_length()] if value >= 0 else _NINT_BYTES[(~value).bit_length()]


def array_header_bytes(length: int) -> int:
    """msgpack's length of an array header: fixarray, array16 or array32."""
    return 1 if length < 16 else 3 if length < 0x10000 else 5


def _str_bytes(text: str) -> int:
    n = len(text.encode())
    return 1 + n if n < 32 else 2 + n if n < 0x100 else 3 + n


def _layout(cls: type[WireMessage]) -> tuple[int, tuple[tuple[str, int], ...]]:
    """(the bytes that do not depend on the values, the fields whose size does)."""
    stream = STREAM_OF[cls]
    payload = [
        (f.name, _KIND[str(f.type)]) for f in dataclasses.fields(cls) if f.name not in ("seq", "sent_ns")
    ]
    fixed = (
        array_header_bytes(7)  # the envelope
        + int_bytes(1)  # PROTOCOL_VERSION
        + _str_bytes(stream)
        + array_header_bytes(len(payload))
        + _FLOAT_BYTES * sum(1 for _, kind in payload if kind == _FLOAT)
        + MAC_BYTES
    )
    return fixed, tuple((name, kind) for name, kind in payload if kind != _FLOAT)


_LAYOUT = {cls: _layout(cls) for cls in STREAMS.values()}
_SENDER_BYTES: dict[str, int] = {}


def datagram_bytes(sender: str, message: Message, epoch: int = REALTIME_EPOCH) -> int:
    """The length of the datagram `Codec(sender, key, epoch).encode(message)` would give."""
    fixed, fields = _LAYOUT[type(message)]
    name = _SENDER_BYTES.get(sender)
    if name is None:
        name = _SENDER_BYTES[sender] = _str_bytes(sender)
    seq, sent_ns = message.seq, message.sent_ns
    size = fixed + name + int_bytes(epoch)
    # int_bytes written out where it runs per message or per item (a call costs more).
    size += _UINT_BYTES[seq.bit_length()] if seq >= 0 else _NINT_BYTES[(~seq).bit_length()]
    size += _UINT_BYTES[sent_ns.bit_length()] if sent_ns >= 0 else _NINT_BYTES[(~sent_ns).bit_length()]
    for field, kind in fields:
        value = getattr(message, field)
        if kind == _INT:
            size += _UINT_BYTES[value.bit_length()] if value >= 0 else _NINT_BYTES[(~value).bit_length()]
        elif kind == _FLOATS:
            size += array_header_bytes(len(value)) + _FLOAT_BYTES * len(value)
        elif kind == _INTS:
            size += array_header_bytes(len(value))
            for v in value:
                size += _UINT_BYTES[v.bit_length()] if v >= 0 else _NINT_BYTES[(~v).bit_length()]
        else:  # applied commands: [source_seq, applied_ns, left, right] each
            size += array_header_bytes(len(value)) + _APPLIED_FIXED_BYTES * len(value)
            for a in value:
                s, t = a.source_seq, a.applied_ns
                size += _UINT_BYTES[s.bit_length()] if s >= 0 else _NINT_BYTES[(~s).bit_length()]
                size += _UINT_BYTES[t.bit_length()] if t >= 0 else _NINT_BYTES[(~t).bit_length()]
    return size
