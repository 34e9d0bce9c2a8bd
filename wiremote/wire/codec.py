"""The wire format: versioned msgpack, HMAC-SHA256, anti-replay, staleness.

Pure: no sockets, no clocks, no files (the receive time and the key come in as arguments).

A datagram is

    body = msgpack [version, sender, stream, epoch, seq, sent_ns, [field, ...]]
    datagram = body ‖ HMAC-SHA256(key, body)          (the tag is the last 32 bytes)

- `version` is PROTOCOL_VERSION; anything else is "malformed".
- `sender` names the node ("camera", "controller", "robot"); the receiver trusts it
  only because the MAC covers it. Peers are identified by it, not by the source
  address (datagrams come through proxies).
- `stream` is the message type's wire name (STREAMS); `seq` and `sent_ns` are the
  message's own fields, hoisted into the envelope; the payload holds the other
  fields in the dataclass's declaration order (AppliedCommand as 4-element arrays).
- `epoch` identifies one run of the sending process (the shell passes its start
  time): a restarted sender begins with seq 0 under a higher epoch, which resets
  the receiver's window. A sender's epoch changes only once its current one has
  been silent EPOCH_SILENCE_NS, so a datagram under another epoch (however high)
  cannot displace a process that is still sending; the epoch before is kept, so a
  process displaced during an outage takes its place back.

Decoding checks, in this order, and raises `ProtocolError` with one `reason`:

1. size ≤ MAX_DATAGRAM_BYTES, before anything is parsed ("malformed");
2. the MAC, in constant time, before the body is unpacked ("auth");
3. msgpack structure, types, finite floats, ranges, lengths ("malformed");
4. the sender's epoch (above), and a 64-entry sliding window per (sender, stream),
   as in RFC 4303 §3.4.3 and DTLS (RFC 6347 §4.1.2.6): a seq seen before or older
   than the window ("replay"), unless it was sent after everything accepted (a seq
   jump ahead, not a replay: the window starts anew there);
5. age ("stale"): outside its stream's time window (LIFESPAN_NS, LEAD_NS). Checks,
   both in the receiver's clock where possible:
   - against the newest message accepted on the same (sender, stream): a
     message sent more than the lifespan before it is stale. Needs no clock
     estimate (both times are the sender's), so it works from the first datagram;
   - where the receiver has a synchronised estimate of the sender's clock
     (`clocks`, a PeerClock per sender, typically the node's own), its age on
     arrival, now − to_local(sent_ns), must be within ±lifespan. Clock-sync
     streams skip this one: a wrong estimate must not block its own repair; so
     does `truth`, stamped with the robot host's monotonic clock, not its node's;
   - on every stream, a message must not lead the receiver's estimate of the
     sender's clock by more than the stream's bound (LEAD_NS): the estimate is
     the largest sent_ns − now over the stream's accepted messages (the least
     delayed arrival), so a timestamp far in the future cannot become the newest
     and make every later real one stale. The bound widens by half the time since
     the stream's latest acceptance: a reference set by a delayed first arrival (a
     backlog at start) repairs itself, a far-future timestamp never passes.

`decode(..., streams=...)` refuses ("malformed") a stream the socket does not carry:
the camera's truth port takes only `truth`, the network ports everything else.

The window is updated only after every check has passed, so a forged or
malformed datagram cannot move it. `--insecure` uses INSECURE_KEY, a published
key: the format stays the same, but it authenticates nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any, Final, Protocol, TypeAlias

import msgpack
import msgspec

from wiremote.model.slip import MAX_BINS  # entries of a slip-model tuple
from wiremote.nodes.cuts import STAGE_MESSAGE_TYPES
from wiremote.nodes.messages import (
    SYNC_LIFESPAN_NS,
    AppliedCommand,
    ModelledPose,
    Observation,
    PlannedWheelCommand,
    PoseEstimate,
    PredictedPose,
    RelayedObservation,
    RobotStatus,
    StatusEcho,
    SyncReply,
    SyncRequest,
    TargetedPose,
    WheelCommand,
)
from wiremote.nodes.messages import Message as NodeMessage
from wiremote.topology import NODES

__all__ = [
    "INSECURE_KEY",
    "LIFESPAN_NS",
    "MAC_BYTES",
    "MAX_APPLIED",
    "MAX_BINS",
    "MAX_DATAGRAM_BYTES",
    "MAX_ECHOES",
    "MIN_KEY_BYTES",
    "PROTOCOL_VERSION",
    "REASONS",
    "STREAMS",
    "STREAM_OF",
    "SYNC_STREAMS",
    "LEAD_GROWTH_DIVISOR",
    "LEAD_NS",
    "NETWORK_STREAMS",
    "BINDING_STREAMS",
    "CARRIED",
    "STAGE_STREAMS",
    "Streams",
    "carried_to",
    "Parsed",
    "UNCLOCKED_STREAMS",
    "Message",
    "TruthPose",
    "WINDOW",
    "Codec",
    "PeerClockView",
    "ProtocolError",
    "ReplayWindow",
    "decode_body",
    "encode_body",
]


@dataclass(frozen=True, slots=True)
class TruthPose:
    """Robot service → camera service (simulation only): the world's true pose after a tick.

    `sent_ns` is the robot host's monotonic clock (the world's time), not the robot node's
    clock; the wheel speeds are the actual ones now in force (with slip)."""

    seq: int
    sent_ns: int
    x_mm: float
    y_mm: float
    theta_rad: float
    left_mm_s: float
    right_mm_s: float


# Every message the codec carries: the nodes' and the truth channel's.
Message: TypeAlias = NodeMessage | TruthPose

PROTOCOL_VERSION: Final = 1
MAC_BYTES: Final = 32  # HMAC-SHA256
_SHA256_BLOCK: Final = 64  # bytes: HMAC pads its key to the hash's block
# Largest datagram accepted or produced: a RobotStatus with MAX_APPLIED changes is
# ~1.4 kB; well under a 1500-byte Ethernet MTU, so nothing is ever IP-fragmented.
MAX_DATAGRAM_BYTES: Final = 1400
MAX_APPLIED: Final = 32  # AppliedCommand entries in one RobotStatus
MAX_ECHOES: Final = 32  # stage messages echoed in one RobotStatus
MAX_NAME_CHARS: Final = 32
MAX_ABS_FLOAT: Final = 1e12  # no position, speed or angle on the wire comes close
INT64_MIN: Final = -(1 << 63)
INT64_MAX: Final = (1 << 63) - 1
WINDOW: Final = 64  # anti-replay window, in sequence numbers
INSECURE_KEY: Final = b"wiremote-insecure-published-key"
MIN_KEY_BYTES: Final = 16

REASONS: Final = ("malformed", "auth", "replay", "stale")

# Each wire stream by name: a frozen dataclass of wiremote.nodes.messages (the stage messages
# are built there from their parts, so mypy sees them as Any), or TruthPose.
STREAMS: Final[dict[str, type[Any]]] = {
    "observation": Observation,
    "relayed_observation": RelayedObservation,
    "pose_estimate": PoseEstimate,
    "modelled_pose": ModelledPose,
    "predicted_pose": PredictedPose,
    "targeted_pose": TargetedPose,
    "wheel_command": WheelCommand,
    "planned_wheel_command": PlannedWheelCommand,
    "status": RobotStatus,
    "status_echo": StatusEcho,
    "sync_request": SyncRequest,
    "sync_reply": SyncReply,
    "truth": TruthPose,
}
STREAM_OF: Final = {cls: name for name, cls in STREAMS.items()}
SYNC_STREAMS: Final = frozenset({"sync_request", "sync_reply"})
# Not judged by the node's estimate of the sender's clock (see the module text).
UNCLOCKED_STREAMS: Final = SYNC_STREAMS | {"truth"}
# What crosses the network under study; `truth` has its own port.
NETWORK_STREAMS: Final = frozenset(STREAMS) - {"truth"}
# The stage stream's message types: one per cut, and cut 5's planned one (wiremote.nodes.cuts).
STAGE_STREAMS: Final = frozenset(STREAM_OF[cls] for cls in STAGE_MESSAGE_TYPES)
# Which streams each sender sends to each receiver (the services' links, every cut): a datagram
# of another stream, or from a sender with no link to the receiver, is refused as "malformed"
# (not carried here), so that one authentic datagram replayed to the wrong port moves nothing.
CARRIED: Final[dict[tuple[str, str], frozenset[str]]] = {
    ("camera", "controller"): frozenset({"observation"}) | SYNC_STREAMS,
    ("controller", "camera"): SYNC_STREAMS,
    ("controller", "robot"): STAGE_STREAMS | {"status_echo"} | SYNC_STREAMS,
    ("robot", "controller"): frozenset({"status"}) | SYNC_STREAMS,
}
# The streams a sender sends to one receiver alone: only their datagrams move the receiver's
# record of where the sender is (a sync datagram gives only a first one). A sync request goes
# to every peer a node synchronises with, under one sequence, so one captured on its way to
# one peer is new to another.
BINDING_STREAMS: Final = NETWORK_STREAMS - SYNC_STREAMS


def carried_to(receiver: str) -> dict[str, frozenset[str]]:
    """Per sender, the streams it sends to `receiver` (CARRIED)."""
    return {sender: streams for (sender, to), streams in CARRIED.items() if to == receiver}


# How long a message stays useful (ns). Stage messages and status are superseded
# every tick; a sync exchange stays valid for a couple of seconds.
LIFESPAN_NS: Final = {name: 500_000_000 for name in STREAMS} | {
    "sync_request": SYNC_LIFESPAN_NS,
    "sync_reply": SYNC_LIFESPAN_NS,
}
# How far a message may lead the receiver's estimate of the sender's clock (ns), the largest
# sent_ns − now accepted on the stream: a time far ahead, once the newest, would make every
# real message after it stale. Every stream has one, so that it holds before the clock is
# synchronised and on the streams that are not judged by that estimate. At most the lifespan:
# a message that leads by the bound leaves the real ones sent after it fresh. The truth channel
# is one loopback or LAN hop sent every robot tick: 100 ms is far beyond its jitter; a sync
# exchange lives 2 s.
LEAD_NS: Final = LIFESPAN_NS | {
    "truth": 100_000_000,
    "sync_request": 1_000_000_000,
    "sync_reply": 1_000_000_000,
}
# The bound widens by 1/LEAD_GROWTH_DIVISOR of the time since the stream last accepted a message,
# so a reference set by a delayed first arrival (a socket's backlog at start) repairs itself
# within about twice its error. While real messages flow the widening stays a few ms; a
# timestamp far in the future stays refused.
LEAD_GROWTH_DIVISOR: Final = 2
# A sender's epoch changes (a restarted process, §4 of PROTOCOL.md) only once its current one
# has been silent this long (ns): a process that is still sending cannot be displaced by a
# datagram under another epoch, however high. A restart takes longer than this.
EPOCH_SILENCE_NS: Final = 500_000_000


class ProtocolError(ValueError):
    """A received datagram was refused; `reason` is one of REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def _malformed(detail: str) -> ProtocolError:
    return ProtocolError("malformed", detail)


# --- field checkers --------------------------------------------------------------------


# The checkers take what msgpack unpacked (Any) and return it typed, or raise.
def _int(value: Any, low: int = INT64_MIN, high: int = INT64_MAX) -> int:
    if type(value) is not int or not low <= value <= high:
        raise _malformed(f"expected an integer in [{low}, {high}], got {type(value).__name__}")
    return value


def _float(value: Any) -> float:
    # A NaN fails both comparisons, an infinity the bound: one test for finite and in range.
    if type(value) is float and -MAX_ABS_FLOAT <= value <= MAX_ABS_FLOAT:
        return value
    if type(value) is int and -MAX_ABS_FLOAT <= value <= MAX_ABS_FLOAT:
        return float(value)  # msgpack may carry 2.0 as an int if a sender chose to
    raise _malformed("expected a finite float")


def _signed_seq(value: Any) -> int:
    """A sequence number or −1 ("none yet")."""
    return _int(value, -1)


def _times(value: Any) -> tuple[int, ...]:
    """Echoed sequence numbers or receive times: non-negative int64s."""
    if type(value) is not list or len(value) > MAX_ECHOES:
        raise _malformed(f"expected at most {MAX_ECHOES} integers")
    return tuple([_int(v, 0) for v in value])


def _floats(value: Any) -> tuple[float, ...]:
    if type(value) is not list or len(value) > MAX_BINS:
        raise _malformed(f"expected at most {MAX_BINS} floats")
    return tuple([_float(v) for v in value])


def _applied(value: Any) -> tuple[AppliedCommand, ...]:
    if type(value) is not list or len(value) > MAX_APPLIED:
        raise _malformed(f"expected at most {MAX_APPLIED} applied commands")
    out = []
    for item in value:
        if type(item) is not list or len(item) != 4:
            raise _malformed("expected [source_seq, applied_ns, left, right]")
        source_seq, applied_ns, left, right = item
        out.append(AppliedCommand(_int(source_seq, -1), _int(applied_ns), _float(left), _float(right)))
    return tuple(out)


# Per annotation (the dataclasses use postponed annotations: they are strings).
_DECODE: dict[str, Callable[[Any], object]] = {
    "int": _int,
    "float": _float,
    "tuple[float, ...]": _floats,
    "tuple[int, ...]": _times,
    "tuple[AppliedCommand, ...]": _applied,
}
# Fields that may be −1 ("none yet"); every other int is a time or a count ≥ 0 or any int64.
_SIGNED_SEQ = {"source_seq", "obs_seq", "request_seq"}


# The encoders of a payload field, per annotation: what msgpack packs as PROTOCOL.md says
# (a float field always as a float64, even if a node set it to an int).
def _encode_applied(value: Any) -> list[list[Any]]:
    if len(value) > MAX_APPLIED:
        raise ValueError(f"{len(value)} applied commands > {MAX_APPLIED}")
    return [[a.source_seq, a.applied_ns, float(a.left_mm_s), float(a.right_mm_s)] for a in value]


def _encode_times(value: Any) -> list[int]:
    if len(value) > MAX_ECHOES:
        raise ValueError(f"{len(value)} echoes > {MAX_ECHOES}")
    return [int(v) for v in value]


def _encode_floats(value: Any) -> list[float]:
    if len(value) > MAX_BINS:
        raise ValueError(f"{len(value)} bins > {MAX_BINS}")
    return [float(v) for v in value]


_ENCODE: dict[str, Callable[[Any], object]] = {
    "int": int,
    "float": float,
    "tuple[float, ...]": _encode_floats,
    "tuple[int, ...]": _encode_times,
    "tuple[AppliedCommand, ...]": _encode_applied,
}


def _annotation_text(annotation: object) -> str:
    """A field's annotation as written: a string (postponed annotations), or a class where a
    compiled build (mypyc) has evaluated it."""
    return annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))


# Per stream: the payload's (field name, annotation), i.e. every field but seq and sent_ns.
_PAYLOAD: dict[str, tuple[tuple[str, str], ...]] = {
    name: tuple(
        (f.name, _annotation_text(f.type))
        for f in dataclasses.fields(cls)
        if f.name not in ("seq", "sent_ns")
    )
    for name, cls in STREAMS.items()
}
for _fields in _PAYLOAD.values():
    for _name, _type in _fields:
        assert _type in _DECODE, f"no wire encoding for {_name}: {_type}"
# Every message's first two fields are seq and sent_ns (hoisted into the envelope), so a
# message is built positionally: seq, sent_ns, then the payload in its order.
assert all([f.name for f in dataclasses.fields(cls)][:2] == ["seq", "sent_ns"] for cls in STREAMS.values())
# Per stream: (field name, its encoder) of each payload field, in order.
_ENCODERS: dict[str, tuple[tuple[str, Callable[[Any], object]], ...]] = {
    stream: tuple((name, _ENCODE[annotation]) for name, annotation in fields)
    for stream, fields in _PAYLOAD.items()
}
# Per stream: the checker of each payload field, in order (decode_body's inner loop).
_CHECKS: dict[str, tuple[Callable[[Any], object], ...]] = {
    stream: tuple(
        (_signed_seq if name in _SIGNED_SEQ else _int) if annotation == "int" else _DECODE[annotation]
        for name, annotation in fields
    )
    for stream, fields in _PAYLOAD.items()
}


def encode_body(sender: str, epoch: int, message: Message) -> bytes:
    """The envelope and payload, without the MAC (exposed for tests and tools)."""
    stream = STREAM_OF.get(type(message))
    if stream is None:
        raise TypeError(f"not a wire message: {type(message).__name__}")
    return _BODY_ENCODERS[stream](sender, epoch, message)


# The body's msgpack, by msgspec: the same bytes as msgpack.packb (the smallest int and str
# forms, float64, arrays; tests/vectors check them) at a sixth of its cost per datagram, which
# the simulator pays for every one. An Encoder keeps no state between calls, and encodes these
# built-in types in C without releasing the GIL: safe from the robot's two threads.
_pack: Final = msgspec.msgpack.Encoder().encode


def _body_encoder(stream: str) -> Callable[[str, int, Message], bytes]:
    """The body's encoder for one stream, written out field by field from _ENCODERS, as
    dataclasses writes a class's __init__: a loop over the fields with getattr costs half as
    much again per datagram, and the simulator encodes every one."""
    fields = _ENCODERS[stream]
    namespace: dict[str, Any] = {"_pack": _pack} | {f"_encode_{i}": enc for i, (_, enc) in enumerate(fields)}
    payload = ", ".join(f"_encode_{i}(message.{name})" for i, (name, _) in enumerate(fields))
    exec(  # noqa: S102 - the source is built from the dataclasses' field names only
        f"def encode(sender, epoch, message):\n"
        f"    return _pack([{PROTOCOL_VERSION!r}, sender, {stream!r}, epoch, message.seq,"
        f" message.sent_ns, [{payload}]])\n",
        namespace,
    )
    encoder: Callable[[str, int, Message], bytes] = namespace["encode"]
    return encoder


_BODY_ENCODERS: Final = {stream: _body_encoder(stream) for stream in _ENCODERS}


# What a receiver accepts: stream names, or per sender its stream names.
Streams: TypeAlias = Collection[str] | dict[str, Collection[str]]
# A datagram's authenticated contents: (sender, epoch, stream, message).
Parsed: TypeAlias = tuple[str, int, str, Message]


def decode_body(body: bytes) -> Parsed:
    """(sender, epoch, stream, message) from an authenticated body; raises ProtocolError("malformed")."""
    try:
        envelope = msgpack.unpackb(
            body,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=MAX_NAME_CHARS,
            max_bin_len=0,
            max_array_len=max(MAX_APPLIED, MAX_BINS, 16),
            max_map_len=0,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise _malformed(f"not msgpack: {type(e).__name__}") from None
    if type(envelope) is not list or len(envelope) != 7:
        raise _malformed("expected a 7-element envelope")
    version, sender, stream, epoch, seq, sent_ns, payload = envelope
    if version != PROTOCOL_VERSION or type(version) is not int:
        raise _malformed(f"unsupported version {version!r}")
    if type(sender) is not str or sender not in NODES:
        raise _malformed("unknown sender")
    if type(stream) is not str or stream not in STREAMS:
        raise _malformed("unknown stream")
    checks = _CHECKS[stream]
    if type(payload) is not list or len(payload) != len(checks):
        raise _malformed(f"expected {len(checks)} payload fields for {stream}")
    # The lengths are checked above.
    values: list[Any] = [check(value) for check, value in zip(checks, payload, strict=True)]
    return sender, _int(epoch, 0), stream, STREAMS[stream](_int(seq, 0), _int(sent_ns), *values)


class ReplayWindow:
    """RFC 4303-style sliding window: bit i of `bitmap` says `highest − i` was accepted."""

    __slots__ = ("highest", "bitmap")

    def __init__(self) -> None:
        self.highest = -1
        self.bitmap = 0

    def check(self, seq: int) -> bool:
        """True if seq is new and inside (or ahead of) the window. Does not change state."""
        if seq > self.highest:
            return True
        offset = self.highest - seq
        return offset < WINDOW and not (self.bitmap >> offset) & 1

    def behind(self, seq: int) -> bool:
        """True if seq is older than the window (not merely seen before)."""
        return self.highest - seq >= WINDOW

    def restart(self, seq: int) -> None:
        """The window anew at seq: its top was implausible (see Codec._accept)."""
        self.highest, self.bitmap = seq, 1

    def accept(self, seq: int) -> None:
        """Mark seq accepted, sliding the window forward if it is the newest."""
        if seq > self.highest:
            shift = seq - self.highest
            self.bitmap = ((self.bitmap << shift) | 1) & ((1 << WINDOW) - 1) if shift < WINDOW else 1
            self.highest = seq
        else:
            self.bitmap |= 1 << (self.highest - seq)


class _StreamState:
    __slots__ = (
        "epoch",
        "window",
        "newest_sent_ns",
        "lead_ref_ns",
        "accepted_now_ns",
        "window_floor_sent_ns",
    )

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch
        self.window = ReplayWindow()
        # When the window started anew: the newest time then. Anything sent no later belongs to
        # the window before, whose memory is gone: a replay.
        self.window_floor_sent_ns: int | None = None
        self.newest_sent_ns: int | None = None
        self.lead_ref_ns: int | None = None  # max(sent_ns − now) over accepted messages
        self.accepted_now_ns: int | None = None  # the receiver's time at the latest acceptance


class _PeerEpochs:
    """A sender's current epoch (its stream states are Codec._streams), when the receiver last
    accepted a datagram under it, and the one before with its stream states kept: a process
    displaced while silent (a link outage) by a datagram under another epoch takes its place
    back once that one falls silent, and its window still refuses its own replays."""

    __slots__ = ("epoch", "accepted_now_ns", "previous_epoch", "previous_streams")

    def __init__(self, epoch: int, now_ns: int) -> None:
        self.epoch = epoch
        self.accepted_now_ns = now_ns
        self.previous_epoch: int | None = None
        self.previous_streams: dict[str, _StreamState] = {}


class PeerClockView(Protocol):
    """What the codec reads of a sender's clock estimate (a wiremote.nodes.clock.PeerClock)."""

    @property
    def synced(self) -> bool:
        """Whether the estimate exists yet."""

    def to_local(self, peer_ns: int) -> int:
        """A time of the sender's clock in the receiver's, ns."""


class Codec:
    """One node's end of the protocol: encodes what it sends, checks what it receives.

    `clocks` maps a sender's name to its clock estimate (the node's PeerClocks);
    senders without one get only the clock-free checks.
    """

    def __init__(
        self,
        name: str,
        key: bytes,
        epoch: int = 0,
        clocks: Mapping[str, PeerClockView] | None = None,
        lifespan_ns: Mapping[str, int] | None = None,
    ):
        if name not in NODES:
            raise ValueError(f"unknown node name {name!r}")
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"key too short: {len(key)} bytes, need at least {MIN_KEY_BYTES}")
        self.name = name
        self.epoch = epoch
        self.clocks: Mapping[str, PeerClockView] = clocks if clocks is not None else {}
        # Per stream, what the age checks read: (lifespan, lead bound, judged by the clock
        # estimate); the lead bound is at most the lifespan.
        lifespans = LIFESPAN_NS | dict(lifespan_ns or {})
        self._bounds = {
            stream: (life, min(LEAD_NS[stream], life), stream not in UNCLOCKED_STREAMS)
            for stream, life in lifespans.items()
        }
        block = (hashlib.sha256(key).digest() if len(key) > _SHA256_BLOCK else key).ljust(
            _SHA256_BLOCK, b"\0"
        )
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in block))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in block))
        self._streams: dict[tuple[str, str], _StreamState] = {}  # under each sender's current epoch
        self._peers: dict[str, _PeerEpochs] = {}
        # Peers seen under a newer epoch (a restarted process): the shell tells its node,
        # whose ordering by seq and clock estimate belong to the old process.
        self.restarted: list[str] = []
        self.rejected: Counter[str] = Counter({reason: 0 for reason in REASONS})
        self.accepted = 0

    def _mac(self, body: bytes) -> bytes:
        # HMAC-SHA256 (RFC 2104) from copies of the two keyed states: the key's pads are hashed
        # once, not per datagram, in C calls only (1.2 µs a MAC here; hmac.digest 2.2 µs).
        inner = self._inner.copy()
        inner.update(body)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()

    def encode(self, message: Message) -> bytes:
        """The datagram for `message`: body and MAC; ValueError if over MAX_DATAGRAM_BYTES."""
        return self.seal(message)[0]

    def seal(self, message: Message) -> tuple[bytes, Parsed]:
        """The datagram for `message` (as `encode`) and what it parses to at a receiver."""
        body, parsed = self.seal_body(message)
        return self.sign(body), parsed

    def seal_body(self, message: Message) -> tuple[bytes, Parsed]:
        """As `seal`, but the datagram's body only: `sign` appends its MAC (MAC_BYTES long).
        ValueError if the datagram would be over MAX_DATAGRAM_BYTES. The simulator signs only a
        copy whose bytes a receiver reads (a corrupted one)."""
        stream = STREAM_OF.get(type(message))
        if stream is None:
            raise TypeError(f"not a wire message: {type(message).__name__}")
        body = _BODY_ENCODERS[stream](self.name, self.epoch, message)
        if len(body) + MAC_BYTES > MAX_DATAGRAM_BYTES:  # local misuse, not remote misbehaviour
            raise ValueError(
                f"{type(message).__name__} encodes to {len(body) + MAC_BYTES} bytes > {MAX_DATAGRAM_BYTES}"
            )
        return body, (self.name, self.epoch, stream, message)

    def sign(self, body: bytes) -> bytes:
        """The datagram of a body from `seal_body`: the body and its MAC."""
        return body + self._mac(body)

    def decode(
        self,
        data: bytes,
        now_ns: int,
        streams: Streams | None = None,
        parsed: Parsed | None = None,
    ) -> tuple[str, Message]:
        """(sender, message), or ProtocolError with the reason (also counted in `rejected`).

        `streams`, if given, are the only streams accepted (others are "malformed"): a
        collection of stream names, or per sender its streams (`carried_to`).
        `parsed`, if given, is what `data` is known to parse to, MAC checked: the simulator
        passes (sender, epoch, stream, message) of a datagram that arrives as its sender's
        codec encoded it (`encode` from `message`, whose round trip gives `message` back:
        tests/wire/test_codec.py), which spares the MAC and msgpack; every check of the
        envelope (stream, epoch, replay window, staleness) runs as for any datagram."""
        try:
            if parsed is None:
                parsed = self._parse(data)
            result = self._accept(parsed, now_ns, streams)
        except ProtocolError as e:
            self.rejected[e.reason] += 1
            raise
        self.accepted += 1
        return result

    def _parse(self, data: bytes) -> Parsed:
        """The MAC checked and the body parsed: (sender, epoch, stream, message)."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise _malformed("not bytes")
        size = len(data)
        if size > MAX_DATAGRAM_BYTES:
            raise _malformed(f"{size} bytes > {MAX_DATAGRAM_BYTES}")
        if size <= MAC_BYTES:
            raise _malformed(f"{size} bytes: too short")
        body, tag = bytes(data[:-MAC_BYTES]), bytes(data[-MAC_BYTES:])
        if not hmac.compare_digest(tag, self._mac(body)):
            raise ProtocolError("auth", "bad MAC")
        return decode_body(body)

    def _accept(self, parsed: Parsed, now_ns: int, streams: Streams | None) -> tuple[str, Message]:
        sender, epoch, stream, message = parsed
        seq, sent_ns = message.seq, message.sent_ns
        if streams is not None:
            if type(streams) is dict:  # per sender (a Mapping's isinstance costs more than this check)
                if stream not in streams.get(sender, ()):
                    raise _malformed(f"{sender}/{stream}: not carried to {self.name}")
            elif stream not in streams:
                raise _malformed(f"{sender}/{stream}: not carried here")
        peer = self._peers.get(sender)
        switching = peer is not None and epoch != peer.epoch  # another process of the sender
        if peer is None or not switching:
            state = self._streams.get((sender, stream))
        else:
            if epoch < peer.epoch and epoch != peer.previous_epoch:
                raise ProtocolError("replay", f"{sender}/{stream} epoch {epoch} < {peer.epoch}")
            if now_ns - peer.accepted_now_ns < EPOCH_SILENCE_NS:
                raise ProtocolError(
                    "replay", f"{sender}/{stream} epoch {epoch} while epoch {peer.epoch} is live"
                )
            state = peer.previous_streams.get(stream) if epoch == peer.previous_epoch else None
        if state is None:
            state = _StreamState(epoch)  # committed below, once everything has passed
        window = state.window
        window_anew = False
        if seq > window.highest:  # most datagrams: the newest of their stream (ReplayWindow.check)
            if state.window_floor_sent_ns is not None and sent_ns <= state.window_floor_sent_ns:
                raise ProtocolError("replay", f"{sender}/{stream} seq {seq}, sent before its window began")
        elif not window.check(seq):
            # Older than the window yet sent after everything accepted: no replay (a replayed
            # datagram was sent before the newest), but a window whose top was implausible (a
            # peer's seq jump): it starts anew here rather than lock the sender out.
            window_anew = (
                window.behind(seq) and state.newest_sent_ns is not None and sent_ns > state.newest_sent_ns
            )
            if not window_anew:
                raise ProtocolError("replay", f"{sender}/{stream} seq {seq}")
        elif state.window_floor_sent_ns is not None and sent_ns <= state.window_floor_sent_ns:
            raise ProtocolError("replay", f"{sender}/{stream} seq {seq}, sent before its window began")
        lifespan, lead_bound, judged_by_clock = self._bounds[stream]
        newest_sent_ns = state.newest_sent_ns
        clock = self.clocks.get(sender)
        # A restarted peer may run another clock: the old estimate cannot judge its age.
        clocked = judged_by_clock and clock is not None and clock.synced and not switching
        if newest_sent_ns is not None and sent_ns < newest_sent_ns - lifespan:
            if clocked and clock.to_local(newest_sent_ns) - now_ns > lifespan:  # type: ignore[union-attr]
                newest_sent_ns = None  # a newest time beyond belief (taken before the clock was known)
            else:
                raise ProtocolError(
                    "stale",
                    f"{sender}/{stream} sent {newest_sent_ns - sent_ns} ns before the newest",
                )
        if clocked:
            age = now_ns - clock.to_local(sent_ns)  # type: ignore[union-attr]
            if age > lifespan:
                raise ProtocolError("stale", f"{sender}/{stream} {age} ns old")
            if -age > lifespan:  # a time this far ahead would make every real message stale
                raise ProtocolError("stale", f"{sender}/{stream} {-age} ns ahead of the sender's clock")
        lead = sent_ns - now_ns
        lead_ref_ns = state.lead_ref_ns
        if lead_ref_ns is not None and state.accepted_now_ns is not None:
            lead_bound += max(0, now_ns - state.accepted_now_ns) // LEAD_GROWTH_DIVISOR
            if lead > lead_ref_ns + lead_bound:
                raise ProtocolError(
                    "stale", f"{sender}/{stream} {lead - lead_ref_ns} ns ahead of the sender's clock"
                )
        if window_anew:
            window.restart(seq)
            state.window_floor_sent_ns = state.newest_sent_ns
        else:
            window.accept(seq)
        if newest_sent_ns is None or sent_ns > newest_sent_ns:
            state.newest_sent_ns = sent_ns
        if lead_ref_ns is None or lead > lead_ref_ns:
            state.lead_ref_ns = lead
        state.accepted_now_ns = now_ns
        if peer is None:
            self._peers[sender] = peer = _PeerEpochs(epoch, now_ns)
        elif switching:
            self._switch_epoch(sender, peer, epoch)
        peer.accepted_now_ns = now_ns
        self._streams[(sender, stream)] = state
        return sender, message

    def is_newest(self, sender: str, stream: str, message: Message) -> bool:
        """Whether `message`, accepted, is the latest sent of its stream from `sender`."""
        state = self._streams.get((sender, stream))
        return state is not None and state.newest_sent_ns == message.sent_ns

    def _switch_epoch(self, sender: str, peer: _PeerEpochs, epoch: int) -> None:
        """`epoch` becomes the sender's current one, the current one the previous (its stream
        states kept); the node is told the sender restarted."""
        keys = [key for key in self._streams if key[0] == sender]
        current = {key[1]: self._streams.pop(key) for key in keys}
        if epoch == peer.previous_epoch:
            self._streams.update({(sender, stream): state for stream, state in peer.previous_streams.items()})
        peer.previous_epoch, peer.previous_streams = peer.epoch, current
        peer.epoch = epoch
        self.restarted.append(sender)
