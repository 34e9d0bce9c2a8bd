"""Fuzzing the two parsers that take outside input: they only ever raise their own error type.

- `wiremote.wire.codec`: every datagram a node receives. The decoder's contract is ProtocolError
  (a ValueError with a reason) for anything it does not accept, never another exception.
  Inputs: random bytes; random msgpack bodies given straight to the decoder behind the MAC
  check (what a peer holding the key could send), so the structural checks are reached;
  and mutations of valid datagrams.
- `netem.profile.parse_profile`: every profile given on the CLI, in a config or through the
  control API. Its contract is ProfileError (a ValueError naming the token). Inputs: random
  text, and random sequences of netem's own keywords, units and numbers.

Bounded: 2,000 examples per test in `make test` (the derandomized `ci` profile of tests/conftest.py),
more under `make fuzz` (the `fuzz` profile, random); no per-example deadline (a busy host must not fail it).
"""

from __future__ import annotations

import msgpack
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from netem.profile import ProfileError, parse_profile
from wiremote.nodes.messages import Observation, WheelCommand
from wiremote.wire.codec import Codec, ProtocolError, decode_body

KEY = b"k" * 32
FUZZ = settings(
    max_examples=max(2000, settings.default.max_examples),  # the loaded profile may ask for more
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def _decode(data: bytes) -> None:
    codec = Codec("robot", KEY, epoch=1)
    try:
        sender, message = codec.decode(data, now_ns=10**12)
    except ProtocolError as e:
        assert e.reason in ("malformed", "auth", "replay", "stale")
        assert codec.rejected[e.reason] == 1
        return
    assert sender in ("camera", "controller", "robot")


def _valid() -> list[bytes]:
    sender = Codec("controller", KEY, epoch=1)
    return [
        sender.encode(WheelCommand(seq=7, sent_ns=10**12, left_mm_s=100.0, right_mm_s=-50.0)),
        Codec("camera", KEY, epoch=1).encode(
            Observation(seq=1, sent_ns=10**12, capture_ns=10**12, x_mm=1.0, y_mm=2.0, theta_rad=0.5)
        ),
    ]


@FUZZ
@given(st.binary(max_size=1600))
def test_protocol_random_bytes(data):
    _decode(data)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**64), max_value=2**64 - 1)
    | st.floats(allow_nan=True) | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: (
        st.lists(children, max_size=8) | st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=30,
)  # fmt: skip
names = st.sampled_from(["camera", "controller", "robot", "x", ""])
streams = st.sampled_from(
    ["observation", "wheel_command", "sync_request", "sync_reply", "robot_status", "nope"]
)


@FUZZ
@given(
    st.one_of(
        msgpack_values,
        st.tuples(st.integers(0, 3), names, streams, *[msgpack_values] * 4).map(list),
    )
)
def test_protocol_authenticated_structure(value):
    try:
        body = msgpack.packb(value, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    try:
        decode_body(body)
    except ProtocolError as e:
        assert e.reason == "malformed"


@FUZZ
@given(st.data())
def test_protocol_mutated_datagrams(data):
    datagram = bytearray(data.draw(st.sampled_from(_valid())))
    for _ in range(data.draw(st.integers(1, 8))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        if op == "flip" and datagram:
            i = data.draw(st.integers(0, len(datagram) - 1))
            datagram[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "cut" and datagram:
            del datagram[data.draw(st.integers(0, len(datagram) - 1)) :]
        else:
            i = data.draw(st.integers(0, len(datagram)))
            datagram[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    _decode(bytes(datagram))


def _parse(text: str) -> None:
    try:
        profile = parse_profile(text)
    except ProfileError:
        return
    # What parses renders to text that parses again (the control API echoes it).
    parse_profile(profile.text)


@FUZZ
@given(st.text(max_size=200))
def test_profile_random_text(text):
    _parse(text)


WORDS = [
    "delay", "jitter", "loss", "random", "state", "gemodel", "ecn", "corrupt", "duplicate", "reorder",
    "gap", "rate", "limit", "slot", "bytes", "packets", "distribution", "normal", "pareto",
    "paretonormal", "uniform", "order", "fifo", "any", "service", "exp", "const", "seed", "trace",
    "offset", "10ms", "1s", "5us", "0ms", "-3ms", "1%", "0%", "100%", "150%", "25%", "2mbit", "1kbps",
    "0bit", "100", "0", "-1", "1e309", "nan", "inf", "1.5", "ms", "%", "",
]  # fmt: skip


@FUZZ
@given(st.lists(st.sampled_from(WORDS), max_size=14))
# Found by this test: infinities parsed, and their canonical text (`infgbit`, `infms`) did not parse back.
@example(["rate", "1e309"])
@example(["delay", "1e309"])
@example(["delay", "10ms", "inf"])
def test_profile_keyword_soup(words):
    _parse(" ".join(words))
