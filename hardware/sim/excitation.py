"""An excitation that gives the estimator what it needs (docs/algorithm.md, trajectory requirements).

The load is made to follow a desired motion chosen in kinematic terms, so the same profile suits
any mass, inertia and geometry:

* ω spins up smoothly to `omega0`, then varies by ±`omega_amp` with period `omega_period` but never
  changes sign (stage 3 learns d_ij while sign(ω) is constant; stage 9 needs ω ≠ 0 and ω̇ ≠ 0 to see J);
* the CoM velocity follows a Lissajous curve of amplitude `v_amp` (a varying net force for stages 9
  and 11, bounded excursions of the load).

Forces come from inverse dynamics with feedback on the true state (the thesis's control idea, eqs.
2.3-2.5): `F = m (v̇_d + k_v (v_d - v_C))`, `τ = J (ω̇_d + k_ω (ω_d - ω))`, shared by the contacts as
`f_i = F/n + (τ - (Q z_C)ᵀ F) / Σ‖z_j‖² · Q z_i` — the minimum-norm split with those totals, whose
moment about the centroid is η = τ - (Q z_C)ᵀ F ≠ 0. (The thesis's eq. 2.3 uses p_i - p_C instead
of z_i, which adds n·c·Q z_C to the net force.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hardware.sim.load import RigidLoad, Truth, Vec2


def smoothstep(x: float) -> tuple[float, float]:
    """s(x) = 3x² - 2x³ on [0, 1] and its derivative."""
    if x <= 0.0:
        return 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0
    return x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x)


@dataclass(frozen=True)
class ExcitationProfile:
    """Desired motion. omega0 rad/s (its sign sets the sense of rotation), omega_amp rad/s,
    periods s, v_amp m/s; k_v, k_omega feedback gains (1/s)."""

    omega0: float = 1.0
    omega_amp: float = 0.4
    omega_period: float = 7.0
    spinup_s: float = 3.0
    v_amp: float = 0.15
    v_period_x: float = 5.0
    v_period_y: float = 3.7
    k_v: float = 2.0
    k_omega: float = 2.0

    def desired(self, t: float) -> tuple[Vec2, Vec2, float, float]:
        """(v_d, v̇_d, ω_d, ω̇_d) at time t."""
        v_d, a_d = self.velocity(t)
        w_d, dw_d = self.rate(t)
        return v_d, a_d, w_d, dw_d

    def velocity(self, t: float) -> tuple[Vec2, Vec2]:
        """(v_d, v̇_d) at time t: the Lissajous curve, faded in over the spin-up."""
        env, denv = smoothstep(t / self.spinup_s)
        denv /= self.spinup_s
        wx = 2.0 * math.pi / self.v_period_x
        wy = 2.0 * math.pi / self.v_period_y
        sx, cx = math.sin(wx * t), math.cos(wx * t)
        sy, cy = math.sin(wy * t + 1.0), math.cos(wy * t + 1.0)
        v_d = (self.v_amp * env * sx, self.v_amp * env * sy)
        a_d = (self.v_amp * (denv * sx + env * wx * cx), self.v_amp * (denv * sy + env * wy * cy))
        return v_d, a_d

    def rate(self, t: float) -> tuple[float, float]:
        """(ω_d, ω̇_d) at time t: spin-up to omega0, then the oscillation of sign-constant ω."""
        env, denv = smoothstep(t / self.spinup_s)
        denv /= self.spinup_s
        ww = 2.0 * math.pi / self.omega_period
        tv = t - self.spinup_s
        osc_env, dosc_env = smoothstep(tv / self.spinup_s)
        dosc_env /= self.spinup_s
        so, co = math.sin(ww * tv), math.cos(ww * tv)
        sign = math.copysign(1.0, self.omega0)
        w_d = self.omega0 * env + self.omega_amp * sign * osc_env * so
        dw_d = self.omega0 * denv + self.omega_amp * sign * (dosc_env * so + osc_env * ww * co)
        return w_d, dw_d


def allocate_forces(load: RigidLoad, F: Vec2, tau: float, truth: Truth | None = None) -> list[Vec2]:
    """Contact forces (N, world) with net force F (N) and net moment tau (N·m) about the CoM;
    `truth`: the load's truth now, when the caller has it already (the rig makes one per tick)."""
    if truth is None:
        truth = load.truth()
    zc, zs = truth.z_c, truth.z
    s = sum([z[0] * z[0] + z[1] * z[1] for z in zs])
    c = (tau - (-zc[1] * F[0] + zc[0] * F[1])) / s
    n = len(zs)
    fx, fy = F[0] / n, F[1] / n
    return [(fx - c * z[1], fy + c * z[0]) for z in zs]


class Excitation:
    """Feedback-linearising excitation of a `RigidLoad` with the true parameters."""

    def __init__(self, profile: ExcitationProfile) -> None:
        self.profile = profile

    def forces(self, load: RigidLoad, t: float, truth: Truth | None = None) -> list[Vec2]:
        """The contact forces (N, world) at time t; `truth` as for :func:`allocate_forces`."""
        p = self.profile
        v_d, a_d, w_d, dw_d = p.desired(t)
        st = load.state
        m, J = load.params.mass, load.params.inertia
        F = (m * (a_d[0] + p.k_v * (v_d[0] - st.v_c[0])),
             m * (a_d[1] + p.k_v * (v_d[1] - st.v_c[1])))
        tau = J * (dw_d + p.k_omega * (w_d - st.omega))
        return allocate_forces(load, F, tau, truth)
