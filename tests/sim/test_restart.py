"""A controller killed mid-run and started again, in the simulator: the new process must resume
from the robot's pose, not send it back to the path's start (step 4's progress is re-found from
its first observation: wiremote.model.trajectory.refind_progress).

The simulator has no restart of its own, so the test puts a stand-in where it builds the
controller: the stand-in drops its node at the kill (a killed process: no timers, every datagram
to it lost) and DOWN_FOR_S later builds a fresh one, whose endpoint signs with a higher epoch, as
the soak's `kind = "kill"` does to the service. The robot's command or sensing watchdog holds the
wheels meanwhile; the peers take the new epoch once the old one has been silent 500 ms
(wire/codec.py EPOCH_SILENCE_NS), which the 2 s down time (the default soak schedule's) leaves.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import wiremote.sim.simulator as simulator
from wiremote.analysis import metrics as m
from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.wire.codec import EPOCH_SILENCE_NS, Codec
from wiremote.wire.endpoint import Endpoint

SEED = 7
# Killed at (true time, s): on the left lobe, and on the first branch of the right lobe (the run
# starts at the crossing, heading into the right lobe; a lap takes about 7.5 s).
KILLS_S = (5.0, 8.0)
DOWN_FOR_S = 2.0  # the default soak schedule's controller restart
AFTER_S = 3.0  # the deviation is read over this long after the restart
DURATION_S = max(KILLS_S) + DOWN_FOR_S + AFTER_S + 1.0
WARMUP_S = 3.0


class RestartingController:
    """The controller node as the simulator drives it, killed at down_ns and started afresh
    (build.controller_node, a higher epoch) at up_ns; times true, converted to its clock."""

    def __init__(self, config, start_ns: int, down_ns: int, up_ns: int, build_node) -> None:
        self.config = config
        clock = build.clock_spec(config, "controller")
        self.down_ns, self.up_ns = clock.local_ns(down_ns), clock.local_ns(up_ns)
        self.build_node = build_node
        self.node: Any = build_node(config, start_ns)
        self.endpoint: Endpoint | None = None  # set by RestartingEndpoint
        self.incarnations = 1

    def alive(self, now_ns: int) -> bool:
        """Whether a process runs at now_ns (its clock); starts the new one when it is due."""
        if now_ns < self.down_ns:
            return True
        if now_ns < self.up_ns:
            if self.node is not None:
                self.node = None  # killed: what it had not sent is lost with it
            return False
        if self.incarnations == 1:
            self.incarnations = 2
            self.node = self.build_node(self.config, now_ns)
            assert self.endpoint is not None
            codec = Codec("controller", simulator.SIM_KEY, simulator.SIM_EPOCH + 1)
            codec.clocks = self.node.peer_clocks
            self.endpoint.codec = codec
        return True

    @property
    def peer_clocks(self):
        return self.node.peer_clocks

    def handle_timer(self, now_ns: int) -> None:
        if self.alive(now_ns):
            self.node.handle_timer(now_ns)

    def next_timer_ns(self) -> int | None:
        if self.node is None:
            return self.up_ns
        due = self.node.next_timer_ns()
        if self.incarnations == 1 and (due is None or due > self.down_ns):
            return self.down_ns  # wake at the kill, so the process dies on time
        return due

    def handle_message(self, peer: str, message: object, now_ns: int) -> None:
        self.node.handle_message(peer, message, now_ns)

    def peer_restarted(self, peer: str, now_ns: int) -> None:
        self.node.peer_restarted(peer, now_ns)

    def take_outgoing(self) -> list:
        return [] if self.node is None else self.node.take_outgoing()

    def take_events(self) -> list:
        return [] if self.node is None else self.node.take_events()


class RestartingEndpoint(Endpoint):
    """The simulator's Endpoint; the restarting controller's refuses nothing but hears nothing
    while it is down (the datagram reaches no process)."""

    def __init__(self, node, codec, *args, **kwargs) -> None:
        super().__init__(node, codec, *args, **kwargs)
        if isinstance(node, RestartingController):
            node.endpoint = self

    def receive(self, datagram, addr, now_ns, parsed=None):
        node = self.node
        if isinstance(node, RestartingController) and not node.alive(now_ns):
            return None
        return super().receive(datagram, addr, now_ns, parsed)


def run(monkeypatch, cut: int, kill_s: float | None):
    """A simulated run at `cut`, the controller killed at kill_s for DOWN_FOR_S (None: never)."""
    config = resolve(
        overrides=[f"placement.architecture={cut}", f"warmup_s={WARMUP_S}"], seed=SEED, duration_s=DURATION_S
    )
    if kill_s is not None:
        original = build.controller_node
        down_ns, up_ns = int(kill_s * 1e9), int((kill_s + DOWN_FOR_S) * 1e9)

        def restarting(c, start_ns):
            return RestartingController(c, start_ns, down_ns, up_ns, original)

        monkeypatch.setattr(build, "controller_node", restarting)
        monkeypatch.setattr(simulator, "Endpoint", RestartingEndpoint)
    result = simulator.simulate(config)
    monkeypatch.undo()
    return result


def tracking(result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, along-path position, cross-track deviation), mm, of the true path, as the run's
    metrics read it (projected monotonically)."""
    c, truth = result.config, result.truth
    s, dev = m.tracking_series(
        build.path(c), truth["t_s"], truth["x_mm"], truth["y_mm"], c["robot.max_wheel_speed_mm_s"]
    )
    return truth["t_s"], s, dev


def figures(result, kill_s: float) -> dict[str, float]:
    """Deviation p95/max (mm) of the restart's phase (the kill to AFTER_S past the restart, as
    the soak's phase) and of the AFTER_S after the restart; the along-path distance covered then."""
    t, s, dev = tracking(result)
    up_s = kill_s + DOWN_FOR_S
    phase = dev[(t >= kill_s) & (t < up_s + AFTER_S)]
    after = (t >= up_s) & (t < up_s + AFTER_S)
    return {
        "phase_p95": float(np.percentile(phase, 95)),
        "phase_max": float(phase.max()),
        "after_p95": float(np.percentile(dev[after], 95)),
        "after_max": float(dev[after].max()),
        "covered_mm": float(s[after][-1] - s[after][0]),
    }


def baseline(result) -> dict[str, float]:
    """The undisturbed run's deviation p95 after warm-up, and the along-path distance it covers
    in AFTER_S."""
    t, s, dev = tracking(result)
    return {
        "p95": float(np.percentile(dev[t >= WARMUP_S], 95)),
        "covered_mm": float(np.interp(WARMUP_S + AFTER_S, t, s) - np.interp(WARMUP_S, t, s)),
    }


def test_the_down_time_lets_the_peers_take_the_new_epoch():
    assert DOWN_FOR_S * 1e9 > EPOCH_SILENCE_NS


@pytest.mark.parametrize("cut", range(6))
def test_a_restarted_controller_resumes_from_the_robots_pose(monkeypatch, cut):
    """The restart's phase keeps its deviation p95 within 2× the undisturbed run's (the soak's
    requirement), nothing after the restart strays beyond 3× it (and 10 mm), and the robot goes on
    along the path at its pace. Before, at cuts 3-5 the new controller's step 4 started from the
    path's start: killed on the left lobe, the robot turned in place and cut across the lobe (p95
    268 mm here, 248-261 in the soak, and 918 mm of progress lost). Killed on the right lobe's
    first branch, the start's own, the local walk caught up within a few periods (p95 10.3 mm):
    that kill checks that re-finding keeps what was right."""
    base = baseline(run(monkeypatch, cut, None))
    for kill_s in KILLS_S:
        restarted = run(monkeypatch, cut, kill_s)
        f = figures(restarted, kill_s)
        # The restart took place: the robot saw the controller's new epoch.
        assert sum(type(e).__name__ == "PeerRestarted" for e in restarted.events["robot"]) == 1
        assert f["phase_p95"] <= 2 * base["p95"], (kill_s, f, base)
        assert f["after_max"] <= max(3 * base["p95"], 10.0), (kill_s, f, base)
        assert f["covered_mm"] >= 0.8 * base["covered_mm"], (kill_s, f, base)


@pytest.mark.parametrize("cut", [3, 5])
def test_a_restarted_controller_is_deterministic(monkeypatch, cut):
    assert figures(run(monkeypatch, cut, KILLS_S[0]), KILLS_S[0]) == figures(
        run(monkeypatch, cut, KILLS_S[0]), KILLS_S[0]
    )
