"""Writes tests/vectors/vectors.json: wire-protocol test vectors made with the project's codec.

    .venv/bin/python -m tests.vectors.make_vectors          # from the project root

Every input is fixed, so the file is the same on every run; tests/wire/test_vectors.py checks that it
is up to date and that the codec and an independent decoder agree with it. PROTOCOL.md says what the
fields mean.

- `valid`: one or more datagrams of every message type, each with its decoded values (sender, stream,
  epoch, seq, sent_ns, and the payload's fields by name) and the node that receives it.
- `rejected`: datagrams a receiver must refuse, each with the reason the codec gives. `after_hex`
  lists datagrams the receiver accepted first (a replay or a staleness needs a history);
  `receiver_clock`, where given, is the receiver's synchronised estimate of the sender's clock
  (peer clock = local clock + offset_ns), which the age check needs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import sys
from pathlib import Path

import msgpack

from wiremote.nodes.messages import (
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
from wiremote.wire import codec as p

OUT = Path(__file__).with_name("vectors.json")

# The key is the bytes of the key file with surrounding whitespace stripped: this 64-character hex
# text (as docs/deployment.md's `secrets.token_hex(32)` makes) is used as 64 ASCII bytes, not hex-decoded.
KEY_TEXT = "3f6c0a9e4d2b71c85e0f93a6b4d7e1c2a8f05b3d6e9c47a1b2d4f6081a3c5e7f"
KEY = KEY_TEXT.encode()
OTHER_KEY = b"not-the-deployment-key-0123456789"

# Epochs as the services choose them by default: the wall clock at start, in ns.
EPOCH = {"camera": 1_700_000_000_100_000_000, "controller": 1_700_000_000_200_000_000,
         "robot": 1_700_000_000_300_000_000}  # fmt: skip

SLIP_LEFT = (-40.2, -123.0)
SLIP_RIGHT = (-38.75, -119.5)

# (name, sender, receiver, message): at least one of every stream.
VALID = [
    ("observation", "camera", "controller",
     Observation(41, 12_345_678_901, 12_345_000_000, 123.25, -45.5, 0.785)),
    ("relayed_observation", "controller", "robot",
     RelayedObservation(7, 2_000_000_000, 41, 1_867_000_000, 123.25, -45.5, 0.785)),
    ("pose_estimate", "controller", "robot",
     PoseEstimate(8, 2_010_000_000, 41, 1_867_000_000, 123.0, -45.25, 0.78)),
    ("modelled_pose", "controller", "robot",
     ModelledPose(9, 2_020_000_000, 42, 1_900_000_000, 124.0, -44.0, 0.79, SLIP_LEFT, SLIP_RIGHT)),
    ("predicted_pose", "controller", "robot",
     PredictedPose(10, 2_030_000_000, 2_033_000_000, 131.5, -37.0, 0.81, 412.25, SLIP_LEFT, SLIP_RIGHT)),
    ("targeted_pose", "controller", "robot",
     TargetedPose(11, 2_040_000_000, 2_043_000_000, 131.5, -37.0, 0.81, 160.0, -10.5, SLIP_LEFT, SLIP_RIGHT)),
    ("wheel_command", "controller", "robot", WheelCommand(12, 2_050_000_000, 250.5, 271.0)),
    ("wheel_command_rotate", "controller", "robot", WheelCommand(13, 2_060_000_000, -27.5, 27.5)),
    ("planned_wheel_command", "controller", "robot",
     PlannedWheelCommand(14, 2_070_000_000, 2_083_000_000, 131.5, -37.0, 0.81, 250.5, 271.0)),
    ("status", "robot", "controller", RobotStatus(
        300, 3_000_000_000,
        (AppliedCommand(-1, 2_700_000_000, 0.0, 0.0), AppliedCommand(12, 2_990_000_000, 250.5, 271.0)),
        (12, 13), (2_985_000_000, 2_995_000_000))),
    ("status_first", "robot", "controller", RobotStatus(0, 1_000_000_000, (), (), ())),
    ("status_echo", "controller", "robot", StatusEcho(40, 2_050_000_000, (299, 300), (3_100_000, 2_900_000))),
    # A controller whose clock reads negative (clocks.controller.offset_s = -10): times are int64.
    ("sync_request", "controller", "robot", SyncRequest(3, -7_950_000_000)),
    ("sync_reply", "robot", "controller", SyncReply(2, 3_100_000_500, 3, -7_950_000_000, 3_100_000_500)),
    ("sync_request_robot", "robot", "controller", SyncRequest(0, 3_000_000_000)),
    # The truth channel (simulation only): sent_ns is the robot host's monotonic clock.
    ("truth", "robot", "camera", p.TruthPose(4_000, 40_010_000_000, 812.5, -3.25, 0.0625, 249.0, 251.5)),
]  # fmt: skip


def fields_of(message) -> dict:
    """The payload's fields by name (seq and sent_ns are in the envelope), JSON-ready."""
    out = {}
    for f in dataclasses.fields(message):
        if f.name in ("seq", "sent_ns"):
            continue
        value = getattr(message, f.name)
        if f.name == "applied":
            value = [dataclasses.asdict(a) for a in value]
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def sign(body: bytes, key: bytes = KEY) -> bytes:
    """body ‖ HMAC-SHA256(key, body), the datagram."""
    return body + hmac.new(key, body, hashlib.sha256).digest()


def envelope(sender: str, stream: str, epoch: int, seq: int, sent_ns: int, payload, version=1) -> bytes:
    """A body written by hand (msgpack, as the codec writes it), for datagrams the codec would not make."""
    return msgpack.packb([version, sender, stream, epoch, seq, sent_ns, payload], use_bin_type=True)


def oversize() -> bytes:
    """A signed, parseable wheel_command one byte over the size limit (padded in an extra string)."""
    args = ("controller", "wheel_command", EPOCH["controller"], 12, 2_050_000_000, [250.5, 271.0])
    pad = p.MAX_DATAGRAM_BYTES + 1 - len(sign(envelope(*args)))
    body = msgpack.packb([1, *args, "x" * (pad - 3)], use_bin_type=True)  # str8: 2-byte header
    data = sign(body)
    assert len(data) == p.MAX_DATAGRAM_BYTES + 1, len(data)
    return data


def rejected_vectors() -> list[dict]:
    """Datagrams to refuse, with the history each needs; `reason` is filled in by running the codec."""
    ctl = p.Codec("controller", KEY, EPOCH["controller"])
    command = ctl.encode(WheelCommand(12, 2_050_000_000, 250.5, 271.0))
    flipped_tag = bytearray(command)
    flipped_tag[-1] ^= 0x01
    flipped_body = bytearray(command)
    flipped_body[20] ^= 0x01
    wc = ["wheel_command", "controller"]
    rbt = p.Codec("robot", KEY, EPOCH["robot"])
    truth_now = rbt.encode(p.TruthPose(4_000, 40_010_000_000, 812.5, -3.25, 0.0625, 249.0, 251.5))
    truth_lead_ns = p.LEAD_NS["truth"]
    lifespan_ns = p.LIFESPAN_NS["wheel_command"]
    out = [
        dict(name="bad_mac_tag", expect="auth", datagram=bytes(flipped_tag),
             description="the wheel_command vector with the last bit of its tag flipped"),
        dict(name="bad_mac_body", expect="auth", datagram=bytes(flipped_body),
             description="the wheel_command vector with one bit of its body flipped (byte 20)"),
        dict(name="wrong_key", expect="auth",
             datagram=p.Codec("controller", OTHER_KEY, EPOCH["controller"]).encode(
                 WheelCommand(12, 2_050_000_000, 250.5, 271.0)),
             description="a well-formed wheel_command signed with another key"),
        dict(name="replay_duplicate", expect="replay", after=[command], datagram=command,
             description="the same datagram a second time"),
        dict(name="replay_old_epoch", expect="replay", after=[command],
             datagram=p.Codec("controller", KEY, EPOCH["controller"] - 1).encode(
                 WheelCommand(500, 2_060_000_000, 250.5, 271.0)),
             description="a higher seq under a lower epoch than the one accepted on the stream"),
        dict(name="replay_epoch_while_live", expect="replay", after=[command],
             datagram=p.Codec("controller", KEY, EPOCH["controller"] + 1).encode(
                 WheelCommand(0, 2_060_000_000, 250.5, 271.0)),
             description="a higher epoch while the sender's current one is live (accepted under it "
                         f"less than {p.EPOCH_SILENCE_NS // 1_000_000} ms before)"),
        dict(name="stale_ahead_of_the_stream", expect="stale", after=[command],
             datagram=ctl.encode(WheelCommand(13, 2_050_000_000 + lifespan_ns + 1, 250.5, 271.0)),
             description="sent_ns leads the receiver's estimate of the sender's clock (the largest "
                         "sent_ns − now accepted on the stream) by more than the stream's bound "
                         "(its lifespan, 500 ms)"),
        dict(name="replay_outside_window", expect="replay",
             after=[ctl.encode(WheelCommand(1_000, 12_000_000_000, 1.0, 1.0))],
             datagram=ctl.encode(WheelCommand(1_000 - p.WINDOW, 11_400_000_000, 1.0, 1.0)),
             description=f"a seq never seen but {p.WINDOW} below the highest: outside the window"),
        dict(name="stale_behind_newest", expect="stale",
             after=[ctl.encode(WheelCommand(20, 5_000_000_000, 1.0, 1.0))],
             datagram=ctl.encode(WheelCommand(21, 5_000_000_000 - lifespan_ns - 1, 1.0, 1.0)),
             description="sent more than the stream's lifespan (500 ms) before the newest accepted one"),
        dict(name="stale_age", expect="stale", receiver_clock={"peer": "controller", "offset_ns": -1_000_000},
             now_ns=2_050_000_000 + 1_000_000 + lifespan_ns + 1, datagram=command,
             description="older than its lifespan on arrival, by the receiver's estimate of the sender's "
                         "clock (peer = local + offset_ns)"),
        dict(name="oversize", expect="malformed", datagram=oversize(),
             description=f"{p.MAX_DATAGRAM_BYTES + 1} bytes, correctly signed: refused before the MAC"),
        dict(name="too_short", expect="malformed", datagram=b"\x00" * p.MAC_BYTES,
             description="no body: 32 bytes"),
        dict(name="wrong_version", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12, 2_050_000_000, [250.5, 271.0], version=2)),
             description="version 2, correctly signed"),
        dict(name="unknown_stream", expect="malformed",
             datagram=sign(envelope("controller", "teleport", EPOCH["controller"], 12, 2_050_000_000, [1.0])),
             description="a stream name that is not in the table"),
        dict(name="unknown_sender", expect="malformed",
             datagram=sign(envelope("lidar", "wheel_command", 1, 12, 2_050_000_000, [250.5, 271.0])),
             description="a sender that is not camera, controller or robot"),
        dict(name="wrong_field_count", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12, 2_050_000_000, [250.5, 271.0, 0.0])),
             description="three payload fields for a wheel_command"),
        dict(name="nan_speed", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12, 2_050_000_000, [float("nan"), 271.0])),
             description="a NaN wheel speed"),
        dict(name="float_too_large", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12, 2_050_000_000, [2e12, 271.0])),
             description="a wheel speed beyond ±1e12"),
        dict(name="float_seq", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12.0, 2_050_000_000, [250.5, 271.0])),
             description="seq as a float: integer fields must be msgpack integers"),
        dict(name="negative_seq", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], -1, 2_050_000_000, [250.5, 271.0])),
             description="an envelope seq below 0"),
        dict(name="too_many_echoes", expect="malformed",
             datagram=sign(envelope("robot", "status", EPOCH["robot"], 5, 3_000_000_000,
                                    [[], list(range(p.MAX_ECHOES + 1)), [7] * (p.MAX_ECHOES + 1)])),
             description=f"{p.MAX_ECHOES + 1} echoes in a status"),
        dict(name="truth_ahead", expect="stale", receiver="camera", after=[truth_now],
             datagram=rbt.encode(p.TruthPose(4_001, 40_010_000_000 + truth_lead_ns + 1, *[0.0] * 5)),
             description="a truth datagram whose sent_ns leads the receiver's estimate of the robot "
                         "host's clock (the largest sent_ns − now accepted) by more than 100 ms"),
        dict(name="trailing_bytes", expect="malformed",
             datagram=sign(envelope(*wc, EPOCH["controller"], 12, 2_050_000_000, [250.5, 271.0]) + b"\xc0"),
             description="a byte after the envelope, inside the signed body"),
    ]  # fmt: skip
    return out


class _FixedClock:
    """A synchronised estimate of a peer's clock: peer = local + offset_ns."""

    synced = True

    def __init__(self, offset_ns: int):
        self.offset_ns = offset_ns

    def to_local(self, peer_ns: int) -> int:
        return peer_ns - self.offset_ns


def run_rejected(vector: dict, key: bytes = KEY) -> str:
    """The reason the codec gives for refusing the vector's datagram (receiver: the robot or controller)."""
    clock = vector.get("receiver_clock")
    clocks = {clock["peer"]: _FixedClock(clock["offset_ns"])} if clock else {}
    receiver = p.Codec(vector.get("receiver", "robot"), key, EPOCH["robot"], clocks=clocks)
    for data in vector.get("after", ()):
        receiver.decode(data, vector.get("now_ns", 0))
    try:
        receiver.decode(vector["datagram"], vector.get("now_ns", 0))
    except p.ProtocolError as e:
        return e.reason
    return "accepted"


def build() -> dict:
    """The whole vectors document."""
    valid = []
    for name, sender, receiver, message in VALID:
        data = p.Codec(sender, KEY, EPOCH[sender]).encode(message)
        valid.append({
            "name": name,
            "receiver": receiver,
            "sender": sender,
            "stream": p.STREAM_OF[type(message)],
            "epoch": EPOCH[sender],
            "seq": message.seq,
            "sent_ns": message.sent_ns,
            "fields": fields_of(message),
            "bytes": len(data),
            "datagram_hex": data.hex(),
        })  # fmt: skip
    rejected = []
    for v in rejected_vectors():
        reason = run_rejected(v)
        if reason != v["expect"]:
            raise SystemExit(f"{v['name']}: the codec says {reason}, expected {v['expect']}")
        entry = {"name": v["name"], "description": v["description"], "receiver": v.get("receiver", "robot"),
                 "reason": reason}  # fmt: skip
        if "after" in v:
            entry["after_hex"] = [d.hex() for d in v["after"]]
        if "receiver_clock" in v:
            entry["receiver_clock"] = v["receiver_clock"]
        entry["now_ns"] = v.get("now_ns", 0)
        entry["datagram_hex"] = v["datagram"].hex()
        rejected.append(entry)
    return {
        "protocol_version": p.PROTOCOL_VERSION,
        "description": "wiremote wire-protocol test vectors (PROTOCOL.md), by tests/vectors/make_vectors.py",
        "key_text": KEY_TEXT,
        "key_hex": KEY.hex(),
        "mac": "HMAC-SHA256(key, body); datagram = body || tag (32 bytes)",
        "max_datagram_bytes": p.MAX_DATAGRAM_BYTES,
        "valid": valid,
        "rejected": rejected,
    }


def render() -> str:
    """The file's text: stable key order, one field per line."""
    return json.dumps(build(), indent=1) + "\n"


def main() -> int:
    """Write vectors.json beside this script."""
    OUT.write_text(render())
    print(f"wrote {OUT}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
