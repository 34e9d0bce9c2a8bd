"""One direction of the proxy (`netem.proxy.Link`) without sockets: corruption and reset."""

from __future__ import annotations

import numpy as np

from netem import parse_profile
from netem.proxy import Address, Link, ProxyConfig, RateLimitedLog, UdpProxy, log

MS = 1_000_000


class _Collect:
    """Stands in for the release scheduler: keeps what would be sent."""

    def __init__(self) -> None:
        self.copies: list = []

    def submit(self, due_ns, release, copy, on_drop=None) -> None:
        self.copies.append(copy)

    def count_error(self, reason, detail) -> None:
        raise AssertionError(f"unexpected release error {reason}: {detail}")


def test_a_corrupted_copy_has_exactly_one_bit_flipped_and_is_counted():
    scheduler = _Collect()
    link = Link("up", parse_profile("corrupt 25%"), np.random.default_rng(3), scheduler, RateLimitedLog(log))
    data = bytes(range(40))
    for i in range(400):
        link.offer(data, i * MS, None, ("127.0.0.1", 9), None)
    flipped = [bin(int.from_bytes(c.data) ^ int.from_bytes(data)).count("1") for c in scheduler.copies]
    assert len(flipped) == 400 and set(flipped) == {0, 1}
    corrupted = flipped.count(1)
    assert corrupted == link.stats.corrupted == link.model.stats.corrupted == 102
    assert link.stats.snapshot()["corrupted"] == corrupted


def test_reset_restores_the_draws_the_proxy_started_with():
    config = ProxyConfig(
        Address("127.0.0.1", 0),
        Address("127.0.0.1", 9),
        up_profile=parse_profile("delay 5ms 4ms loss 30% corrupt 10%"),
        seed=5,
    )
    proxy = UdpProxy(config)  # not started: no socket, no thread

    def verdicts() -> list:
        return [proxy.up.model.submit(i * MS, 100) for i in range(300)]

    first = verdicts()
    proxy.reset()
    assert verdicts() == first
