"""One agent's force from its own estimates: the corrected control law of Petitti et al. (ICRA 2016),
the thesis's eqs. 2.3-2.4 (docs/control.md).

World frame, SI units. With z_i = p_ci − p_G (contact minus centroid, m), z_C = p_G − p_C
(centroid minus centre of mass, m), a⊥ = (−a_y, a_x) (a turned by +90°) and S = Σ_j ‖z_j‖² (m²):

    u_c = v̇_c^d + k_v (v_c^d − v̂_c)                        (m/s², desired CoM acceleration)
    u_ω = ω̇^d + k_ω (ω^d − ω̂)                              (rad/s², desired angular acceleration)
    α   = (J u_ω − m (z_C⊥)ᵀ u_c) / S                        (N/m)
    f_i = (m/n) u_c + α z_i⊥                                 (N)

Because Σ_i z_i = 0 the team's net force is Σ f_i = m u_c, and its torque about the CoM,
Σ (z_i + z_C)⊥ᵀ f_i = α S + m (z_C⊥)ᵀ u_c, is J u_ω: the load follows v̇_C = u_c, ω̇ = u_ω.
(The thesis prints (p_ci − p_C)⊥ and Σ‖p_ci − p_C‖² instead; its net force is then
m u_c + n α z_C⊥, wrong unless z_C = 0.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vec2 = tuple[float, float]

ZERO: Vec2 = (0.0, 0.0)


@dataclass(frozen=True)
class ControlGains:
    """Feedback gains of the law: k_v on the CoM velocity error, k_omega on the rate error (1/s;
    the error decays as exp(−k t)). Defaults 3 and 4 1/s: fast enough, with the controller's
    integral terms, to hold a friction-loaded platform within 2 cm/s and 20 mrad/s of a circle
    through 30 ms of network delay (README, "Closed loop"), slow against the rotors' 50 ms."""

    k_v: float = 3.0
    k_omega: float = 4.0

    def __post_init__(self) -> None:
        for name in ("k_v", "k_omega"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"control gain {name} must be a non-negative number, got {value!r} (1/s)")


@dataclass(frozen=True)
class Desired:
    """The desired motion at one instant: v = v_c^d (m/s), a = v̇_c^d (m/s²), omega = ω^d (rad/s),
    omega_dot = ω̇^d (rad/s²)."""

    v: Vec2
    a: Vec2
    omega: float
    omega_dot: float


@dataclass(frozen=True)
class LoadEstimate:
    """What agent i knows of the load (its own estimates): mass m (kg), inertia about the CoM J
    (kg·m²), CoM velocity v_c (m/s), rate omega (rad/s), its contact's offset from the centroid
    z_i = p_ci − p_G (m), the centroid's offset from the CoM z_c = p_G − p_C (m), the team's
    spread = Σ_j ‖z_j‖² (m²), the number of agents n and the friction estimates."""

    m: float
    J: float
    v_c: Vec2
    omega: float
    z_i: Vec2
    z_c: Vec2
    spread: float
    n: int
    friction: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """Wheel friction (docs/friction.md): viscous β N·s/m, Coulomb K_c N, rotational viscous b
    N·m·s/rad, rotational Coulomb K_ω N·m — the controller's feed-forward; 0 when unknown."""


def perp(v: Vec2) -> Vec2:
    """v⊥ = Q v = (−v_y, v_x), v turned by +90°."""
    return (-v[1], v[0])


def cross(a: Vec2, b: Vec2) -> float:
    """(a⊥)ᵀ b = a_x b_y − a_y b_x (the planar moment of b applied at a)."""
    return a[0] * b[1] - a[1] * b[0]


def desired_accelerations(est: LoadEstimate, desired: Desired,
                          gains: ControlGains = ControlGains()) -> tuple[Vec2, float]:
    """(u_c, u_ω): u_c = v̇_c^d + k_v (v_c^d − v̂_c) (m/s²), u_ω = ω̇^d + k_ω (ω^d − ω̂) (rad/s²)."""
    u_c = (desired.a[0] + gains.k_v * (desired.v[0] - est.v_c[0]),
           desired.a[1] + gains.k_v * (desired.v[1] - est.v_c[1]))
    u_w = desired.omega_dot + gains.k_omega * (desired.omega - est.omega)
    return u_c, u_w


def _positive(x: float) -> bool:
    return math.isfinite(x) and x > 0.0


def control_force(est: LoadEstimate, desired: Desired, gains: ControlGains = ControlGains()) -> Vec2:
    """Agent i's world force f_i = (m/n) u_c + α z_i⊥ (N), α = (J u_ω − m (z_C⊥)ᵀ u_c) / S
    (module docstring; u_c, u_ω from :func:`desired_accelerations`).

    Returns (0, 0) — no push rather than a wild one — when the estimate cannot give a force: m, J
    or spread (S) not a finite positive number, n < 1, or any other input (velocities, offsets,
    desired values) not finite, so that the force would not be."""
    m, J, S, n = est.m, est.J, est.spread, est.n
    if not (_positive(m) and _positive(J) and _positive(S) and n >= 1):
        return ZERO
    u_c, u_w = desired_accelerations(est, desired, gains)
    alpha = (J * u_w - m * cross(est.z_c, u_c)) / S
    zp = perp(est.z_i)
    share = m / n
    f = (share * u_c[0] + alpha * zp[0], share * u_c[1] + alpha * zp[1])
    if not (math.isfinite(f[0]) and math.isfinite(f[1])):
        return ZERO
    return f


def team_wrench(forces: Sequence[Vec2], contacts_from_com: Sequence[Vec2]) -> tuple[Vec2, float]:
    """The team's net force Σ f_i (N) and torque about the CoM Σ r_i⊥ᵀ f_i (N·m), with
    r_i = p_ci − p_C (m, world frame) — for checking what the law asked for."""
    if len(forces) != len(contacts_from_com):
        raise ValueError(f"{len(forces)} forces but {len(contacts_from_com)} contact offsets")
    fx = fy = tau = 0.0
    for f, r in zip(forces, contacts_from_com):
        fx += f[0]
        fy += f[1]
        tau += cross(r, f)
    return (fx, fy), tau


def ramp_towards(current: Vec2, target: Vec2, max_step: float) -> Vec2:
    """A rate limiter: ``current`` moved toward ``target`` by at most ``max_step`` (N, Euclidean
    length of the change); ``target`` itself when it is that close. Called once per tick with
    max_step = rate (N/s) × tick (s), it bounds the force's rate of change — the smooth switch from
    the learning phase's excitation to the control law.

    A non-finite target is taken as (0, 0), and a non-finite current jumps to the target, so
    the command never becomes NaN. ``max_step`` must be ≥ 0 (inf: no limit)."""
    if not max_step >= 0.0:
        raise ValueError(f"max_step must be a non-negative number, got {max_step!r} (N)")
    if not (math.isfinite(target[0]) and math.isfinite(target[1])):
        target = ZERO
    if not (math.isfinite(current[0]) and math.isfinite(current[1])):
        return target
    dx, dy = target[0] - current[0], target[1] - current[1]
    dist = math.hypot(dx, dy)
    if dist <= max_step:
        return target
    k = max_step / dist
    return (current[0] + k * dx, current[1] + k * dy)
