"""The wire-protocol test vectors (tests/vectors/vectors.json) against the codec and an independent decoder.

The independent decoder uses only hmac/hashlib and msgspec's msgpack, and the field tables of
PROTOCOL.md written out below, so a codec change that alters the bytes on the wire fails here even
if the codec still agrees with itself.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import math
import re
from pathlib import Path

import msgspec
import pytest

from tests.vectors import make_vectors
from wiremote.nodes.messages import AppliedCommand
from wiremote.wire import codec as p

VECTORS = json.loads((Path(__file__).parents[1] / "vectors" / "vectors.json").read_text())
KEY = bytes.fromhex(VECTORS["key_hex"])
VALID = {v["name"]: v for v in VECTORS["valid"]}
REJECTED = {v["name"]: v for v in VECTORS["rejected"]}

# PROTOCOL.md, "Message types": each stream's payload, in order (seq and sent_ns are in the envelope).
POSE = ["x_mm", "y_mm", "theta_rad"]
SLIP = ["slip_left_mm_s", "slip_right_mm_s"]
PAYLOAD = {
    "observation": ["capture_ns", *POSE],
    "relayed_observation": ["obs_seq", "capture_ns", *POSE],
    "pose_estimate": ["obs_seq", "capture_ns", *POSE],
    "modelled_pose": ["obs_seq", "capture_ns", *POSE, *SLIP],
    "predicted_pose": ["act_ns", *POSE, "progress_mm", *SLIP],
    "targeted_pose": ["act_ns", *POSE, "target_x_mm", "target_y_mm", *SLIP],
    "wheel_command": ["left_mm_s", "right_mm_s"],
    "planned_wheel_command": ["act_ns", *POSE, "left_mm_s", "right_mm_s"],
    "status": ["applied", "echo_seqs", "echo_received_ns"],
    "status_echo": ["echo_seqs", "echo_delay_ns"],
    "sync_request": [],
    "sync_reply": ["request_seq", "request_sent_ns", "request_received_ns"],
    "truth": [*POSE, "left_mm_s", "right_mm_s"],
}
INT_FIELDS = {"capture_ns", "obs_seq", "act_ns", "request_seq", "request_sent_ns", "request_received_ns"}
APPLIED = ["source_seq", "applied_ns", "left_mm_s", "right_mm_s"]


def independent_decode(data: bytes, key: bytes) -> dict:
    """PROTOCOL.md's decoding, without the project's codec: the MAC, the envelope, the fields by name."""
    assert len(data) <= 1400
    body, tag = data[:-32], data[-32:]
    assert hmac.compare_digest(tag, hmac.new(key, body, hashlib.sha256).digest()), "bad MAC"
    envelope = msgspec.msgpack.decode(body)
    assert type(envelope) is list and len(envelope) == 7
    version, sender, stream, epoch, seq, sent_ns, payload = envelope
    assert version == 1 and sender in ("camera", "controller", "robot")
    assert all(type(v) is int for v in (epoch, seq, sent_ns))
    names = PAYLOAD[stream]
    assert type(payload) is list and len(payload) == len(names)
    fields = {}
    for name, value in zip(names, payload, strict=True):
        if name in INT_FIELDS:
            assert type(value) is int, name
        elif name == "applied":
            value = [dict(zip(APPLIED, a, strict=True)) for a in value]
            for a in value:
                assert type(a["source_seq"]) is int and type(a["applied_ns"]) is int
                assert type(a["left_mm_s"]) is float and type(a["right_mm_s"]) is float
        elif name.startswith("echo_"):
            assert all(type(v) is int and v >= 0 for v in value), name
        elif name.startswith("slip_"):
            assert all(type(v) is float for v in value), name
        else:
            assert type(value) is float and math.isfinite(value), name
        fields[name] = value
    envelope_values = {"sender": sender, "stream": stream, "epoch": epoch, "seq": seq, "sent_ns": sent_ns}
    return envelope_values | {"fields": fields}


def message_of(vector: dict):
    """The project's message dataclass holding a vector's recorded values."""
    fields = dict(vector["fields"])
    for name, value in fields.items():
        if name == "applied":
            fields[name] = tuple(AppliedCommand(**a) for a in value)
        elif isinstance(value, list):
            fields[name] = tuple(value)
    return p.STREAMS[vector["stream"]](vector["seq"], vector["sent_ns"], **fields)


def _protocol_md_payloads() -> dict[str, list[str]]:
    """PROTOCOL.md's "Message types" table: each stream's payload field names, in order."""
    text = (Path(__file__).parents[2] / "PROTOCOL.md").read_text()
    payloads = {}
    for line in text.splitlines():
        match = re.match(r"\| `(\w+)` \| [^|]+ \| ([^|]+) \|", line)
        if match and match.group(1) in p.STREAMS:
            payload = match.group(2).split(" — ")[0]  # after the dash: notes on the envelope
            payloads[match.group(1)] = re.findall(r"`(\w+)`", payload)
    return payloads


def test_protocol_md_and_this_decoders_tables_are_the_codecs_declaration():
    # The codec's payloads come from the messages' one declaration (wiremote.nodes.messages: the
    # stage messages from their parts); PROTOCOL.md and the independent decoder above restate it.
    declared = {stream: [f.name for f in dataclasses.fields(cls)][2:] for stream, cls in p.STREAMS.items()}
    assert _protocol_md_payloads() == declared
    assert declared == PAYLOAD


def test_vectors_file_is_what_the_generator_writes():
    # The file is generated from fixed inputs: a codec change that moves a byte shows up as a diff.
    assert (Path(make_vectors.__file__).with_name("vectors.json")).read_text() == make_vectors.render()


def test_every_stream_and_every_reason_has_a_vector():
    assert {v["stream"] for v in VALID.values()} == set(p.STREAMS) == set(PAYLOAD)
    assert {v["reason"] for v in REJECTED.values()} == set(p.REASONS)
    required = {"bad_mac_tag", "replay_duplicate", "stale_behind_newest", "oversize", "wrong_version"}
    assert required <= set(REJECTED)
    assert VECTORS["key_text"].encode() == KEY  # the key file's text is the key, not its hex decoding


@pytest.mark.parametrize("name", list(VALID))
def test_codec_encodes_each_vector_byte_for_byte(name):
    v = VALID[name]
    data = p.Codec(v["sender"], KEY, v["epoch"]).encode(message_of(v))
    assert data.hex() == v["datagram_hex"]
    assert len(data) == v["bytes"]


@pytest.mark.parametrize("name", list(VALID))
def test_independent_decoder_verifies_and_decodes_each_vector(name):
    v = VALID[name]
    decoded = independent_decode(bytes.fromhex(v["datagram_hex"]), KEY)
    assert decoded == {k: v[k] for k in ("sender", "stream", "epoch", "seq", "sent_ns", "fields")}


@pytest.mark.parametrize("name", list(VALID))
def test_codec_decodes_each_vector(name):
    v = VALID[name]
    receiver = p.Codec(v["receiver"], KEY, 1)
    sender, message = receiver.decode(bytes.fromhex(v["datagram_hex"]), now_ns=v["sent_ns"])
    assert sender == v["sender"]
    assert type(message) is p.STREAMS[v["stream"]]
    assert message == message_of(v)
    assert receiver._streams[(sender, v["stream"])].epoch == v["epoch"]


@pytest.mark.parametrize("name", list(REJECTED))
def test_codec_rejects_each_bad_vector_with_its_reason(name):
    v = REJECTED[name]
    clock = v.get("receiver_clock")
    clocks = {clock["peer"]: make_vectors._FixedClock(clock["offset_ns"])} if clock else {}
    receiver = p.Codec(v["receiver"], KEY, 1, clocks=clocks)
    for data in v.get("after_hex", ()):
        receiver.decode(bytes.fromhex(data), v["now_ns"])  # the history: each accepted
    with pytest.raises(p.ProtocolError) as caught:
        receiver.decode(bytes.fromhex(v["datagram_hex"]), v["now_ns"])
    assert caught.value.reason == v["reason"]
    assert receiver.rejected[v["reason"]] == 1 and sum(receiver.rejected.values()) == 1


@pytest.mark.parametrize("name", list(REJECTED))
def test_independent_decoder_agrees_on_what_the_mac_and_size_refuse(name):
    # What needs no state: the size, the tag, the version.
    v = REJECTED[name]
    data = bytes.fromhex(v["datagram_hex"])
    sized = 32 < len(data) <= 1400  # a body and a tag, within the limit: else malformed, unread
    mac_ok = hmac.compare_digest(data[-32:], hmac.new(KEY, data[:-32], hashlib.sha256).digest())
    assert (v["reason"] == "auth") == (sized and not mac_ok)
    if name == "wrong_version":
        assert msgspec.msgpack.decode(data[:-32])[0] == 2
    if v["reason"] in ("replay", "stale"):  # well-formed: only the receiver's history refuses them
        assert independent_decode(data, KEY)["stream"] in ("wheel_command", "truth")
