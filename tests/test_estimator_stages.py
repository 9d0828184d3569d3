"""Each estimator stage against exact rigid-body truths (docs/algorithm.md), one concept per test."""

from __future__ import annotations

import functools
import math
import random
from dataclasses import replace

import pytest

from agents.estimator import DEFAULT, THESIS
from agents.estimator.centroid import centroid_step
from agents.estimator.consensus import CascadedConsensus, DynamicConsensus, new_consensus
from agents.estimator.edge import EdgeEstimator
from agents.estimator.mass import DifferencedMassRegression, FilteredMassRegression
from agents.estimator.observer import KalmanCoMObserver, ThesisCoMObserver
from agents.estimator.omega import RateTracker
from agents.estimator.planar import rotate
from agents.estimator.velocity import com_velocity
from topologies import load_topology, metropolis_weight

TS = 0.002


def perp(v: tuple[float, float]) -> tuple[float, float]:
    """`Q v` with `Q = [[0, -1], [1, 0]]`: rotation by +90° (`v⊥`)."""
    return (-v[1], v[0])


def rotating_edge(z0: tuple[float, float], omega_of_t, t: float) -> tuple:
    """z_ij(t) and ż_ij(t) = ω Q z_ij for a rigid body turning at ω(t) (θ by the trapezoid)."""
    n = max(1, int(t / TS))
    theta = sum(0.5 * (omega_of_t(i * TS) + omega_of_t((i + 1) * TS)) * TS for i in range(n))
    z = rotate(z0, theta)
    w = omega_of_t(t)
    return z, (-w * z[1], w * z[0])


def feed_edge(edge: EdgeEstimator, z0, omega, seconds: float, noise: float = 0.0,
              seed: int = 0) -> tuple:
    rng = random.Random(seed)
    theta = 0.0
    z = z0
    for k in range(int(seconds / TS)):
        t = k * TS
        w = omega(t)
        z = rotate(z0, theta)
        zdot = (-w * z[1] + rng.gauss(0, noise), w * z[0] + rng.gauss(0, noise))
        edge.add_sample(t, zdot)
        theta += 0.5 * (w + omega(t + TS)) * TS
    return z, theta


@pytest.mark.parametrize("omega0", [0.8, -1.3])
def test_stages_1_to_3_edge_length_and_sign(omega0: float) -> None:
    """ż_ij = ω Q z_ij ⇒ |d_ij| = ‖z_ij‖ and sign(d_ij) = -sign(ω) (stage 3)."""
    z0 = (0.31, -0.22)
    edge = EdgeEstimator(DEFAULT)
    feed_edge(edge, z0, lambda t: omega0, 2.0)
    assert edge.ready
    assert abs(edge.d) == pytest.approx(math.hypot(*z0), abs=1e-6)
    assert math.copysign(1, edge.d) == -math.copysign(1, omega0)
    assert edge.omega == pytest.approx(omega0, abs=1e-6)  # stage 6 term (Q z)ᵀż/|z|²


def test_stage_4_edge_vector_tracks_the_rotating_edge_between_samples() -> None:
    z0 = (0.4, 0.1)
    omega = 1.1
    edge = EdgeEstimator(DEFAULT)
    _, theta = feed_edge(edge, z0, lambda t: omega, 2.0)
    last_t = edge.last_t
    for lag in (0.0, TS, 3 * TS):
        # The last sample was at last_t; the body has turned by ω·lag since.
        truth = rotate(z0, theta - omega * TS + omega * lag)
        est = edge.z_at(last_t + lag)
        assert math.dist(est, truth) < 1e-6


def test_stage_3_under_velocity_noise_is_unbiased() -> None:
    z0 = (0.45, 0.2)
    edge = EdgeEstimator(DEFAULT)
    feed_edge(edge, z0, lambda t: 1.0, 10.0, noise=0.007, seed=3)
    assert abs(abs(edge.d) - math.hypot(*z0)) < 1e-3


def test_stage_3b_sign_follows_a_reversal() -> None:
    z0 = (0.5, 0.0)
    edge = EdgeEstimator(DEFAULT)
    feed_edge(edge, z0, lambda t: 1.0 if t < 4.0 else -1.0 * min(1.0, (t - 4.0) * 4), 8.0)
    assert edge.d > 0  # ω < 0 now
    assert abs(edge.d) == pytest.approx(0.5, abs=1e-4)


def test_thesis_edge_converges_without_noise() -> None:
    z0 = (0.3, 0.3)
    edge = EdgeEstimator(THESIS)
    feed_edge(edge, z0, lambda t: 0.9, 22.0)  # the thesis's 10 000-sample steadiness criterion
    assert edge.ready
    assert abs(edge.d) == pytest.approx(math.hypot(*z0), rel=1e-3)
    assert edge.d < 0


def centroid_run(topo_name: str, noise: float, ticks: int, seed: int = 0) -> tuple:
    """Stage 5 synchronous iterations on a static geometry with antisymmetric (noisy) edges."""
    topo = load_topology(topo_name)
    rng = random.Random(seed)
    pts = {a: (rng.uniform(-1, 1), rng.uniform(-1, 1)) for a in topo.agents}
    g = (sum(p[0] for p in pts.values()) / topo.n, sum(p[1] for p in pts.values()) / topo.n)
    z = {a: (0.0, 0.0) for a in topo.agents}
    sums = []
    for _ in range(ticks):
        edges = {}
        for a, b in topo.edges:
            e = (pts[a][0] - pts[b][0] + rng.gauss(0, noise), pts[a][1] - pts[b][1]
                 + rng.gauss(0, noise))
            edges[(a, b)], edges[(b, a)] = e, (-e[0], -e[1])
        z = {a: centroid_step(z[a], [(metropolis_weight(topo.degree(a), topo.degree(b)), z[b],
                                      edges[(a, b)]) for b in topo.neighbours(a)])
             for a in topo.agents}
        sums.append((sum(v[0] for v in z.values()), sum(v[1] for v in z.values())))
    truth = {a: (p[0] - g[0], p[1] - g[1]) for a, p in pts.items()}
    return z, truth, sums


@pytest.mark.parametrize("topo_name", ["line4", "ring:5", "line:8", "star4"])
def test_stage_5_centroid_converges_to_p_i_minus_p_g(topo_name: str) -> None:
    z, truth, _ = centroid_run(topo_name, 0.0, 2000)
    for a in z:
        assert math.dist(z[a], truth[a]) < 1e-9


def test_stage_5_sum_invariant_holds_under_noise() -> None:
    """Σ ẑ_i = 0 at every step with symmetric W and antisymmetric edges, even with noise."""
    z, truth, sums = centroid_run("line4", 0.01, 3000, seed=2)
    assert max(math.hypot(*s) for s in sums) < 1e-12
    assert max(math.dist(z[a], truth[a]) for a in z) < 0.03  # noisy, but no drift


def test_stage_6_rate_tracker_follows_a_ramp_without_lag() -> None:
    tracker = RateTracker(5.0, 0.8)
    for k in range(3000):
        t = k * TS
        tracker.update(t, 0.5 + 0.3 * t)
    assert tracker.at(3000 * TS) == pytest.approx(0.5 + 0.3 * 3000 * TS, abs=1e-6)


def test_stage_6_rate_tracker_reduces_white_noise() -> None:
    rng = random.Random(1)
    tracker = RateTracker(5.0, 0.8)
    errs = []
    for k in range(20000):
        tracker.update(k * TS, 1.0 + rng.gauss(0, 0.02))
        if k > 1000:
            errs.append(tracker.at(k * TS) - 1.0)
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert rms < 0.02 / 3


def consensus_run(order: int, ticks: int, topo_name: str = "line4",
                  new=CascadedConsensus) -> tuple:
    """Stage 7: agents track the average of inputs r_i(t) that rotate (like torque-producing
    forces do) plus a common drift, on an ideal network (every state one tick old)."""
    topo = load_topology(topo_name)
    phase = {a: 2 * math.pi * i / topo.n for i, a in enumerate(topo.agents)}

    def r(a: int, t: float) -> tuple[float, float, float]:
        return (math.cos(t + phase[a]) + 0.2 * t, math.sin(t + phase[a]) - 0.1 * t, 0.3 * t)

    cons = {a: new(order, r(a, 0.0)) for a in topo.agents}
    worst = 0.0
    invariant = 0.0
    for k in range(1, ticks):
        t = k * TS
        states = {a: c.states() for a, c in cons.items()}
        fluxes = {a: c.shared_flux(topo.neighbours(a), k - 1) for a, c in cons.items()}
        for a in topo.agents:
            w = [(b, metropolis_weight(topo.degree(a), topo.degree(b)), states[b],
                  fluxes[b].get(a), k - 1) for b in topo.neighbours(a)]
            cons[a].step(k, r(a, t), w)
        mean = tuple(sum(r(a, t)[c] for a in topo.agents) / topo.n for c in range(3))
        for s in range(order):
            total = sum(c.x[s][0] for c in cons.values()) / topo.n
            invariant = max(invariant, abs(total - mean[0]))
        if k > ticks // 2:
            worst = max(worst, max(math.dist(c.value, mean) for c in cons.values()))
    return worst, invariant


def test_stage_7_consensus_tracks_a_changing_average_and_keeps_its_invariant() -> None:
    err1, inv1 = consensus_run(1, 4000)
    err2, inv2 = consensus_run(2, 4000)
    assert inv1 < 1e-12 and inv2 < 1e-12  # Σ x_i = Σ r_i, every stage
    assert err1 < 0.02
    assert err2 < err1 / 20  # the cascade divides the tracking error (ratio within one run)


def test_first_order_consensus_step_is_zhu_martinez() -> None:
    """x_i(t+1) = x_i(t) + Σ_j W_ij (x_j(t) - x_i(t)) + r_i(t+1) - r_i(t), any dimension."""
    cons = CascadedConsensus(1, (2.0,))  # r_i(t) = 2
    cons.x = [(1.0,)]  # x_i(t) = 1
    cons.step(1, (2.5,), [(2, 0.25, ((3.0,),), None, 0), (3, 0.5, ((1.0,),), None, 0)])
    assert cons.value == pytest.approx((1.0 + 0.25 * 2.0 + 0.5 * 0.0 + 0.5,))


def test_consensus_variants_share_one_interface() -> None:
    """Every `consensus` choice is a DynamicConsensus the agent steps the same way; on an ideal
    network "balanced" is exactly "first-order", and "pi" tracks the same average."""
    runs = {}
    for kind in ("first-order", "balanced", "pi"):
        cfg = replace(DEFAULT, team="consensus", consensus=kind, consensus_order=2)

        def new(order: int, r0: tuple, cfg=cfg) -> DynamicConsensus:
            return new_consensus(cfg, r0)
        assert isinstance(new(2, (0.0, 0.0, 0.0)), DynamicConsensus)
        runs[kind] = consensus_run(2, 3000, new=new)
    assert runs["balanced"] == runs["first-order"]
    assert runs["first-order"][0] < 0.002 and runs["pi"][0] < 0.02


def true_system(x, u, dt):
    """RK4 step of ẋ1 = -x2 x3, ẋ2 = x1 x3, ẋ3 = x4 (x1 u2 - x2 u1) + x4 u3, ẋ4 = 0."""
    def f(s):
        x1, x2, x3, x4 = s
        return (-x2 * x3, x1 * x3, x4 * (x1 * u[1] - x2 * u[0]) + x4 * u[2], 0.0)

    k1 = f(x)
    k2 = f([a + 0.5 * dt * b for a, b in zip(x, k1)])
    k3 = f([a + 0.5 * dt * b for a, b in zip(x, k2)])
    k4 = f([a + dt * b for a, b in zip(x, k3)])
    return [a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]


def inputs(t: float) -> tuple[float, float, float]:
    return (1.5 * math.sin(0.9 * t), 1.0 * math.cos(0.5 * t) + 0.3, 0.1 + 0.05 * math.sin(0.3 * t))


@functools.cache
def run_thesis_observer(ke2: float, seconds: float) -> tuple:
    x = [0.0, 1.0, 0.0, 0.1]
    obs = ThesisCoMObserver(omega0=0.0, j_init=1.0, ke=1.0, k=ke2)
    for k in range(int(seconds / TS)):
        u = inputs(k * TS)
        obs.step(x[2], x[2], u, TS)
        x = true_system(x, u, TS)
    return obs, x


@pytest.mark.parametrize("ke2", [15.0, 20.0])
def test_stage_9_thesis_observer_fig_5_13(ke2: float) -> None:
    """The thesis's Fig. 5.13 set-up: Ts = 2 ms, backward Euler, true initial state (0, 1, 0, 0.1),
    k_e1 = 1, k_e2 ∈ {15, 20}: x̂4 → 0.1 (k_e2 = 1 is far too slow) — and z_C is recovered as
    (ξ̂1, ξ̂2)/x̂4; the thesis's ξ̂/ξ̂4 is k_e2 times too large."""
    obs, x = run_thesis_observer(ke2, 150.0)
    slow, _ = run_thesis_observer(1.0, 150.0)
    assert abs(obs.inv_inertia - 0.1) < 0.015
    assert abs(slow.inv_inertia - 0.1) > 0.3
    assert math.dist(obs.z_c, (x[0], x[1])) < 0.1 * math.hypot(x[0], x[1])
    thesis_formula = (obs.xi[0] / obs.xi[3], obs.xi[1] / obs.xi[3])
    assert math.hypot(*thesis_formula) == pytest.approx(ke2 * math.hypot(*obs.z_c), rel=1e-9)


def test_stage_9_kalman_observer_recovers_z_c_and_inertia() -> None:
    J, zc = 0.6, (-0.17, 0.05)
    x = [zc[0] / J, zc[1] / J, 0.8, 1.0 / J]  # ξ = (z_C/J, ω, 1/J)
    state = [zc[0], zc[1], 0.8, 1.0 / J]
    # 10 ms blocks: the state is of the last block's end, compared with the truth of now.
    obs = KalmanCoMObserver(omega0=0.8, j_init=1.0, meas_std=0.01, omega_q=1e-6, period_s=0.01)
    for k in range(int(20 / TS)):
        u = (2 * math.sin(0.8 * k * TS), 2 * math.cos(1.3 * k * TS), 0.3 * math.sin(0.45 * k * TS))
        obs.step(state[2], state[2], u, TS)
        state = true_system(state, u, TS)
    del x
    assert obs.inertia == pytest.approx(J, rel=1e-3)
    assert math.dist(obs.z_c, (state[0], state[1])) < 1e-3


def test_stage_10_com_velocity_of_a_rigid_body() -> None:
    v_c, omega, p_c = (0.3, -0.1), 0.7, (1.0, 2.0)
    p_i, p_g = (1.4, 2.3), (1.1, 1.8)
    v_i = (v_c[0] + omega * perp((p_i[0] - p_c[0], p_i[1] - p_c[1]))[0],
           v_c[1] + omega * perp((p_i[0] - p_c[0], p_i[1] - p_c[1]))[1])
    z_i = (p_i[0] - p_g[0], p_i[1] - p_g[1])
    z_c = (p_g[0] - p_c[0], p_g[1] - p_c[1])
    assert com_velocity(v_i, omega, z_i, z_c) == pytest.approx(v_c, abs=1e-12)


def mass_data(m: float, noise: float, seconds: float, seed: int = 0):
    rng = random.Random(seed)
    v = [0.0, 0.0]
    for k in range(int(seconds / TS)):
        t = k * TS
        f = (2.0 * math.sin(1.1 * t), 1.5 * math.cos(0.7 * t))
        yield (v[0] + rng.gauss(0, noise), v[1] + rng.gauss(0, noise)), f
        v[0] += TS * f[0] / m
        v[1] += TS * f[1] / m


def test_stage_11_filtered_mass_is_exact_and_unbiased_under_noise() -> None:
    exact = FilteredMassRegression(tau_s=1.0, friction="none", period_s=DEFAULT.mass_period_s)
    for v, f in mass_data(5.35, 0.0, 20.0):
        exact.update(v, f, TS)
    assert exact.mass == pytest.approx(5.35, rel=1e-9)
    noisy = FilteredMassRegression(tau_s=1.0, friction="none", period_s=DEFAULT.mass_period_s)
    for v, f in mass_data(5.35, 0.01, 40.0, seed=4):
        noisy.update(v, f, TS)
    assert noisy.mass == pytest.approx(5.35, rel=0.01)
    assert noisy.mass_rel_std is not None and noisy.mass_rel_std < 0.01


def test_stage_11_thesis_differenced_regression_is_exact_without_noise() -> None:
    thesis = DifferencedMassRegression(n_agents=4)
    for v, f in mass_data(5.35, 0.0, 20.0):
        thesis.update(v, f, TS)
    assert thesis.mass == pytest.approx(5.35, rel=1e-2)  # S(0) = I is a (small) prior


def test_stage_11_viscous_friction_is_identified() -> None:
    m, beta = 4.0, -0.8
    reg = FilteredMassRegression(tau_s=1.0, friction="viscous",
                                 period_s=DEFAULT.mass_period_s)
    v = [0.0, 0.0]
    for k in range(int(30 / TS)):
        t = k * TS
        f = (2.0 * math.sin(1.1 * t), 1.5 * math.cos(0.7 * t))
        reg.update((v[0], v[1]), f, TS)
        for c in (0, 1):
            v[c] += TS * (f[c] + beta * v[c]) / m
    assert reg.mass == pytest.approx(m, rel=1e-3)
    assert reg.theta[1] * reg.mass == pytest.approx(beta, rel=1e-2)


@pytest.mark.parametrize("dt", [0.002, 0.02, 0.05, 0.2])
def test_the_rate_tracker_stays_stable_however_far_apart_its_samples_are(dt: float) -> None:
    """Stage 6's α-β tracker on ω(t) = sin t sampled every dt: it follows within a bound that
    grows with dt, never diverges (with the gains uncapped, dt ≥ 32 ms made it unstable)."""
    from agents.estimator.omega import RateTracker

    tracker = RateTracker(5.0, 0.8)
    worst = 0.0
    t = 0.0
    while t < 20.0:
        tracker.update(t, math.sin(t))
        if t > 5.0:
            worst = max(worst, abs(tracker.at(t + dt) - math.sin(t + dt)))
        t += dt
    assert worst < 0.05 + 2 * dt


def test_the_rate_tracker_holds_after_its_samples_stop_and_restarts_after_a_gap() -> None:
    from agents.estimator.omega import EXTRAPOLATE_S, GAP_RESET_S, RateTracker

    tracker = RateTracker(5.0, 0.8)
    for k in range(2000):
        tracker.update(k * 0.002, 0.5 * k * 0.002)  # ω ramping at 0.5 rad/s²
    last = 1999 * 0.002
    held = tracker.at(last + EXTRAPOLATE_S)
    assert tracker.at(last + 100.0) == held  # no extrapolation for ever
    assert held == pytest.approx(0.5 * (last + EXTRAPOLATE_S), abs=0.01)
    tracker.update(last + GAP_RESET_S + 1.0, 3.0)
    assert tracker.at(last + GAP_RESET_S + 1.0) == 3.0 and tracker.accel == 0.0
