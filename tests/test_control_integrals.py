"""The controllers' integral terms agree across the team (agents/control/controller.py, "Integral
agreement"; docs/control.md): checked against an exact rigid-body simulation of the load."""

from __future__ import annotations

import math

import pytest

from agents.control.controller import CONTROL, AgentController, ControllerOptions
from agents.control.law import LoadEstimate
from agents.control.trajectory import parse_trajectory
from hardware.sim.load import LoadParams, LoadState, RigidLoad

TS = 0.002
CIRCLE = "circle:0.4:31.4:0.4"  # |v^d| 8 cm/s while turning at 0.4 rad/s


def _track(options: ControllerOptions, seconds: float = 40.0, window: float = 15.0) -> tuple[float, float]:
    """Four agents on the line 1-2-3-4 steer the ROSPO platform (|z_C| 18 cm) along CIRCLE with
    the law on the true state; agent i takes over 0.1 i s late, so its integrals start apart.
    Forces are held over 4 ticks and applied one tick late (the closed loop's batches).
    Returns RMS |v_C − v^d| (m/s) and |ω − ω^d| (rad/s) over the last `window` s."""
    params = LoadParams.rospo()
    traj = parse_trajectory(CIRCLE)
    d0 = traj.desired(0.0)
    load = RigidLoad(params, LoadState(v_c=d0.v, omega=d0.omega))
    n = params.n
    ctl = [AgentController(i + 1, n, traj, options) for i in range(n)]
    nbrs = [[j for j in (i - 1, i + 1) if 0 <= j < n] for i in range(n)]
    applied: list[tuple[float, float]] = [(0.0, 0.0)] * n
    pending: list[tuple[int, list[tuple[float, float]]]] = []
    sum_v = sum_w = 0.0
    count = 0
    for k in range(round(seconds / TS)):
        t = k * TS
        if pending and pending[0][0] <= k:
            applied = pending.pop(0)[1]
        load.t = t
        tr = load.truth()
        spread = sum(z[0] ** 2 + z[1] ** 2 for z in tr.z)
        shared = [(c.integrals, c.integrating) for c in ctl]  # what the last shares carried
        forces = []
        for i, c in enumerate(ctl):
            est = LoadEstimate(m=tr.m, J=tr.J, v_c=tr.v_c, omega=tr.omega, z_i=tr.z[i],
                               z_c=tr.z_c, spread=spread, n=n) if t >= 0.1 * i else None
            integrals = [shared[j][0] for j in nbrs[i] if shared[j][1]]
            cmd = c.step(t, est, t if est is not None else None, [n] * len(nbrs[i]), integrals)
            forces.append((cmd.weight * cmd.f[0], cmd.weight * cmd.f[1]))
        if k % 4 == 3:
            pending.append((k + 1, forces))
        if t >= seconds - window:
            assert all(c.mode == CONTROL for c in ctl)
            d = traj.desired(t)
            sum_v += (tr.v_c[0] - d.v[0]) ** 2 + (tr.v_c[1] - d.v[1]) ** 2
            sum_w += (tr.omega - d.omega) ** 2
            count += 1
        load.step(applied, TS)
    return math.sqrt(sum_v / count), math.sqrt(sum_w / count)


def test_integrals_agreeing_remove_the_turning_disturbance() -> None:
    """Left apart, the agents' integrals are a force pattern on arms that turn with the load: a
    disturbance at the turning rate. Pulled together, what remains is the feed-forward's hold
    (~3 µm/s here), several times less."""
    apart_v, apart_w = _track(ControllerOptions(k_agree=0.0))
    v, w = _track(ControllerOptions(k_agree=1.0))
    assert v < 6e-6 and w < 8e-6
    assert apart_v > 2.0 * v and apart_w > 2.0 * w


def test_agreement_moves_no_team_sum() -> None:
    """Two controllers with different integrals and no tracking error: the pull is antisymmetric,
    so their sum stays and their difference decays (rate 2 k_agree)."""
    traj = parse_trajectory("hold")
    opts = ControllerOptions(k_agree=1.0)
    a, b = AgentController(1, 2, traj, opts), AgentController(2, 2, traj, opts)
    est = LoadEstimate(m=2.0, J=0.5, v_c=(0.0, 0.0), omega=0.0, z_i=(0.2, 0.0), z_c=(0.0, 0.0),
                       spread=0.08, n=2)
    t = 0.0
    while a.mode != CONTROL or b.mode != CONTROL:
        a.step(t, est, t, [2])
        b.step(t, est, t, [2])
        t += TS
    a.integral_v, a.integral_omega = (0.01, -0.02), 0.03
    b.integral_v, b.integral_omega = (-0.004, 0.0), -0.01
    total = [x + y for x, y in zip(a.integrals, b.integrals)]
    apart = [x - y for x, y in zip(a.integrals, b.integrals)]
    for _ in range(round(3.0 / TS)):
        ia, ib = a.integrals, b.integrals
        a.step(t, est, t, [2], [ib])
        b.step(t, est, t, [2], [ia])
        t += TS
    for x, y, s, d in zip(a.integrals, b.integrals, total, apart):
        assert x + y == pytest.approx(s, abs=1e-12)
        assert abs(x - y) < 1.1 * abs(d) * math.exp(-2.0 * opts.k_agree * 3.0)
