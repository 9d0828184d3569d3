"""The rigid-load model and the excitation: exact kinematics, dynamics, and the excitation's promises."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from hardware.sim.excitation import Excitation, ExcitationProfile, allocate_forces
from hardware.sim.load import LoadParams, LoadState, RigidLoad

TS = 0.002


def test_contact_velocities_are_the_derivative_of_contact_positions() -> None:
    load = RigidLoad(LoadParams.rospo(), LoadState(v_c=(0.2, -0.1), omega=0.9))
    p0 = load.contact_positions()
    v = load.contact_velocities()
    h = 1e-6
    load.step([(0.0, 0.0)] * 4, h)
    p1 = load.contact_positions()
    for a, b, vi in zip(p0, p1, v):
        assert ((b[0] - a[0]) / h, (b[1] - a[1]) / h) == pytest.approx(vi, abs=1e-5)


def test_free_body_keeps_momentum_and_constant_force_is_exact() -> None:
    params = LoadParams.rospo()
    load = RigidLoad(params, LoadState(v_c=(0.1, 0.0), omega=1.2))
    for _ in range(1000):
        load.step([(0.0, 0.0)] * 4, TS)
    assert load.state.v_c == pytest.approx((0.1, 0.0), abs=1e-12)
    assert load.state.omega == pytest.approx(1.2, abs=1e-12)
    assert load.state.theta == pytest.approx(1.2 * 2.0, abs=1e-9)
    # A pure force through the CoM: m v̇ = F, no rotation.
    load = RigidLoad(params)
    F = (1.0, -0.5)
    forces = allocate_forces(load, F, 0.0)
    assert sum(f[0] for f in forces) == pytest.approx(F[0])
    load.step(forces, TS)
    assert load.state.v_c == pytest.approx((F[0] * TS / params.mass, F[1] * TS / params.mass))
    assert abs(load.state.omega) < 1e-12


def test_allocation_gives_the_requested_wrench_and_moment_about_the_centroid() -> None:
    load = RigidLoad(LoadParams.random(3, 6), LoadState(theta=0.4))
    F, tau = (0.7, -1.1), 0.35
    forces = allocate_forces(load, F, tau)
    truth = load.truth()
    offsets = load.world_offsets()
    assert (sum(f[0] for f in forces), sum(f[1] for f in forces)) == pytest.approx(F)
    assert sum(o[0] * f[1] - o[1] * f[0] for o, f in zip(offsets, forces)) == pytest.approx(tau)
    eta = sum(z[0] * f[1] - z[1] * f[0] for z, f in zip(truth.z, forces))
    zc = truth.z_c
    assert eta == pytest.approx(tau - (zc[0] * F[1] - zc[1] * F[0]))  # η = τ - (Q z_C)ᵀ F


def test_truth_geometry() -> None:
    params = LoadParams.rospo()
    truth = RigidLoad(params).truth()
    assert math.hypot(*truth.z_c) == pytest.approx(0.18, abs=0.01)  # the thesis's |z_C| ≈ 18 cm
    assert sum(z[0] for z in truth.z) == pytest.approx(0.0, abs=1e-12)
    for z, r in zip(truth.z, params.contacts):
        assert (z[0] + truth.z_c[0], z[1] + truth.z_c[1]) == pytest.approx(r)  # r_i = z_i + z_C


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_excitation_keeps_the_sign_of_omega_and_the_load_nearby(seed: int) -> None:
    params = LoadParams.random(seed, 5)
    load = RigidLoad(params)
    exc = Excitation(ExcitationProfile())
    omegas, spans = [], []
    for k in range(int(30 / TS)):
        t = k * TS
        load.step(exc.forces(load, t), TS)
        load.t = (k + 1) * TS
        if t > 3.5:
            omegas.append(load.state.omega)
        spans.append(math.hypot(*load.state.p_c))
    assert min(omegas) > 0.3  # one sense of rotation, well away from 0
    assert max(spans) < 0.5  # a bounded Lissajous, not a drift


def test_random_loads_are_reasonable() -> None:
    for seed in range(20):
        p = LoadParams.random(seed, 3 + seed % 6)
        assert 1.0 <= p.mass <= 10.0
        assert math.hypot(*p.centroid_offset) <= 0.2 + 1e-12


@pytest.mark.parametrize("dt", [0.004, -0.003])
def test_truth_advanced_is_the_free_motion(dt: float) -> None:
    """With no force the load translates at v_C and turns at ω about its CoM: a truth carried
    by dt (either way) is the truth the load reaches after dt."""
    load = RigidLoad(LoadParams.rospo(),
                     LoadState(p_c=(0.2, -0.1), theta=0.7, v_c=(0.3, -0.2), omega=2.1))
    zero = [(0.0, 0.0)] * load.params.n
    for _ in range(10):
        load.step(zero, 0.002)
    now = load.truth()
    later = RigidLoad(load.params, replace(load.state), t=load.t)
    later.step(zero, dt)
    expected, got = later.truth(), now.advanced(dt)
    assert got.t == pytest.approx(expected.t)
    assert got.theta == pytest.approx(expected.theta, abs=1e-9)
    for a, b in [(got.p_c, expected.p_c), (got.v_c, expected.v_c), (got.z_c, expected.z_c),
                 *zip(got.contacts, expected.contacts), *zip(got.z, expected.z),
                 *zip(got.contact_velocities, expected.contact_velocities)]:
        assert a == pytest.approx(b, abs=1e-9)
    assert now.advanced(0.0) == now
