"""A peer that holds the key and follows PROTOCOL.md's format, but not its rules (a buggy or
hostile third-party node): one datagram under an absurd epoch, or with a seq or time far ahead,
must not lock the real peer out (PROTOCOL.md §4). The simulator runs the real wire, so the forged
datagram is injected into a simulated run just before a real one of the same stream arrives."""

from __future__ import annotations

import dataclasses

import pytest

import wiremote.sim.simulator as simulator
from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.wire import codec as p
from wiremote.wire.endpoint import Endpoint

ATTACK_NS = 2_000_000_000  # into the run (the sync and the start are over)
DURATION_S = 8.0


def _forging_endpoint(receiver: str, stream: str, forge):
    """An Endpoint class whose `receiver` gets, once, before the first real datagram of `stream`
    after ATTACK_NS, the datagram `forge(codec_epoch, message)` returns (signed with the key)."""

    class Forged(Endpoint):
        done = False

        def receive(self, datagram, addr, now_ns, parsed=None):
            if not Forged.done and self.codec.name == receiver and now_ns >= ATTACK_NS:
                sender, epoch, got, message = (
                    parsed if parsed is not None else p.Codec(receiver, simulator.SIM_KEY)._parse(datagram)
                )
                if got == stream:
                    Forged.done = True
                    forged_epoch, forged_message = forge(epoch, message)
                    data = p.Codec(sender, simulator.SIM_KEY, forged_epoch).encode(forged_message)
                    super().receive(data, addr, now_ns)
            return super().receive(datagram, addr, now_ns, parsed)

    return Forged


def _run(monkeypatch, endpoint=None, *overrides: str) -> dict:
    if endpoint is not None:
        monkeypatch.setattr(simulator, "Endpoint", endpoint)
    config = resolve(overrides=[*overrides, "warmup_s=1"], duration_s=DURATION_S)
    return sim_summary(simulator.simulate(config))


HIGHEST_EPOCH = (1 << 63) - 1
ATTACKS = {
    # The highest epoch there is: before, every real datagram after it was a "replay".
    "stage epoch 2^63-1": ("robot", "predicted_pose", lambda e, m: (HIGHEST_EPOCH, m), "replay"),
    "status epoch 2^63-1": ("controller", "status", lambda e, m: (HIGHEST_EPOCH, m), "replay"),
    "observation epoch 2^63-1": ("controller", "observation", lambda e, m: (HIGHEST_EPOCH, m), "replay"),
    # Same epoch, a time 2^62 ns ahead and a seq 1000 ahead: before, the newest time and the
    # window's top made every real datagram stale or a replay.
    "stage far ahead": (
        "robot",
        "predicted_pose",
        lambda e, m: (e, dataclasses.replace(m, seq=m.seq + 1000, sent_ns=1 << 62)),
        "stale",
    ),
    # A plausible time, the seq 1000 ahead: accepted (it may be real), and the real ones after
    # it too: the window starts anew rather than refuse them as older than itself.
    "stage seq jump": (
        "robot",
        "predicted_pose",
        lambda e, m: (e, dataclasses.replace(m, seq=m.seq + 1000, sent_ns=m.sent_ns - 1)),
        None,
    ),
}


@pytest.fixture(scope="module")
def clean():
    with pytest.MonkeyPatch.context() as mp:
        return _run(mp, None, "placement.architecture=3")


@pytest.mark.parametrize("name", list(ATTACKS))
def test_one_forged_datagram_does_not_lock_the_real_peer_out(monkeypatch, clean, name):
    receiver, stream, forge, refused_as = ATTACKS[name]
    attacked = _run(monkeypatch, _forging_endpoint(receiver, stream, forge), "placement.architecture=3")
    # The forged datagram is refused (or, plausible, taken), and nothing else is.
    expected = dict.fromkeys(p.REASONS, 0)
    if refused_as is not None:
        expected[refused_as] = 1
    assert attacked["rejected"] == expected, name
    assert attacked["progress"]["ratio"] == pytest.approx(clean["progress"]["ratio"], rel=0.1)
    assert attacked["deviation_mm"]["rms"] == pytest.approx(clean["deviation_mm"]["rms"], rel=0.1)
