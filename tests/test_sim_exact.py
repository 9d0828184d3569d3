"""The simulated rig's hot paths against the textbook forms they replaced, bit for bit.

RigidLoad.step is RK4 written out on plain floats, RigidLoad.truth computed in one pass,
forces.unlimited_inverse is turret_commands without the limit checks: all for the CPU of the
hardware process (benchmarks/rig_cpu.py). What they compute must not move by one bit: the ideal
rig and the offline load model share them, so their bit-for-bit match (test_sim_platform.py)
cannot see a change of both, but every figure measured on simulated data before would move.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Sequence
from dataclasses import fields, replace

import pytest

from hardware.forces import ThrustModel, turret_commands, unlimited_inverse
from hardware.sim.load import LoadParams, LoadState, RigidLoad, Truth, Vec2
from hardware.sim.platform import WheelFriction


def bits(x: object) -> object:
    """Floats by their bit patterns (so -0.0 != 0.0 and NaN == NaN), nested."""
    if isinstance(x, float):
        return struct.pack("<d", x)
    if isinstance(x, (tuple, list)):
        return tuple(bits(v) for v in x)
    if isinstance(x, LoadState):
        return bits((x.p_c, x.theta, x.v_c, x.omega))
    return x


def textbook_step(load: RigidLoad, forces: Sequence[Vec2], dt: float,
                  torques: Sequence[float] = ()) -> LoadState:
    """The classical RK4 step on state objects, as RigidLoad.step was first written."""
    tq = list(torques) or [0.0] * load.params.n

    def derivative(st: LoadState) -> tuple[Vec2, float, Vec2, float]:
        fx = sum(f[0] for f in forces)
        fy = sum(f[1] for f in forces)
        tau = sum(tq)
        for (ox, oy), (gx, gy) in zip(load.world_offsets(st.theta), forces):
            tau += ox * gy - oy * gx
        if load.external is not None:
            (ex, ey), et = load.external(st)
            fx, fy, tau = fx + ex, fy + ey, tau + et
        m, J = load.params.mass, load.params.inertia
        return st.v_c, st.omega, (fx / m, fy / m), tau / J

    def shifted(st: LoadState, d: tuple[Vec2, float, Vec2, float], h: float) -> LoadState:
        (dpx, dpy), dth, (dvx, dvy), dw = d
        return replace(st, p_c=(st.p_c[0] + h * dpx, st.p_c[1] + h * dpy), theta=st.theta + h * dth,
                       v_c=(st.v_c[0] + h * dvx, st.v_c[1] + h * dvy), omega=st.omega + h * dw)

    s0 = load.state
    k1 = derivative(s0)
    k2 = derivative(shifted(s0, k1, dt / 2))
    k3 = derivative(shifted(s0, k2, dt / 2))
    k4 = derivative(shifted(s0, k3, dt))

    def comb(i: int, c: int | None = None) -> float:
        vals = [k[i] if c is None else k[i][c] for k in (k1, k2, k3, k4)]
        return (vals[0] + 2 * vals[1] + 2 * vals[2] + vals[3]) / 6.0

    return LoadState(p_c=(s0.p_c[0] + dt * comb(0, 0), s0.p_c[1] + dt * comb(0, 1)),
                     theta=s0.theta + dt * comb(1),
                     v_c=(s0.v_c[0] + dt * comb(2, 0), s0.v_c[1] + dt * comb(2, 1)),
                     omega=s0.omega + dt * comb(3))


@pytest.mark.parametrize("friction, torqued", [(None, False), (WheelFriction(1.0, 0.5, 0.2243, 0.1), False),
                                               (None, True)])
def test_rk4_step_is_the_textbook_one_bit_for_bit(friction, torqued):
    rng = random.Random(3)
    load = RigidLoad(LoadParams.random(5, 5), LoadState(p_c=(0.3, -0.2), theta=2.5, v_c=(0.2, -0.1),
                                                         omega=-1.3),
                     external=friction.wrench if friction is not None else None)
    for i in range(300):
        forces = [(rng.uniform(-2, 2), rng.uniform(-2, 2)) for _ in range(5)]
        if i % 7 == 0:
            forces[1] = (0.0, -0.0)
        torques = [rng.uniform(-0.1, 0.1) for _ in range(5)] if torqued and i % 2 else ()
        # long steps too: a tick's increment is far below the state's last bit, where a change of
        # rounding in the stages' combination would go unseen
        dt = (0.002, 0.0011, 0.25, 1.0)[i % 4]
        expected = textbook_step(load, forces, dt, torques)
        t = load.t
        load.step(forces, dt, torques)
        assert bits(load.state) == bits(expected)
        assert load.t == t + dt
    st = load.state
    assert all(math.isfinite(v) for v in (*st.p_c, st.theta, *st.v_c, st.omega))


def test_truth_is_the_textbook_one_bit_for_bit():
    rng = random.Random(5)
    for params in (LoadParams.rospo(), LoadParams.random(3, 5), LoadParams.random(4, 8)):
        load = RigidLoad(params, LoadState(p_c=(rng.uniform(-1, 1), rng.uniform(-1, 1)),
                                           theta=rng.uniform(-7, 7), v_c=(0.1, -0.03),
                                           omega=rng.uniform(-2, 2)), t=rng.uniform(0, 60))
        pts = load.contact_positions()
        n = len(pts)
        g = (sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n)
        pc = load.state.p_c
        expected = Truth(t=load.t, p_c=pc, theta=load.state.theta, v_c=load.state.v_c,
                         omega=load.state.omega, contacts=tuple(pts),
                         contact_velocities=tuple(load.contact_velocities()),
                         z=tuple((p[0] - g[0], p[1] - g[1]) for p in pts),
                         z_c=(g[0] - pc[0], g[1] - pc[1]), m=params.mass, J=params.inertia)
        names = [f.name for f in fields(Truth)]
        got = load.truth()
        assert bits([getattr(got, k) for k in names]) == bits([getattr(expected, k) for k in names])


def test_unlimited_inverse_is_turret_commands_without_limits_bit_for_bit():
    rng = random.Random(8)
    k_w = 6.5e-4
    model = ThrustModel.unlimited(k_w)
    for _ in range(500):
        forces = [(rng.uniform(-3, 3), rng.uniform(-3, 3)) for _ in range(4)]
        forces[rng.randrange(4)] = rng.choice([(0.0, 0.0), (-0.0, 0.0), (-1.5, -0.0), (0.0, 2.0)])
        servo_now = [rng.uniform(-math.pi, math.pi) for _ in range(4)]
        yaw = rng.choice([0.0, -0.0, math.pi, rng.uniform(-20.0, 20.0)])  # exact ones reach atan2's ±π
        rotors, servos = unlimited_inverse(forces, yaw, k_w, servo_now)
        commands = turret_commands(forces, yaw, model, servo_now)
        assert bits(rotors) == bits([c.rotor_hz for c in commands])
        assert bits(servos) == bits([c.servo_rad for c in commands])
    with pytest.raises(ValueError):
        unlimited_inverse([(1.0, 0.0)], 0.0, k_w, [0.0, 0.0])
