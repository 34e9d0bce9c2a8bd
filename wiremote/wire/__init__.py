"""The wire format: the msgpack codec with HMAC, anti-replay and staleness checks, and the shared key.

The codec and the datagram sizes (`sizes`) are pure; `keys` reads the key from a file or the
environment for the shells. The package re-exports each module's `__all__`.
"""

from __future__ import annotations

from wiremote.wire.codec import (
    INSECURE_KEY,
    LEAD_GROWTH_DIVISOR,
    LEAD_NS,
    LIFESPAN_NS,
    MAC_BYTES,
    MAX_APPLIED,
    MAX_BINS,
    MAX_DATAGRAM_BYTES,
    MAX_ECHOES,
    MIN_KEY_BYTES,
    NETWORK_STREAMS,
    PROTOCOL_VERSION,
    REASONS,
    STREAM_OF,
    STREAMS,
    SYNC_STREAMS,
    UNCLOCKED_STREAMS,
    WINDOW,
    Codec,
    Message,
    PeerClockView,
    ProtocolError,
    ReplayWindow,
    TruthPose,
    decode_body,
    encode_body,
)
from wiremote.wire.keys import KeyMissing, load_key
from wiremote.wire.sizes import REALTIME_EPOCH, array_header_bytes, datagram_bytes, int_bytes

__all__ = [
    # codec
    "INSECURE_KEY",
    "LEAD_GROWTH_DIVISOR",
    "LEAD_NS",
    "LIFESPAN_NS",
    "MAC_BYTES",
    "MAX_APPLIED",
    "MAX_BINS",
    "MAX_DATAGRAM_BYTES",
    "MAX_ECHOES",
    "MIN_KEY_BYTES",
    "NETWORK_STREAMS",
    "PROTOCOL_VERSION",
    "REASONS",
    "STREAMS",
    "STREAM_OF",
    "SYNC_STREAMS",
    "UNCLOCKED_STREAMS",
    "WINDOW",
    "Codec",
    "Message",
    "PeerClockView",
    "ProtocolError",
    "ReplayWindow",
    "TruthPose",
    "decode_body",
    "encode_body",
    # keys
    "KeyMissing",
    "load_key",
    # sizes
    "REALTIME_EPOCH",
    "array_header_bytes",
    "datagram_bytes",
    "int_bytes",
]
