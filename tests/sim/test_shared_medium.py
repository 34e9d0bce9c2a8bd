"""The simulator wires `links.<forward>_medium = "shared"` to one server for both directions."""

from __future__ import annotations

import numpy as np

from wiremote.config.resolution import resolve
from wiremote.sim.simulator import simulate

SERVICE_MS = 3.0


def run(medium: str):
    c = resolve(
        overrides=[
            f'links.controller_robot="service const {SERVICE_MS:g}ms"',
            f"links.controller_robot_medium={medium}",
        ],
        duration_s=4.0,
        seed=3,
    )
    return simulate(c, keep_events=False).links


def departures_ns(links) -> np.ndarray:
    """When each datagram of either wireless direction left the server, in order."""
    out = []
    for name in ("controller_robot", "robot_controller"):
        released = np.asarray(links[name].released_ns)
        out.append(released[released >= 0])
    return np.sort(np.concatenate(out))


def test_a_shared_medium_serves_one_packet_at_a_time_across_both_directions():
    gaps_ms = np.diff(departures_ns(run("shared"))) / 1e6
    # one server of constant service: departures of either direction are at least S apart
    assert gaps_ms.min() >= SERVICE_MS - 1e-6
    # a duplex medium has two servers: a datagram each way may leave at once
    assert (np.diff(departures_ns(run("duplex"))) / 1e6).min() < SERVICE_MS


def test_sharing_the_medium_delays_the_robots_status_stream():
    def mean_delay_ms(links, name):
        sent, released = np.asarray(links[name].sent_ns), np.asarray(links[name].released_ns)
        ok = released >= 0
        return float(np.mean(released[ok] - sent[ok]) / 1e6)

    shared, duplex = run("shared"), run("duplex")
    # duplex: the reverse copies no queue from "service const 3ms", so it has no delay at all;
    # shared: it copies the service and waits behind the forward stream's datagrams too
    assert mean_delay_ms(duplex, "robot_controller") == 0.0
    assert mean_delay_ms(shared, "robot_controller") > SERVICE_MS  # alone it would be S exactly
    # ... while the controller's stream, whose datagrams reach the server first, waits no less
    assert mean_delay_ms(duplex, "controller_robot") == SERVICE_MS
    assert mean_delay_ms(shared, "controller_robot") >= SERVICE_MS
