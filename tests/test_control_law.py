"""The corrected control law (agents/control/law.py, docs/control.md): the team's commands have
net force m u_c and torque about the CoM J u_ω on any geometry, the thesis's printed form does
not when z_C ≠ 0, and the law closes the loop on a rigid load."""

from __future__ import annotations

import math
import random

import pytest

from agents.control.law import (
    ControlGains,
    Desired,
    LoadEstimate,
    control_force,
    cross,
    desired_accelerations,
    perp,
    ramp_towards,
    team_wrench,
)
from agents.control.trajectory import Circle
from hardware.sim.load import LoadParams, LoadState, RigidLoad, Vec2


def random_case(rng: random.Random) -> tuple[float, float, list[Vec2], Vec2, Vec2, float, Desired]:
    """(m, J, z_i, z_C, v_C, ω, desired) for a random geometry with z_C ≠ 0."""
    n = rng.randint(2, 9)
    pts = [(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)) for _ in range(n)]
    gx = sum(p[0] for p in pts) / n
    gy = sum(p[1] for p in pts) / n
    z = [(p[0] - gx, p[1] - gy) for p in pts]
    zc_len = rng.uniform(0.01, 0.4)
    a = rng.uniform(-math.pi, math.pi)
    z_c = (zc_len * math.cos(a), zc_len * math.sin(a))
    m = rng.uniform(0.5, 20.0)
    J = m * rng.uniform(0.1, 0.6) ** 2
    v_c = (rng.gauss(0.0, 0.3), rng.gauss(0.0, 0.3))
    omega = rng.gauss(0.0, 1.0)
    desired = Desired(v=(rng.gauss(0.0, 0.3), rng.gauss(0.0, 0.3)),
                      a=(rng.gauss(0.0, 0.2), rng.gauss(0.0, 0.2)),
                      omega=rng.gauss(0.0, 1.0), omega_dot=rng.gauss(0.0, 0.5))
    return m, J, z, z_c, v_c, omega, desired


def estimates(m: float, J: float, z: list[Vec2], z_c: Vec2, v_c: Vec2, omega: float) -> list[LoadEstimate]:
    spread = sum(zi[0] ** 2 + zi[1] ** 2 for zi in z)
    return [LoadEstimate(m=m, J=J, v_c=v_c, omega=omega, z_i=zi, z_c=z_c, spread=spread, n=len(z))
            for zi in z]


def printed_force(est: LoadEstimate, desired: Desired, gains: ControlGains, spread_com: float) -> Vec2:
    """The thesis's eq. 2.3 as printed: (p_ci − p_C)⊥ and Σ‖p_ci − p_C‖² in place of z_i⊥, Σ‖z_j‖²
    (α chosen so that the torque is right)."""
    u_c, u_w = desired_accelerations(est, desired, gains)
    r = (est.z_i[0] + est.z_c[0], est.z_i[1] + est.z_c[1])
    alpha = (est.J * u_w - est.m * cross(est.z_c, u_c)) / spread_com
    rp = perp(r)
    return (est.m / est.n * u_c[0] + alpha * rp[0], est.m / est.n * u_c[1] + alpha * rp[1])


def test_net_force_and_torque_about_the_com_on_random_geometries() -> None:
    rng = random.Random(2016)
    gains = ControlGains(k_v=1.7, k_omega=2.3)
    for _ in range(300):
        m, J, z, z_c, v_c, omega, desired = random_case(rng)
        ests = estimates(m, J, z, z_c, v_c, omega)
        forces = [control_force(e, desired, gains) for e in ests]
        r = [(zi[0] + z_c[0], zi[1] + z_c[1]) for zi in z]  # p_ci − p_C
        (fx, fy), tau = team_wrench(forces, r)
        u_c, u_w = desired_accelerations(ests[0], desired, gains)
        scale = m * (1.0 + abs(u_c[0]) + abs(u_c[1])) + J * (1.0 + abs(u_w))
        assert fx == pytest.approx(m * u_c[0], abs=1e-12 * scale)
        assert fy == pytest.approx(m * u_c[1], abs=1e-12 * scale)
        assert tau == pytest.approx(J * u_w, abs=1e-12 * scale)


def test_the_printed_form_misses_the_net_force_by_n_alpha_zc_perp() -> None:
    rng = random.Random(14)
    gains = ControlGains()
    for _ in range(200):
        m, J, z, z_c, v_c, omega, desired = random_case(rng)
        ests = estimates(m, J, z, z_c, v_c, omega)
        r = [(zi[0] + z_c[0], zi[1] + z_c[1]) for zi in z]
        spread_com = sum(ri[0] ** 2 + ri[1] ** 2 for ri in r)
        forces = [printed_force(e, desired, gains, spread_com) for e in ests]
        (fx, fy), tau = team_wrench(forces, r)
        u_c, u_w = desired_accelerations(ests[0], desired, gains)
        alpha = (J * u_w - m * cross(z_c, u_c)) / spread_com
        n = len(z)
        # Its torque is right, its net force is m u_c + n α z_C⊥ ...
        assert tau == pytest.approx(J * u_w, rel=1e-9, abs=1e-9)
        zp = perp(z_c)
        assert fx == pytest.approx(m * u_c[0] + n * alpha * zp[0], rel=1e-9, abs=1e-9)
        assert fy == pytest.approx(m * u_c[1] + n * alpha * zp[1], rel=1e-9, abs=1e-9)
        # ... which is not m u_c whenever α ≠ 0 (z_C ≠ 0 here).
        if abs(alpha) > 1e-3:
            assert math.hypot(fx - m * u_c[0], fy - m * u_c[1]) > 1e-4


def test_with_the_com_at_the_centroid_both_forms_agree() -> None:
    rng = random.Random(5)
    m, J, z, _, v_c, omega, desired = random_case(rng)
    ests = estimates(m, J, z, (0.0, 0.0), v_c, omega)
    spread = ests[0].spread
    for e in ests:
        assert control_force(e, desired) == pytest.approx(printed_force(e, desired, ControlGains(), spread))


@pytest.mark.parametrize("field, value", [
    ("m", 0.0), ("m", -1.0), ("m", math.nan), ("m", math.inf),
    ("J", 0.0), ("J", math.nan), ("spread", 0.0), ("spread", -0.1), ("spread", math.inf),
    ("n", 0), ("v_c", (math.nan, 0.0)), ("z_i", (0.0, math.inf)), ("omega", math.nan)])
def test_an_unusable_estimate_gives_no_force(field: str, value: object) -> None:
    good = dict(m=5.0, J=0.6, v_c=(0.01, 0.0), omega=0.2, z_i=(0.3, 0.1), z_c=(0.05, -0.1),
                spread=0.5, n=4)
    desired = Desired(v=(0.05, 0.0), a=(0.0, 0.01), omega=0.3, omega_dot=0.0)
    assert control_force(LoadEstimate(**good), desired) != (0.0, 0.0)  # type: ignore[arg-type]
    bad = {**good, field: value}
    assert control_force(LoadEstimate(**bad), desired) == (0.0, 0.0)  # type: ignore[arg-type]


def test_gains_must_be_non_negative() -> None:
    with pytest.raises(ValueError, match="k_v"):
        ControlGains(k_v=-1.0)
    with pytest.raises(ValueError, match="k_omega"):
        ControlGains(k_omega=math.nan)


def test_team_wrench_checks_lengths() -> None:
    with pytest.raises(ValueError):
        team_wrench([(1.0, 0.0)], [])
    assert team_wrench([(1.0, 0.0), (0.0, 2.0)], [(0.0, 1.0), (1.0, 0.0)]) == ((1.0, 2.0), 1.0)


def test_ramp_towards_limits_the_step() -> None:
    assert ramp_towards((0.0, 0.0), (3.0, 4.0), 1.0) == pytest.approx((0.6, 0.8))
    assert ramp_towards((0.0, 0.0), (0.3, 0.4), 1.0) == (0.3, 0.4)
    assert ramp_towards((1.0, 1.0), (2.0, 1.0), math.inf) == (2.0, 1.0)
    assert ramp_towards((1.0, 1.0), (5.0, 1.0), 0.0) == (1.0, 1.0)
    assert ramp_towards((3.0, 0.0), (math.nan, 0.0), 1.0) == (2.0, 0.0)  # towards zero
    assert ramp_towards((math.nan, 0.0), (1.0, 2.0), 0.1) == (1.0, 2.0)
    with pytest.raises(ValueError):
        ramp_towards((0.0, 0.0), (1.0, 0.0), -0.1)
    # Stepping repeatedly reaches the target in ceil(distance / step) steps, never overshooting.
    f: Vec2 = (0.0, 0.0)
    for k in range(1, 6):
        f = ramp_towards(f, (0.0, -4.5), 1.0)
        assert math.hypot(*f) == pytest.approx(min(k, 4.5))


@pytest.mark.parametrize("seed, n", [(1, 4), (7, 5), (11, 8)])
def test_closed_loop_tracks_a_circle_while_turning(seed: int, n: int) -> None:
    """The law with the true values on an exact rigid body: v_C and ω converge to the desired
    circle (|v^d| = 8 cm/s) and spin (0.4 rad/s), from rest, with the start faded in."""
    worst_v, worst_w = track_circle(LoadParams.rospo() if n == 4 else LoadParams.random(seed, n))
    assert worst_v < 1e-4  # m/s (ZOH of a 4 ms tick only)
    assert worst_w < 1e-4  # rad/s


def test_the_printed_form_does_not_track() -> None:
    """The same run with the thesis's printed law on ROSPO (|z_C| ≈ 18 cm): v_C misses by
    ~1.7 mm/s (the corrected law: ~3 µm/s). The extra force n α z_C⊥ turns with the load, so the
    velocity feedback only damps it."""
    worst_v, _ = track_circle(LoadParams.rospo(), printed=True)
    assert worst_v > 1e-3  # m/s


def track_circle(params: LoadParams, printed: bool = False) -> tuple[float, float]:
    """Worst |v_C − v^d| (m/s) and |ω − ω^d| (rad/s) over 20-30 s of a closed-loop run."""
    load = RigidLoad(params, LoadState(p_c=(0.2, -0.1), theta=0.7))
    radius, period = 0.4, 2.0 * math.pi * 0.4 / 0.08
    traj = Circle(radius=radius, period=period, rate=0.4)  # from rest: the law catches up
    gains = ControlGains()
    dt = 0.004
    worst_v = worst_w = 0.0
    for k in range(int(30.0 / dt)):
        t = k * dt
        truth = load.truth()
        spread = sum(z[0] ** 2 + z[1] ** 2 for z in truth.z)
        spread_com = sum((z[0] + truth.z_c[0]) ** 2 + (z[1] + truth.z_c[1]) ** 2 for z in truth.z)
        desired = traj.desired(t)
        ests = [LoadEstimate(m=truth.m, J=truth.J, v_c=truth.v_c, omega=truth.omega, z_i=z,
                             z_c=truth.z_c, spread=spread, n=params.n) for z in truth.z]
        if printed:
            forces = [printed_force(e, desired, gains, spread_com) for e in ests]
        else:
            forces = [control_force(e, desired, gains) for e in ests]
        if t >= 20.0:
            worst_v = max(worst_v, math.hypot(truth.v_c[0] - desired.v[0], truth.v_c[1] - desired.v[1]))
            worst_w = max(worst_w, abs(truth.omega - desired.omega))
        load.step(forces, dt)
    assert math.hypot(*traj.desired(25.0).v) == pytest.approx(0.08)
    return worst_v, worst_w
