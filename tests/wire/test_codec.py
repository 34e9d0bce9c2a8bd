"""The wire format: round trips of every message, MAC, anti-replay window, staleness, hostile bytes."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wiremote.nodes.clock import PeerClock
from wiremote.nodes.messages import AppliedCommand, RobotStatus, SyncRequest, WheelCommand
from wiremote.wire import codec as p
from wiremote.wire import keys

KEY = b"k" * 32

ints = st.integers(p.INT64_MIN, p.INT64_MAX)
seqs = st.integers(0, p.INT64_MAX)
signed_seqs = st.integers(-1, p.INT64_MAX)
floats = st.floats(-1e9, 1e9, allow_nan=False, allow_infinity=False)
float_tuples = st.lists(floats, max_size=p.MAX_BINS).map(tuple)
applied = st.lists(
    st.builds(AppliedCommand, signed_seqs, ints, floats, floats), max_size=p.MAX_APPLIED // 2
).map(tuple)


def strategy_for(cls):
    args = {}
    for f in dataclasses.fields(cls):
        if f.name == "seq":
            args[f.name] = seqs
        elif f.type == "int":
            args[f.name] = signed_seqs if f.name in p._SIGNED_SEQ else ints
        elif f.type == "float":
            args[f.name] = floats
        elif f.type == "tuple[float, ...]":
            args[f.name] = float_tuples
        elif f.type == "tuple[int, ...]":
            args[f.name] = st.lists(st.integers(0, 2**63 - 1), max_size=p.MAX_ECHOES).map(tuple)
        else:
            args[f.name] = applied
    return st.builds(cls, **args)


@pytest.mark.parametrize("cls", list(p.STREAMS.values()), ids=list(p.STREAMS))
def test_round_trip_every_message_type(cls):
    @settings(max_examples=60, deadline=None)
    @given(strategy_for(cls))
    def check(message):
        tx, rx = p.Codec("robot", KEY), p.Codec("controller", KEY)
        data = tx.encode(message)
        assert len(data) <= p.MAX_DATAGRAM_BYTES
        sender, decoded = rx.decode(data, now_ns=message.sent_ns)
        assert sender == "robot"
        assert decoded == message and type(decoded) is cls

    check()


def _wheel(seq, sent_ns=1_000_000_000):
    return WheelCommand(seq, sent_ns, 100.0, -50.0)


def test_forged_mac_and_wrong_key_are_auth():
    tx, rx = p.Codec("controller", KEY), p.Codec("robot", KEY)
    data = bytearray(tx.encode(_wheel(0)))
    data[-1] ^= 1
    with pytest.raises(p.ProtocolError) as e:
        rx.decode(bytes(data), 0)
    assert e.value.reason == "auth"
    other = p.Codec("controller", b"x" * 32)
    with pytest.raises(p.ProtocolError) as e:
        rx.decode(other.encode(_wheel(1)), 0)
    assert e.value.reason == "auth"
    # A body changed under a recomputed MAC without the key is still refused.
    body = p.encode_body("controller", 0, _wheel(2)).replace(b"robot", b"robot")
    forged = body + hmac.new(b"guess" * 4, body, hashlib.sha256).digest()
    with pytest.raises(p.ProtocolError) as e:
        rx.decode(forged, 0)
    assert e.value.reason == "auth"
    assert rx.rejected["auth"] == 3 and rx.accepted == 0


def test_replay_window_edges():
    tx, rx = p.Codec("controller", KEY), p.Codec("robot", KEY)
    sent = {seq: tx.encode(_wheel(seq)) for seq in range(200)}

    def ok(seq):
        try:
            rx.decode(sent[seq], 0)
            return True
        except p.ProtocolError as e:
            assert e.reason == "replay"
            return False

    assert ok(100)
    assert not ok(100)  # exact duplicate
    assert ok(100 - 63)  # oldest seq inside the window
    assert not ok(100 - 64)  # just outside it
    assert ok(99) and not ok(99)  # late but new, once
    assert ok(164)  # jump: 100 is now at offset 64, out of the window
    assert not ok(100)
    assert ok(101)  # offset 63: still inside, never seen
    assert ok(199)  # jump by more than the window clears it
    assert not ok(164) and ok(198)
    assert rx.rejected["replay"] == 5


def test_window_is_per_sender_and_stream_and_a_new_epoch_resets_it():
    rx = p.Codec("controller", KEY)
    robot, camera = p.Codec("robot", KEY, epoch=5), p.Codec("camera", KEY)
    rx.decode(robot.encode(SyncRequest(0, 0)), 0)
    rx.decode(camera.encode(SyncRequest(0, 0)), 0)  # another sender, same seq
    rx.decode(robot.encode(RobotStatus(0, 0, (), (), ())), 0)  # another stream, same seq
    restarted = p.Codec("robot", KEY, epoch=6)
    later = p.EPOCH_SILENCE_NS  # the old process silent that long: it is over
    rx.decode(restarted.encode(SyncRequest(0, later)), later)  # new epoch: seq 0 again is fine
    with pytest.raises(p.ProtocolError) as e:
        rx.decode(robot.encode(SyncRequest(1, later)), later)  # the old epoch is gone
    assert e.value.reason == "replay"


def test_stale_against_newest_and_against_the_peer_clock():
    tx, rx = p.Codec("controller", KEY), p.Codec("robot", KEY)
    rx.decode(tx.encode(_wheel(5, sent_ns=10_000_000_000)), 0)
    with pytest.raises(p.ProtocolError) as e:  # new seq, but sent 501 ms before the newest
        rx.decode(tx.encode(_wheel(6, sent_ns=10_000_000_000 - 501_000_000)), 0)
    assert e.value.reason == "stale"
    rx.decode(tx.encode(_wheel(7, sent_ns=10_000_000_000 - 499_000_000)), 0)  # within lifespan

    clock = PeerClock()
    clock.add_sample(0, 10_000, 10_000, 20_000)  # peer = ours + 5 us
    rx2 = p.Codec("robot", KEY, clocks={"controller": clock})
    now = 50_000_000_000
    rx2.decode(tx.encode(_wheel(1, sent_ns=now - 400_000_000)), now)
    with pytest.raises(p.ProtocolError) as e:
        rx2.decode(tx.encode(_wheel(2, sent_ns=now - 600_000_000)), now)
    assert e.value.reason == "stale"
    # Sync exchanges skip the clock check (a bad estimate must not block its own repair).
    rx2.decode(tx.encode(SyncRequest(3, now - 10_000_000_000)), now)
    # A rejected datagram does not enter the window: the same seq, fresh, is accepted.
    rx2.decode(tx.encode(_wheel(2, sent_ns=now)), now)


MS = 1_000_000
SILENCE = p.EPOCH_SILENCE_NS


def _refused(rx, data, now_ns):
    with pytest.raises(p.ProtocolError) as e:
        rx.decode(data, now_ns)
    return e.value.reason, e.value.detail


def test_another_epoch_is_taken_only_once_the_current_one_is_silent():
    """One datagram under the highest epoch there is, from a key holder, while the real process
    sends: refused, and the real process is never displaced (before: locked out for good)."""
    rx = p.Codec("robot", KEY)
    real, bogus = p.Codec("controller", KEY, epoch=1_000), p.Codec("controller", KEY, epoch=p.INT64_MAX)
    for seq in range(100):  # every 10 ms
        now = seq * 10 * MS
        if seq == 50:
            reason, detail = _refused(rx, bogus.encode(_wheel(0, sent_ns=now)), now)
            assert reason == "replay" and "is live" in detail
        rx.decode(real.encode(_wheel(seq, sent_ns=now)), now)
    assert rx.restarted == [] and rx.rejected["replay"] == 1
    # Once the real one is silent that long, another epoch is a restarted process.
    rx.decode(bogus.encode(_wheel(0, sent_ns=990 * MS + SILENCE)), 990 * MS + SILENCE)
    assert rx.restarted == ["controller"]


def test_a_process_displaced_while_silent_takes_its_place_back_and_its_replays_stay_refused():
    """An outage longer than the silence lets a key holder's epoch in; once that one is silent,
    the real process's next datagram takes its place back, under its old window."""
    rx = p.Codec("robot", KEY)
    real, bogus = p.Codec("controller", KEY, epoch=1_000), p.Codec("controller", KEY, epoch=p.INT64_MAX)
    captured = [real.encode(_wheel(seq, sent_ns=seq * 10 * MS)) for seq in range(10)]
    for seq, data in enumerate(captured):
        rx.decode(data, seq * 10 * MS)
    rx.decode(bogus.encode(_wheel(0, sent_ns=2_000 * MS)), 2_000 * MS)  # after 1.9 s of outage
    back = 2_000 * MS + SILENCE
    assert _refused(rx, real.encode(_wheel(10, sent_ns=back - MS)), back - MS)[0] == "replay"
    rx.decode(real.encode(_wheel(11, sent_ns=back)), back)
    assert rx.restarted == ["controller", "controller"]
    # The old window came back with it: the real process's captured datagrams are still refused.
    assert _refused(rx, captured[9], back + MS)[0] == "replay"
    # A third epoch (neither current nor the previous, lower): refused.
    lower = p.Codec("controller", KEY, epoch=999)
    assert _refused(rx, lower.encode(_wheel(0, sent_ns=back + SILENCE)), back + SILENCE)[0] == "replay"


def test_a_seq_jump_starts_the_window_anew_for_a_later_datagram_only():
    """A key holder's seq far ahead (the time plausible) is taken; the real datagrams after it,
    older than the window but sent later than anything accepted, are not replays: the window
    starts anew at them. A captured one, sent before the newest, still is."""
    tx, rx = p.Codec("controller", KEY), p.Codec("robot", KEY)
    captured = tx.encode(_wheel(5, sent_ns=50 * MS))
    rx.decode(captured, 50 * MS)
    rx.decode(tx.encode(_wheel(1_005, sent_ns=55 * MS)), 55 * MS)
    for seq in range(6, 30):
        rx.decode(tx.encode(_wheel(seq, sent_ns=seq * 10 * MS)), seq * 10 * MS)
    assert _refused(rx, captured, 300 * MS)[0] == "replay"
    assert _refused(rx, tx.encode(_wheel(29, sent_ns=290 * MS)), 300 * MS)[0] == "replay"  # a duplicate
    assert rx.rejected["replay"] == 2 and rx.accepted == 26


def test_a_time_far_ahead_is_refused_and_one_taken_before_the_clock_was_known_is_forgotten():
    tx = p.Codec("controller", KEY)
    clock = PeerClock()
    rx = p.Codec("robot", KEY, clocks={"controller": clock})
    now = 10_000 * MS
    # Before the clock is known, only the stream's own lead reference judges (the first sets it).
    rx.decode(tx.encode(_wheel(1, sent_ns=now)), now)
    assert _refused(rx, tx.encode(_wheel(2, sent_ns=1 << 62)), now + MS)[0] == "stale"
    # Within the lead bound: taken, the newest time now 400 ms ahead of the real ones.
    rx.decode(tx.encode(_wheel(3, sent_ns=now + 400 * MS)), now + 2 * MS)
    clock.add_sample(0, 0, 0, 0)  # synchronised: peer = ours
    assert _refused(rx, tx.encode(_wheel(4, sent_ns=now + 3 * MS + 501 * MS)), now + 3 * MS)[0] == "stale"
    rx.decode(tx.encode(_wheel(5, sent_ns=now + 4 * MS)), now + 4 * MS)  # within the lifespan of the newest
    # A newest beyond belief by the clock (here: set by a test, as a key holder could before the
    # sync) is forgotten rather than make every real datagram stale.
    rx._streams[("controller", "wheel_command")].newest_sent_ns = 1 << 62
    rx.decode(tx.encode(_wheel(6, sent_ns=now + 5 * MS)), now + 5 * MS)


def test_limits_oversize_short_bad_values():
    rx = p.Codec("robot", KEY)

    def signed(obj):
        body = msgpack.packb(obj, use_bin_type=True)
        return body + hmac.new(KEY, body, hashlib.sha256).digest()

    cases = [
        b"\x00" * (p.MAX_DATAGRAM_BYTES + 1),
        b"short",
        signed([1, "controller", "wheel_command", 0, 0, 0, [float("nan"), 0.0]]),
        signed([1, "controller", "wheel_command", 0, 0, 0, [float("inf"), 0.0]]),
        signed([1, "controller", "wheel_command", 0, 0, 0, [1e13, 0.0]]),
        signed([1, "controller", "wheel_command", 0, -1, 0, [1.0, 0.0]]),  # negative seq
        signed([1, "controller", "wheel_command", 0, 0, 0, [1.0]]),  # missing field
        signed([1, "controller", "wheel_command", 0, 0, 0, ["a", 0.0]]),
        signed([2, "controller", "wheel_command", 0, 0, 0, [1.0, 0.0]]),  # version
        signed([1, "mallory", "wheel_command", 0, 0, 0, [1.0, 0.0]]),
        signed([1, "controller", "nope", 0, 0, 0, [1.0, 0.0]]),
        signed([1, "controller", "wheel_command", 0, True, 0, [1.0, 0.0]]),  # bool is not an int
        signed([1, "controller", "status", 0, 0, 0, [[[0, 0, 1.0, 1.0]] * 33, -1, 0]]),
        signed([1, "controller", "modelled_pose", 0, 0, 0, [0, 0, 1.0, 1.0, 1.0, [0.0] * 17, []]]),
        signed({"a": 1}),
        signed(b"bytes"),
        signed([1, "controller", "wheel_command", 0, 0, 0, [1.0, 0.0]])[:-1] + b"x",
    ]
    for data in cases:
        with pytest.raises(p.ProtocolError):
            rx.decode(data, 0)
    assert rx.rejected["malformed"] == len(cases) - 1 and rx.rejected["auth"] == 1
    with pytest.raises(ValueError):
        p.Codec("robot", KEY).encode(RobotStatus(0, 0, (AppliedCommand(0, 0, 1.0, 1.0),) * 64, (), ()))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_raise_only_protocol_error(data):
    rx = p.Codec("robot", p.INSECURE_KEY)
    with pytest.raises(p.ProtocolError):
        rx.decode(data, 0)


objects = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(1 << 63), (1 << 64) - 1)
    | st.floats()
    | st.text(max_size=40)
    | st.binary(max_size=40),
    lambda children: (
        st.lists(children, max_size=10) | st.dictionaries(st.text(max_size=5), children, max_size=5)
    ),
    max_leaves=30,
)


@settings(max_examples=400, deadline=None)
@given(objects)
def test_random_signed_msgpack_raises_only_protocol_error(obj):
    # Authenticated but nonsensical: the validation, not the MAC, must catch it.
    rx = p.Codec("robot", KEY)
    body = msgpack.packb(obj, use_bin_type=True)
    data = body + hmac.new(KEY, body, hashlib.sha256).digest()
    try:
        rx.decode(data, 0)
    except p.ProtocolError as e:
        assert e.reason in p.REASONS


def test_load_key(tmp_path):
    f = tmp_path / "key"
    f.write_text("0123456789abcdef0123\n")
    assert keys.load_key(str(f), {}, False) == b"0123456789abcdef0123"
    assert keys.load_key(None, {"WIREMOTE_KEY_FILE": str(f)}, False) == b"0123456789abcdef0123"
    assert keys.load_key(None, {"WIREMOTE_KEY": "x" * 20}, False) == b"x" * 20
    assert keys.load_key(None, {}, True) == p.INSECURE_KEY
    with pytest.raises(keys.KeyMissing, match="--insecure"):
        keys.load_key(None, {}, False)
    with pytest.raises(keys.KeyMissing, match="too short"):
        keys.load_key(None, {"WIREMOTE_KEY": "short"}, False)


def test_a_newer_epoch_marks_the_peer_restarted():
    rx = p.Codec("robot", KEY)
    old, new = p.Codec("controller", KEY, epoch=1), p.Codec("controller", KEY, epoch=2)
    rx.decode(old.encode(WheelCommand(7, 0, 1.0, 1.0)), 0)
    assert rx.restarted == []
    later = p.EPOCH_SILENCE_NS
    rx.decode(new.encode(WheelCommand(0, later, 1.0, 1.0)), later)  # seq 0 again, accepted
    assert rx.restarted == ["controller"]


@pytest.mark.parametrize("key_bytes", [p.MIN_KEY_BYTES, 64, 65, 200])
@given(body=st.binary(max_size=600))
def test_the_mac_is_hmac_sha256_for_any_key_length(key_bytes, body):
    """The codec's HMAC from precomputed pads is RFC 2104's, also for keys longer than a block."""
    key = bytes((7 * i + 1) % 256 for i in range(key_bytes))
    assert p.Codec("robot", key)._mac(body) == hmac.digest(key, body, "sha256")


@pytest.mark.parametrize("cls", list(p.STREAMS.values()), ids=list(p.STREAMS))
def test_the_encoder_writes_the_bytes_msgpack_writes(cls):
    """The body is encoded by msgspec for speed; its bytes are msgpack's own (msgpack-python's
    packb of the same values), for every field type and range."""

    @settings(max_examples=60, deadline=None)
    @given(strategy_for(cls), st.integers(0, 2**63 - 1))
    def check(message, epoch):
        body = p.encode_body("camera", epoch, message)
        assert body == msgpack.packb(msgpack.unpackb(body), use_bin_type=True)

    check()
