"""The ROSPO rig's one-way excitation: ω_d never decreases, the allocation meets the wanted net
force and moment with every turret inside its ±90° servo range, and never asks for a brake."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hardware.rospo.config import load_rig_config
from hardware.rospo.excitation import (
    PushingExcitation,
    allocate_pushing_forces,
    pushing_sense,
    sideways,
)

CONFIG = load_rig_config(Path(__file__).resolve().parents[1] / "deploy" / "rig" / "emulated.toml")


def rospo_geometry(theta: float, com=(0.0, 0.0)):
    """World arms (from the CoM) and neutral directions of the emulated ROSPO at yaw theta."""
    c, s = math.cos(theta), math.sin(theta)
    arms, neutral = [], []
    for (x, y), zero in zip(CONFIG.platform.turret_offsets_m, CONFIG.servo.zero_offsets_rad,
                            strict=True):
        bx, by = x - com[0], y - com[1]
        arms.append((c * bx - s * by, s * bx + c * by))
        neutral.append((math.cos(theta + zero), math.sin(theta + zero)))
    return arms, neutral


def net(forces, arms):
    F = (sum(f[0] for f in forces), sum(f[1] for f in forces))
    tau = sum(r[0] * f[1] - r[1] * f[0] for r, f in zip(arms, forces, strict=True))
    return F, tau


def tangential(forces, neutral, sense):
    return [sense * (f[0] * u[0] + f[1] * u[1]) for f, u in zip(forces, neutral, strict=True)]


def test_rospo_turrets_at_neutral_turn_the_platform_one_way():
    arms, neutral = rospo_geometry(0.0)
    sense = pushing_sense(arms, neutral)
    moments = [r[0] * u[1] - r[1] * u[0] for r, u in zip(arms, neutral, strict=True)]
    assert all(math.copysign(1.0, m) == sense for m in moments)
    # the sideways directions are perpendicular to neutral and point away from the CoM
    for r, u, e in zip(arms, neutral, sideways(arms, neutral), strict=True):
        assert abs(u[0] * e[0] + u[1] * e[1]) < 1e-12
        assert r[0] * e[0] + r[1] * e[1] > 0.0


def test_rate_never_decreases_and_reaches_omega_max():
    for sign in (1.0, -1.0):
        p = PushingExcitation(omega0=sign * 1.0)
        ts = np.arange(0.0, 70.0, 0.01)
        w, dw = np.array([p.rate(t) for t in ts]).T
        assert np.all(sign * np.diff(w) >= -1e-12)
        assert np.all(sign * dw >= -1e-12)
        assert sign * w[-1] == pytest.approx(p.omega_max)
        assert sign * w[np.searchsorted(ts, p.spinup_s)] == pytest.approx(1.0, abs=1e-3)
        # ω̇_d is the derivative of ω_d (the moment command feeds it forward)
        assert np.allclose(np.gradient(w, ts)[1:-1], dw[1:-1], atol=2e-3)
    assert PushingExcitation().pulses == 4


def test_pushes_fade_in_after_the_spin_up_and_stay_positive():
    p = PushingExcitation()
    assert p.push(0.0, 4) == [0.0] * 4
    pushes = np.array([p.push(t, 4) for t in np.arange(p.spinup_s + p.push_fade_s, 60.0, 0.1)])
    assert pushes.min() >= p.push_n - p.push_swing_n - 1e-12
    assert pushes.max() <= p.push_n + p.push_swing_n + 1e-12


@pytest.mark.parametrize("theta", [0.0, 1.1, -2.5])
@pytest.mark.parametrize("com", [(0.0, 0.0), (0.05, -0.08)])
def test_allocation_meets_force_and_spinning_moment_without_braking(theta, com):
    met = 0
    arms, neutral = rospo_geometry(theta, com)
    sense = pushing_sense(arms, neutral)
    rng = np.random.default_rng(7)
    for _ in range(50):
        F = tuple(rng.uniform(-1.0, 1.0, 2))
        tau = sense * rng.uniform(0.0, 1.5)
        preferred = list(rng.uniform(0.3, 0.9, 4))
        forces = allocate_pushing_forces(F, tau, arms, neutral, preferred)
        got_F, got_tau = net(forces, arms)
        assert got_F == pytest.approx(F, abs=1e-6)
        pushes = tangential(forces, neutral, sense)
        # inside the servo range: the push along neutral is never negative
        assert min(pushes) >= -1e-9
        if max(pushes) > 1e-9:
            assert got_tau == pytest.approx(tau, abs=1e-6)
            met += 1
        else:  # the sideways forces alone already turn it faster than asked: no brake exists
            assert sense * got_tau >= sense * tau - 1e-9
    assert met >= 40


def test_a_braking_moment_gets_no_tangential_push_but_the_force_is_met():
    arms, neutral = rospo_geometry(0.4)
    sense = pushing_sense(arms, neutral)
    F = (0.3, -0.2)
    forces = allocate_pushing_forces(F, -sense * 2.0, arms, neutral, [0.5] * 4)
    assert net(forces, arms)[0] == pytest.approx(F, abs=1e-6)
    assert tangential(forces, neutral, sense) == pytest.approx([0.0] * 4, abs=1e-9)


def test_with_no_correction_needed_the_preferred_pushes_are_kept():
    arms, neutral = rospo_geometry(0.0)
    preferred = [0.4, 0.6, 0.5, 0.7]
    e = sideways(arms, neutral)
    wanted = [(a * d[0], a * d[1]) for a, d in zip(preferred, e, strict=True)]
    F, tau = net(wanted, arms)
    forces = allocate_pushing_forces(F, tau, arms, neutral, preferred)
    assert np.allclose(forces, wanted, atol=1e-9)
