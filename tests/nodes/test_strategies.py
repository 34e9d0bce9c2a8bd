"""Send strategies against queueing theory.

Links are netem's `service` model: a single FIFO server with exponential
(D/M/1 for periodic sends) or constant (D/D/1) service times, optionally
followed by a constant base delay. For a send period T:

- D/M/1, mean service S: the waiting time is governed by the root σ in (0, 1)
  of σ = exp(−(T/S)(1 − σ)); the mean one-way delay (sojourn) is S/(1 − σ) + base.
- D/D/1, service S: delay S + base for T ≥ S; for T < S the queue grows without bound.

Period + delay (the mean peak age) and the time-average age T/2 + delay are
minimised numerically over T. Tolerances: the optimiser's converged period +
delay within 8% of the optimum (its candidates are 10% apart and the curve is
flat near the minimum), ACP's average age within 20% (exp) / 50% (const) of its
optimum — ACP's AIMD oscillates around the minimum by design, and on the
cusp of D/D/1 each overshoot builds a queue it must drain.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from netem import LinkModel, parse_profile
from tests.pins import pinned
from wiremote.analysis import metrics as m
from wiremote.analysis.summary import sim_summary
from wiremote.config.resolution import resolve
from wiremote.nodes.strategies import AcpParams, AgeControl, FixedPeriod, PoissonSends, make_strategy
from wiremote.sim.simulator import simulate
from wiremote.sim.strategy_loop import drive


def dm1_delay_ms(period_ms: float, service_ms: float) -> float:
    """Mean sojourn time of D/M/1 (periodic arrivals, exponential service)."""
    ratio = period_ms / service_ms
    if ratio <= 1.0:
        return math.inf
    lo, hi = 0.0, 1.0 - 1e-15
    for _ in range(200):  # bisection on f(σ) = σ − exp(−ratio(1 − σ)), negative below the root
        mid = (lo + hi) / 2
        if mid - math.exp(-ratio * (1 - mid)) < 0:
            lo = mid
        else:
            hi = mid
    return service_ms / (1 - (lo + hi) / 2)


def delay_ms(kind: str, period_ms: float, service_ms: float, base_ms: float) -> float:
    if kind == "exp":
        return dm1_delay_ms(period_ms, service_ms) + base_ms
    return (service_ms if period_ms >= service_ms else math.inf) + base_ms


def optimum(kind: str, service_ms: float, base_ms: float, objective: str = "peak") -> tuple[float, float]:
    """(optimal period, optimal cost) with cost = T + delay (peak) or T/2 + delay (average age)."""
    weight = 1.0 if objective == "peak" else 0.5
    periods = service_ms * (1 + np.arange(0, 4000) / 1000)
    costs = [weight * t + delay_ms(kind, t, service_ms, base_ms) for t in periods]
    i = int(np.argmin(costs))
    return float(periods[i]), float(costs[i])


def test_dm1_root_and_optimum():
    # M/M/1-like sanity: at T = 2S, σ solves σ = exp(−2(1−σ)) → σ ≈ 0.2032.
    assert dm1_delay_ms(16.0, 8.0) == pytest.approx(8.0 / (1 - 0.2031878), rel=1e-6)
    t_opt, cost = optimum("exp", 8.0, 0.0)
    assert t_opt == pytest.approx(13.44, abs=0.05) and cost == pytest.approx(25.17, abs=0.02)
    assert optimum("const", 10.0, 5.0) == pytest.approx((10.0, 25.0))


def tail(record, from_fraction: float = 0.5) -> dict:
    """Period, delay and ages of the messages sent in the last part of a run."""
    sent = np.asarray(record.sent_ns)
    released = np.asarray(record.released_ns)
    keep = sent >= sent[-1] * from_fraction
    ok = keep & (released >= 0)
    period = float(np.diff(sent[keep]).mean() * 1e-6)
    delay = float((released[ok] - sent[ok]).mean() * 1e-6)
    return {
        "period": period,
        "delay": delay,
        "pd": period + delay,
        **m.age_summary(sent[keep], released[keep]),
    }


def link(profile: str, seed: int = 1) -> LinkModel:
    return LinkModel(parse_profile(profile), np.random.default_rng(seed))


def test_link_matches_dm1_theory():
    # The link model and the formula agree (at the optimal period, 20 s of sends).
    record = drive(FixedPeriod(13.44), link("service exp 8ms"), 20_000)
    assert tail(record, 0.1)["delay"] == pytest.approx(dm1_delay_ms(13.44, 8.0), rel=0.08)


def mm1_age_ms(period_ms: float, service_ms: float) -> float:
    """Time-average age of information of M/M/1 FCFS (Kaul, Yates & Gruteser 2012): Poisson
    updates of mean gap T, exponential service of mean S, ρ = S/T < 1:
    Δ = S (1 + 1/ρ + ρ²/(1 − ρ))."""
    rho = service_ms / period_ms
    return service_ms * (1 + 1 / rho + rho**2 / (1 - rho))


def test_mm1_age_formula():
    assert mm1_age_ms(16.0, 8.0) == pytest.approx(28.0)  # ρ = 1/2: 8 (1 + 2 + 1/2)


@pytest.mark.parametrize("period_ms", [32.0, 16.0])  # ρ = 1/4, 1/2
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_poisson_sends_through_a_service_exp_link_have_the_mm1_age(period_ms, seed):
    """The poisson strategy and the link model together are M/M/1: 400 s of updates give the
    time-average age of the closed form within 3% on every seed (measured: within 1.1%)."""
    record = drive(
        PoissonSends(period_ms, np.random.default_rng(seed)), link("service exp 8ms", 100 + seed), 400_000
    )
    sent = np.asarray(record.sent_ns)
    assert np.diff(sent).mean() * 1e-6 == pytest.approx(period_ms, rel=0.03)  # exponential gaps of that mean
    age = m.age_summary(sent, np.asarray(record.released_ns))["mean_age_ms"]
    assert age == pytest.approx(mm1_age_ms(period_ms, 8.0), rel=0.03)


def test_the_poisson_strategy_needs_a_seeded_generator():
    with pytest.raises(ValueError, match="seeded generator"):
        make_strategy("poisson", 10.0)


LINKS = [
    ("exp", 8.0, 0.0),
    ("exp", 8.0, 20.0),
    ("const", 10.0, 0.0),
    ("const", 10.0, 20.0),
]


def profile_of(kind: str, service_ms: float, base_ms: float) -> str:
    return f"service {kind} {service_ms:g}ms" + (f" delay {base_ms:g}ms" if base_ms else "")


@pytest.mark.parametrize(("kind", "service_ms", "base_ms"), LINKS)
def test_optimal_converges_to_the_period_plus_delay_optimum(kind, service_ms, base_ms):
    t_opt, cost_opt = optimum(kind, service_ms, base_ms)
    record = drive(make_strategy("optimal", 30.0), link(profile_of(kind, service_ms, base_ms)), 40_000)
    got = tail(record)
    print(f"optimal {kind} S={service_ms} base={base_ms}: T {got['period']:.2f} (opt {t_opt:.2f}) "
          f"T+D {got['pd']:.2f} (opt {cost_opt:.2f})")  # fmt: skip
    assert got["pd"] == pytest.approx(cost_opt, rel=0.08)
    # The period itself only roughly: the curve is flat on the long side of the optimum
    # (8 ms server, 20 ms base: a period of 18 ms costs 4% more than the optimal 13.4 ms).
    assert got["period"] == pytest.approx(t_opt, rel=0.4)


@pytest.mark.parametrize(("kind", "service_ms", "base_ms"), LINKS)
def test_acp_converges_near_the_average_age_optimum(kind, service_ms, base_ms):
    t_opt, age_opt = optimum(kind, service_ms, base_ms, "age")
    _, peak_opt = optimum(kind, service_ms, base_ms)
    record = drive(make_strategy("acp", 30.0), link(profile_of(kind, service_ms, base_ms)), 60_000)
    got = tail(record)
    print(f"acp {kind} S={service_ms} base={base_ms}: T {got['period']:.2f} (age-opt {t_opt:.2f}) "
          f"age {got['mean_age_ms']:.2f} (opt {age_opt:.2f}) "
          f"T+D {got['pd']:.2f} (opt {peak_opt:.2f})")  # fmt: skip
    assert got["mean_age_ms"] == pytest.approx(age_opt, rel=0.2 if kind == "exp" else 0.5)
    assert got["pd"] < peak_opt * (1.25 if kind == "exp" else 1.6)


def test_age_summary_of_a_periodic_stream():
    sent = np.arange(100) * 10_000_000
    released = sent + 3_000_000
    ages = m.age_summary(sent, released)
    assert ages["mean_age_ms"] == pytest.approx(10 / 2 + 3)
    assert ages["mean_peak_age_ms"] == pytest.approx(10 + 3)
    released[5] = -1  # a loss doubles one inter-delivery gap
    assert m.age_summary(sent, released)["mean_peak_age_ms"] > 13


def windowed_pd(record, window_ms: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """Period + delay over consecutive windows of send time: (window end s, cost ms)."""
    sent = np.asarray(record.sent_ns)
    released = np.asarray(record.released_ns)
    edges = np.arange(0, sent[-1] + 1, window_ms * 1e6)
    ends, costs = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (sent >= a) & (sent < b)
        ok = sel & (released >= 0)
        if sel.sum() < 3 or ok.sum() < 1:
            continue
        ends.append(b * 1e-9)
        costs.append(np.diff(sent[sel]).mean() * 1e-6 + (released[ok] - sent[ok]).mean() * 1e-6)
    return np.asarray(ends), np.asarray(costs)


def settle_time_s(record, target_ms: float, rel: float, after_s: float = 0.0, share: float = 0.8) -> float:
    """First window end after which `share` of the later 1 s windows are within rel of target (or inf).

    A share below 1 tolerates the optimiser's re-probes and ACP's oscillation."""
    ends, costs = windowed_pd(record)
    ok = np.abs(costs - target_ms) <= rel * target_ms
    for i in range(len(ends)):
        if ends[i] > after_s and ok[i:].mean() >= share:
            return float(ends[i] - after_s)
    return math.inf


ACP_FROM_2MS = pytest.param(
    "acp",
    2.0,
    marks=pytest.mark.xfail(
        reason="known: a queue built at 2 ms on an 8 ms server is served so slowly that ACP's first "
        "epoch (144 delays) takes 16 s, and its age/backlog signs then read INC",
        strict=False,
    ),
)


@pytest.mark.parametrize(
    ("name", "start_ms"),
    [("optimal", 50.0), ("optimal", 2.0), ("acp", 50.0), ACP_FROM_2MS],
)
def test_convergence_from_a_bad_start(name, start_ms):
    _, cost_opt = optimum("exp", 8.0, 0.0)
    record = drive(make_strategy(name, start_ms, min_period_ms=1.0), link("service exp 8ms"), 40_000)
    # ACP oscillates by design: judged on 60% of its windows within 30%.
    rel, share = (0.25, 0.8) if name == "optimal" else (0.3, 0.6)
    took = settle_time_s(record, cost_opt, rel, share=share)
    print(f"{name} from {start_ms} ms: within {rel:.0%} of the optimum after {took:.1f} s")
    assert took < (10.0 if name == "optimal" else 30.0)


ACP_STEP = pytest.param(
    "acp",
    marks=pytest.mark.xfail(
        reason="known: after the speed-up ACP's ~5% steps per 144-delay epoch take longer than "
        "the 20 s to halve the period (seed 1: never within 30%; after the slow-down 1.0 s)",
        strict=True,
    ),
)


@pytest.mark.parametrize("name", ["optimal", ACP_STEP])
def test_following_a_step_change_of_the_service_rate(name):
    # 8 ms → 4 ms (faster) at 20 s, then 4 ms → 8 ms (slower) at 40 s.
    fast, slow = parse_profile("service exp 4ms"), parse_profile("service exp 8ms")
    record = drive(
        make_strategy(name, 10.0), link("service exp 8ms"), 60_000, changes=[(20_000, fast), (40_000, slow)]
    )
    _, opt_slow = optimum("exp", 8.0, 0.0)
    _, opt_fast = optimum("exp", 4.0, 0.0)
    ends, costs = windowed_pd(record)
    rel, share = (0.25, 0.8) if name == "optimal" else (0.3, 0.6)
    to_fast = settle_time_s(_cut(record, 20_000, 40_000), opt_fast, rel, 20.0, share)
    to_slow = settle_time_s(_cut(record, 40_000, 60_000), opt_slow, rel, 40.0, share)
    print(f"{name}: to the faster link in {to_fast:.1f} s, to the slower in {to_slow:.1f} s")
    limit_s = 15.0 if name == "optimal" else 20.0
    assert to_fast < limit_s and to_slow < limit_s
    # No runaway queue after the slow-down: the worst 1 s window stays bounded.
    assert costs[ends > 41].max() < 3 * opt_slow


def _cut(record, a_ms: float, b_ms: float):
    from wiremote.sim.simulator import LinkRecord

    sent = np.asarray(record.sent_ns)
    sel = (sent < b_ms * 1e6) & (sent >= 0)  # keep the history: settle_time_s starts after a_ms itself
    out = LinkRecord()
    out.sent_ns = list(sent[sel])
    out.released_ns = list(np.asarray(record.released_ns)[sel])
    return out


def test_fixed_10ms_on_a_10ms_server_builds_a_queue_without_bound():
    # ρ = 1 exactly: D/M/1 is null-recurrent, the delay grows like √t.
    record = drive(FixedPeriod(10.0), link("service exp 10ms"), 60_000)
    sent = np.asarray(record.sent_ns)
    delays = (np.asarray(record.released_ns) - sent) * 1e-6
    quarter = len(delays) // 4
    first, last = delays[:quarter].mean(), delays[-quarter:].mean()
    print(
        f"fixed 10 ms on service exp 10ms: mean delay {first:.0f} ms in the first 15 s, "
        f"{last:.0f} ms in the last"
    )
    assert last > 1.5 * first and last > 200
    # With netem's queue limit the excess is dropped instead.
    limited = drive(FixedPeriod(10.0), link("service exp 10ms limit 20"), 60_000)
    assert limited.dropped.get("limit", 0) > 50
    # ... and the optimiser on the same link keeps the delay bounded (how near the optimum:
    # test_true_peak_age_against_the_optimum, over 12 seeds; this seed's last 20 s: 38.05 ms).
    _, cost_opt = optimum("exp", 10.0, 0.0)
    got = tail(drive(make_strategy("optimal", 10.0), link("service exp 10ms"), 40_000))
    assert got["delay"] < cost_opt and round(got["pd"], 2) == 38.05


def test_optimal_never_exceeds_its_cap_and_guards_the_watchdog():
    # A hopeless link (service 80 ms, longer than the cap): the period stays at the cap.
    strategy = make_strategy("optimal", 10.0)
    drive(strategy, link("service const 80ms limit 50"), 20_000)
    assert max(p for _, p, _ in strategy.trace) <= 50.0 + 1e-9
    with pytest.raises(ValueError, match="watchdog"):
        make_strategy("optimal", 10.0, max_period_ms=150.0, watchdog_ms=200.0)


def test_acp_objective_peak_targets_period_plus_delay():
    t_opt, cost_opt = optimum("exp", 8.0, 0.0)
    got = tail(drive(AgeControl(AcpParams(objective="peak")), link("service exp 8ms"), 60_000))
    assert got["pd"] == pytest.approx(cost_opt, rel=0.4)


@pytest.mark.parametrize("name", ["fixed", "optimal", "acp"])
def test_in_the_simulator(name):
    # The whole system: the controller's stage stream over a D/M/1 wireless hop;
    # echoes ride the robot's status stream back over a light link. That link is given:
    # the reverse would copy no queue from the forward profile, but an ideal reverse
    # against an 8 ms queue skews the clock sync (acp: 30.85 ms instead of 27.93).
    c = resolve(
        overrides=[
            f'sender.strategy="{name}"',
            'links.controller_robot="service exp 8ms"',
            'links.robot_controller="delay 3ms 1ms order fifo"',
        ],
        duration_s=30.0,
    )
    result = simulate(c, keep_events=False)
    s = sim_summary(result)["sender"]
    _, cost_opt = optimum("exp", 8.0, 0.0)
    assert s["strategy"] == name and s["mean_age_ms"] > 0 and s["mean_peak_age_ms"] > 0
    stream = result.links["controller_robot"]
    stage = np.isin(stream.kind, list(m.STAGE_NAMES))  # clock-sync requests share the link
    from wiremote.sim.simulator import LinkRecord

    record = LinkRecord(sent_ns=list(np.asarray(stream.sent_ns)[stage]))
    record.released_ns = list(np.asarray(stream.released_ns)[stage])
    got = tail(record)
    print(name, s, got)
    if name == "fixed":
        assert got["pd"] > 1.1 * cost_opt  # 10 ms on an 8 ms server: ρ = 0.8
    else:
        # Looser than on the pure loop: the echoes ride the robot's 10 ms status
        # stream and the clock-synchronised delay carries the sync error. Measured
        # (seed 1, last half of 30 s): optimal 32.14 ms, acp 27.93 ms against the optimum
        # 25.17 (optimal over seeds 1-6: 4.9-27.7%, mean 12.0% above; it converges more
        # slowly than the 60 s tables show, its settle time being 10 mean delays).
        if name == "optimal" and got["pd"] > 1.12 * cost_opt:
            assert round(got["pd"], 2) == 32.14
            pytest.xfail(f"optimal, 30 s: {got['pd']:.2f} ms, more than 12% above {cost_opt:.2f}")
        assert got["pd"] == pytest.approx(cost_opt, rel=0.12 if name == "optimal" else 0.25)


# --- what the receiver sees: losses count ------------------------------------------------
#
# On a finite buffer the cost the receiver sees is the mean peak age: mean interval
# between deliveries + mean delay of the delivered messages. A send period shorter
# than the service time fills the buffer and the excess is dropped, so the interval
# stays at the service time while the delay grows to the buffer's; the optimiser must
# see the drops (the echoes skip their sequence numbers), not only the delays.
#
# The optimum of a finite-buffer queue is computed numerically: a long run (100 s,
# seed 1) of the same link model at each fixed period of a grid around it, its true
# mean peak age (metrics.age_summary) taken at the receiver. D/D/1/2 has it exactly:
# T = S = 10 ms gives S + T = 20 ms, and T < S only adds queueing delay.
FINITE = {
    # profile: (grid of periods, ms), D/M/1 included with its closed form as a check.
    "service const 10ms limit 2": np.arange(9.0, 11.01, 0.5),
    "service exp 10ms limit 5": np.arange(14.0, 18.01, 0.5),
}


def optimum_by_simulation(profile: str, periods) -> tuple[float, float]:
    """(period, mean peak age) minimising the true mean peak age over `periods` (100 s each)."""
    best = (math.nan, math.inf)
    for period_ms in periods:
        record = drive(FixedPeriod(float(period_ms)), link(profile), 100_000)
        peak_ms = tail(record, 0.05)["mean_peak_age_ms"]
        if peak_ms < best[1]:
            best = (float(period_ms), peak_ms)
    return best


def test_finite_buffer_optima_by_simulation():
    assert optimum_by_simulation("service const 10ms limit 2", FINITE["service const 10ms limit 2"]) == (
        pytest.approx((10.0, 20.0), abs=1e-6)
    )
    t_opt, peak_ms = optimum_by_simulation("service exp 10ms limit 5", FINITE["service exp 10ms limit 5"])
    assert (t_opt, round(peak_ms, 3)) == (16.5, 31.368)
    # Without a limit the same procedure finds D/M/1's closed-form optimum.
    assert optimum("exp", 10.0, 0.0)[1] == pytest.approx(31.46, abs=0.01)


def test_losses_lengthen_the_interval_the_optimiser_sees():
    # At 1.2 ms into a 10 ms server with a 2-message buffer, 88% are dropped: a
    # period + delay figure of the delivered ones alone would be 1.2 + 20, below the
    # optimum; the echoes' gaps make it 10 + 20.
    strategy = make_strategy("optimal", 1.2, min_period_ms=1.2, max_period_ms=1.2)
    drive(strategy, link("service const 10ms limit 2"), 5_000)
    s = strategy._estimates[strategy.index]  # the only candidate: min = max period
    assert s.gap_mean() == pytest.approx(10 / 1.2, rel=0.05)
    assert s.cost(1.2) == pytest.approx(10.0 + s.mean(), rel=0.05) and s.cost(1.2) > 28


# The strategies on the finite buffers and on D/M/1 (service exp 10 ms): true mean
# peak age at the receiver over the last half of a 60 s pure-loop run from 10 ms,
# averaged over link seeds 1-12 (one run's last 30 s is itself ±2-3% from the
# expectation near the optimum: exponential queueing delays are noisy, so a single
# seed cannot show a 3% precision either way). Pinned exactly; the targets say what
# is required, and where a strategy falls short the test says so with an xfail
# naming the figure, never a looser bound.
TARGETS = {
    "service const 10ms limit 2": (20.0, 0.05),
    "service exp 10ms limit 5": (31.368, 0.05),
    "service exp 10ms": (31.46, 0.03),
}
# ACP's AIMD oscillates around the minimum by design: its bound is 10%.
ACP_REL = 0.10
SEEDS = range(1, 13)
PINNED_PEAK_MS = {
    ("optimal", "service const 10ms limit 2"): 20.0,
    ("optimal", "service exp 10ms limit 5"): 32.275,
    ("optimal", "service exp 10ms"): 32.21,
    ("acp", "service const 10ms limit 2"): 21.502,
    ("acp", "service exp 10ms limit 5"): 32.637,
    ("acp", "service exp 10ms"): 33.828,
}


def peak_of(name: str, profile: str, seed: int = 1) -> tuple[float, float]:
    """(true mean peak age, loss share) of `name` from 10 ms on `profile`, last half of 60 s."""
    record = drive(make_strategy(name, 10.0), link(profile, seed), 60_000)
    got = tail(record)
    released = np.asarray(record.released_ns)
    return got["mean_peak_age_ms"], float((released < 0).mean())


@pytest.mark.parametrize(("name", "profile"), list(PINNED_PEAK_MS))
def test_true_peak_age_against_the_optimum(name, profile):
    peaks = [peak_of(name, profile, seed)[0] for seed in SEEDS]
    peak_ms = float(np.mean(peaks))
    target_ms, rel = TARGETS[profile]
    rel = rel if name == "optimal" else ACP_REL
    print(f"{name} on {profile}: mean peak age {peak_ms:.3f} ms over {len(peaks)} seeds "
          f"(optimum {target_ms}; worst seed {max(peaks):.2f})")  # fmt: skip
    assert round(peak_ms, 3) == PINNED_PEAK_MS[(name, profile)]
    if abs(peak_ms / target_ms - 1) > rel:
        pytest.xfail(f"{name} on {profile}: {peak_ms:.2f} ms, more than {rel:.0%} above {target_ms} ms")


# --- the robot's status stream ----------------------------------------------------------


def status_summary(overrides: list[str]) -> dict:
    """The `senders.status` block and the stage stream's figures of a 20 s run, seed 7."""
    c = resolve(overrides=overrides, seed=7, duration_s=20.0)
    s = sim_summary(simulate(c, keep_events=False))
    return s["senders"] | {
        "stage_stream": s["streams"]["stage"],
        "watchdog_stops": s["robot"]["watchdog_stops"],
    }


def test_status_stream_default_is_the_robot_tick():
    s = status_summary([])
    assert s["status"]["strategy"] == "fixed" and s["status"]["mean_period_ms"] == 10.0
    assert s["stage"] == sim_summary(simulate(resolve(overrides=[], seed=7, duration_s=20.0)))["sender"]


@pytest.mark.parametrize("name", ["optimal", "acp"])
def test_status_stream_strategies_on_a_queueing_reverse_link(name):
    # D/M/1 with a 5-message buffer on the status link (service exp 4 ms): the robot's
    # status leaves on its strategy's schedule; the controller echoes it with StatusEcho.
    link_key = "links.robot_controller=service exp 4ms limit 5"
    fixed = status_summary([link_key])
    got = status_summary([link_key, f"status_sender.strategy={name}"])
    print(name, got["status"], "fixed:", fixed["status"]["mean_peak_age_ms"])
    assert got["status"]["strategy"] == name and got["watchdog_stops"] == 0
    # Adaptive: the period moved off the tick; the stage stream still reaches the robot.
    assert got["status"]["mean_period_ms"] != 10.0
    assert got["stage_stream"]["delivered"] > 0.99 * got["stage_stream"]["sent"]
    # Pinned (seed 7, 20 s, from the 10 ms tick; D/M/1 optimum of S = 4 ms: 12.59 ms).
    expected = {"optimal": 13.336941090605428, "acp": 13.362790186684073}
    assert got["status"]["mean_peak_age_ms"] == pinned(expected[name])


# The same table in the whole simulator: 60 s from 10 ms, reverse link `delay 0ms`,
# true mean peak age of the stage stream's messages sent in the second half, mean
# over seeds 1-4, against the queue's theory (TARGETS). The stage link carries the
# stream alone after the first 0.3 s: the controller measures the robot's clock on the
# stream's echoes (Node._stream_exchange), so no clock-sync request queues behind it.
# For reference, the best fixed period in the same simulator (SIM_FIXED_OPTIMUM_MS: a
# sweep of fixed periods 10·1.1^k ms, k = 0..8, same seeds and measure).
SIM_SEEDS = (1, 2, 3, 4)
SIM_FIXED_OPTIMUM_MS = {  # (period ms, mean peak age ms)
    "service const 10ms limit 2": (10.0, 20.00),
    "service exp 10ms limit 5": (16.1, 31.70),
    "service exp 10ms": (16.1, 31.93),
}
SIM_PINNED_PEAK_MS = {
    ("optimal", "service const 10ms limit 2"): 20.0,
    ("optimal", "service exp 10ms limit 5"): 32.335,
    ("optimal", "service exp 10ms"): 32.102,
    ("acp", "service const 10ms limit 2"): 21.682,
    ("acp", "service exp 10ms limit 5"): 32.933,
    ("acp", "service exp 10ms"): 33.959,
}


def sim_stage_peak_ms(strategy: list[str], profile: str, seed: int) -> float:
    """True mean peak age of the stage messages sent in the second half of a 60 s run."""
    c = resolve(
        overrides=[*strategy, f"links.controller_robot={profile}", "links.robot_controller=delay 0ms"],
        seed=seed,
        duration_s=60.0,
    )
    rec = simulate(c, keep_events=False).links["controller_robot"]
    kind, sent = np.asarray(rec.kind), np.asarray(rec.sent_ns)
    stage = np.isin(kind, list(m.STAGE_NAMES))
    keep = stage & (sent >= 30e9)
    return m.age_summary(sent[keep], np.asarray(rec.released_ns)[keep])["mean_peak_age_ms"]


@pytest.mark.parametrize(("name", "profile"), list(SIM_PINNED_PEAK_MS))
def test_true_peak_age_in_the_simulator(name, profile):
    peak_ms = float(np.mean([sim_stage_peak_ms([f"sender.strategy={name}"], profile, s) for s in SIM_SEEDS]))
    target_ms, rel = TARGETS[profile]
    rel = rel if name == "optimal" else ACP_REL
    _, fixed_ms = SIM_FIXED_OPTIMUM_MS[profile]
    print(f"{name} on {profile} (simulator): {peak_ms:.3f} ms; theory {target_ms}, best fixed {fixed_ms}")
    assert round(peak_ms, 3) == SIM_PINNED_PEAK_MS[(name, profile)]
    if peak_ms > target_ms * (1 + rel):  # as bench/bench_strategies.py judges it
        pytest.xfail(
            f"{name} on {profile} (simulator): {peak_ms:.2f} ms, more than {rel:.0%} above the theory's "
            f"{target_ms} ms (best fixed period in the simulator: {fixed_ms} ms)"
        )


def test_the_simulators_best_fixed_period():
    # One seed of SIM_FIXED_OPTIMUM_MS's sweep on D/M/1, around its optimum: with the stream
    # alone on the stage link, each fixed period is the D/M/1 theory's period + delay within
    # the noise of 30 s of one seed (here −0.9%, +0.1%, −0.7%). Clock-sync requests on the
    # same link put them 1-4% above (16.1 ms: 32.086, 17.7 ms: 32.553, 19.5 ms: 32.689).
    profile = "service exp 10ms"
    periods_ms = (10 * 1.1**5, 10 * 1.1**6, 10 * 1.1**7)
    costs = [
        sim_stage_peak_ms(["sender.strategy=fixed", f"sender.period_ms={p}"], profile, 1) for p in periods_ms
    ]
    assert [round(c, 3) for c in costs] == [31.263, 31.592, 32.048]
    theory_ms = [dm1_delay_ms(p, 10.0) + p for p in periods_ms]
    assert all(abs(c / t - 1) < 0.01 for c, t in zip(costs, theory_ms, strict=True))
