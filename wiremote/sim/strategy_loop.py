"""A send strategy against one link model, in virtual time: the stream and its echoes alone.

Pure and deterministic (the link model is seeded). It reproduces what the
controller's stage stream sees in the full simulator — once per tick the receiver
echoes every message that arrived since its previous echo and was newer than
the newest it had (up to MAX_ECHOES_PER_STATUS, as the robot does), and the echo
reaches the sender after `echo_delay_ms` — without the control loop around it, so that a strategy
can be checked against queueing theory in milliseconds of wall time.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence

from netem import LinkModel, Profile
from wiremote.nodes.node import MAX_ECHOES_PER_STATUS
from wiremote.nodes.strategies import SendStrategy
from wiremote.sim.simulator import LinkRecord

__all__ = ["drive"]


def drive(
    strategy: SendStrategy,
    link: LinkModel,
    duration_ms: float,
    *,
    tick_ms: float = 10.0,
    echo_delay_ms: float = 1.0,
    size_bytes: int = 64,
    changes: Sequence[tuple[float, Profile]] = (),
) -> LinkRecord:
    """Run `strategy` over `link` for `duration_ms`; `changes` = [(at_ms, profile)] for set_profile."""
    end_ns = int(duration_ms * 1e6)
    tick_ns = int(tick_ms * 1e6)
    echo_ns = int(echo_delay_ms * 1e6)
    record = LinkRecord()
    pending_changes = sorted(((int(at * 1e6), p) for at, p in changes), key=lambda c: c[0])
    in_flight: list[tuple[int, int]] = []  # (release_ns, seq)
    echoes: list[tuple[int, int, int]] = []  # (arrives at sender, seq, delay_ns)
    newest = -1  # the receiver's newest seq
    sent_at: dict[int, int] = {}
    seq = 0
    next_tick_ns = 0
    next_send_ns = strategy.next_send_ns(0)
    for _ in range(50_000_000):  # bounded: far more events than any test needs
        t = min(next_send_ns, next_tick_ns, echoes[0][0] if echoes else end_ns + 1)
        if t > end_ns:
            break
        while pending_changes and pending_changes[0][0] <= t:
            link.set_profile(pending_changes.pop(0)[1])
        if echoes and echoes[0][0] == t:
            _, echo_seq, delay_ns = heapq.heappop(echoes)
            strategy.on_echo(echo_seq, delay_ns, t)
            next_send_ns = max(t, strategy.next_send_ns(t))
        elif next_tick_ns == t:
            echoed = 0
            # In arrival order; one that arrives after a newer one is outdated and not echoed.
            while in_flight and in_flight[0][0] <= t:
                release_ns, s = heapq.heappop(in_flight)
                if s > newest:
                    newest = s
                    if echoed < MAX_ECHOES_PER_STATUS:
                        heapq.heappush(echoes, (t + echo_ns, s, release_ns - sent_at[s]))
                        echoed += 1
            next_tick_ns += tick_ns
        else:
            verdict = link.submit(t, size_bytes)
            record.kind.append("WheelCommand")
            record.sent_ns.append(t)
            if verdict.releases:
                release_ns = verdict.releases[0].at_ns
                record.released_ns.append(release_ns)
                heapq.heappush(in_flight, (release_ns, seq))
            else:
                record.released_ns.append(-1)
                reason = verdict.dropped or "loss"
                record.dropped[reason] = record.dropped.get(reason, 0) + 1
            sent_at[seq] = t
            strategy.on_sent(seq, t)
            seq += 1
            next_send_ns = max(t + 1, strategy.next_send_ns(t))
    return record
