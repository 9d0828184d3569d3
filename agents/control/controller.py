"""One agent's controller: learning, then control, decided by the agent alone (docs/control.md).

Sans-I/O: each tick the runtime hands in the rig time, the agent's estimates (or, for the oracle,
the true values) and its neighbours' control-readiness hop counts; the controller returns the
force command and the share of it in what the turret applies.

Phases:

* ``learning`` — the estimates are not complete (or the team's are not): the command's weight is
  0, the rig's own excitation drives the turret (it keeps the load moving the way the estimator
  needs, `hardware.sim.excitation`).
* ``blend`` — the agent and, by the hop count below, every agent are complete: the weight ramps
  from 0 to 1 over `blend_s`, so the applied force (1 − w) f_exc + w f_ctl moves from the
  excitation to the control law without a step.
* ``control`` — weight 1: the control law of `agents.control.law` on the agent's own estimates.

Readiness travels like the estimator's (`Share.ready`): c_i = 0 until agent i's estimates are
complete, then 1 + min_j c_j over its neighbours (capped at n). c_i = n means every agent within
n − 1 hops, the whole team, is complete; the switch is latched once made.

Safety: a missing or stale estimate (older than `stale_s`, or without one of m, J, v̂_C, ω̂, ẑ_i,
ẑ_C, S) makes the command 0 N at once — never the last value. Otherwise the command moves toward
the law's force by at most `max_force_rate` N/s.

Integral agreement: the law splits the team's wrench assuming every agent asks for the same u_c and
u_ω. Each agent's integral terms start at the end of its own blend (a few ticks apart) and
integrate its own v̂_C, ω̂, so left alone they differ for good: nothing in the common error sees
their differences. Those differences are a force pattern δu_i at arms z_i that turn with the load,
a disturbance at the turning rate (line4, circle at 0.4 rad/s: 16 µm/s and 16 µrad/s of the
oracle's error). Each agent therefore also pulls its integrals toward its neighbours' (sent in its
share): İ_i = e_i + k_agree Σ_j (I_j − I_i). The pull is antisymmetric, so it moves no team sum; the
differences decay with the graph's Laplacian, the mean is still set by the common error.
Off by default (k_agree = 0): on the ideal rig it brings the oracle down more than the law on the
estimates (line4: 0.016 → 0.0034 mm/s against 0.021 → 0.011), and on the ROSPO profile it made
ω's tracking worse (20.2 → 23.4 mrad/s RMS) while the turrets idled and reversed; since the
allocation keeps them clear of that it helps there (1.64 → 0.77 mrad/s, rig seed 1;
docs/control.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from agents.control.law import ControlGains, Desired, LoadEstimate, control_force, ramp_towards
from agents.control.trajectory import Trajectory
from agents.estimator.planar import Vec2

FRICTION_V_SMOOTH = 0.005
"""m/s, and rad/s below: the smooth sign's widths of the estimator's friction model."""
FRICTION_W_SMOOTH = 0.01

LEARNING = "learning"
BLEND = "blend"
CONTROL = "control"

_ZERO: Vec2 = (0.0, 0.0)


@dataclass(frozen=True)
class ControllerOptions:
    """gains: the law's k_v, k_ω (1/s); k_vi, k_omega_i: integral gains (1/s²) on the same errors,
    which reject what the law does not model — wheel friction above all — added to the desired
    accelerations, each term bounded by a_i_max (m/s²) and alpha_i_max (rad/s²) against windup;
    k_agree: the pull of each integral toward the neighbours' (1/s, per neighbour; 0, the
    default: none — module docstring, "Integral agreement", for why it is off);
    blend_s: the learning → control ramp (s); max_force_rate: the fastest a command may change
    (N/s); stale_s: an estimate older than this (s, rig time) zeros the command."""

    gains: ControlGains = field(default_factory=ControlGains)
    k_vi: float = 1.0
    k_omega_i: float = 2.0
    a_i_max: float = 0.5
    alpha_i_max: float = 2.0
    k_agree: float = 0.0
    blend_s: float = 2.0
    max_force_rate: float = 20.0
    stale_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("blend_s", "max_force_rate", "stale_s", "a_i_max", "alpha_i_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"controller option {name} must be a positive number, "
                                 f"got {value!r}")
        for name in ("k_vi", "k_omega_i", "k_agree"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"controller option {name} must be a non-negative number, "
                                 f"got {value!r}")


@dataclass(frozen=True)
class Command:
    """What agent i asks of its turret at rig time t: force f (N, world) with weight w in [0, 1]
    (the rest is the rig's excitation), its phase, and the desired motion it tracks."""

    t: float
    f: Vec2
    weight: float
    mode: str
    desired: Desired


def _clamped(x: float, limit: float) -> float:
    return limit if x > limit else -limit if x < -limit else x


Integrals = tuple[float, float, float]
"""An agent's integral states (∫e_vx dt m, ∫e_vy dt m, ∫e_ω dt rad), as its neighbours see them."""


def readiness_hops(own_complete: bool, neighbours: Iterable[int | None], n: int) -> int:
    """c_i = 0 while agent i is not complete, else min(n, 1 + min_j c_j); a neighbour not heard
    from counts 0. Unitless hop count."""
    if not own_complete:
        return 0
    low = n
    for c in neighbours:
        low = min(low, c if c is not None else 0)
    return min(n, 1 + low)


class AgentController:
    """Agent `agent`'s learning → control switch and command (n agents, trajectory on rig time)."""

    def __init__(self, agent: int, n: int, trajectory: Trajectory,
                 options: ControllerOptions | None = None) -> None:
        self.i = agent
        self.n = n
        self.trajectory = trajectory
        self.options = options or ControllerOptions()
        self.mode = LEARNING
        self.switched_at: float | None = None
        self.hops = 0
        self.f: Vec2 = _ZERO
        self.t: float | None = None
        self.stale_ticks = 0
        self._primed = False
        self.integral_v: Vec2 = _ZERO  # ∫(v_c^d − v̂_c) dt since the switch (m)
        self.integral_omega = 0.0  # ∫(ω^d − ω̂) dt (rad)
        self._neighbour_integrals: Sequence[Integrals] = ()

    @property
    def integrating(self) -> bool:
        """Whether the integral terms run (from the end of the blend on)."""
        return self.mode == CONTROL

    @property
    def integrals(self) -> Integrals:
        """(∫e_vx, ∫e_vy, ∫e_ω) (m, m, rad): what the neighbours' integrals are pulled toward."""
        return self.integral_v[0], self.integral_v[1], self.integral_omega

    def step(self, t: float, est: LoadEstimate | None, est_t: float | None,
             neighbour_hops: Iterable[int | None],
             neighbour_integrals: Sequence[Integrals] = ()) -> Command:
        """Tick at rig time t (s): `est` the law's inputs as of `est_t` (None when incomplete);
        the neighbours' newest hop counts and the integrals of those already integrating (their
        newest, however old). Returns the command."""
        self._neighbour_integrals = neighbour_integrals
        opts = self.options
        dt = t - self.t if self.t is not None else 0.0
        self.t = t
        fresh = est is not None and est_t is not None and t - est_t <= opts.stale_s
        self.hops = readiness_hops(est is not None, neighbour_hops, self.n)
        if self.switched_at is None and fresh and self.hops >= self.n:
            self.switched_at = t
        desired = self.trajectory.desired(t)
        if self.switched_at is None:
            self.mode = LEARNING
            return Command(t, _ZERO, 0.0, LEARNING, desired)
        ramp = (t - self.switched_at) / opts.blend_s
        weight = 1.0 if ramp >= 1.0 else max(ramp, 0.0)
        self.mode = CONTROL if weight >= 1.0 else BLEND
        if not fresh or est is None:
            self.stale_ticks += 1
            self.f = _ZERO
            return Command(t, _ZERO, weight, self.mode, desired)
        target = control_force(est, self._adjusted(est, desired, dt), opts.gains)
        if not self._primed and weight < 1.0:
            self.f = target  # the first command of the blend: its weight ramp is the smooth part
        else:
            self.f = ramp_towards(self.f, target, opts.max_force_rate * max(dt, 0.0))
        self._primed = True
        return Command(t, self.f, weight, self.mode, desired)

    def _adjusted(self, est: LoadEstimate, desired: Desired, dt: float) -> Desired:
        """The desired motion with the integral terms and the friction feed-forward folded into
        its accelerations: v̇^d + k_vi ∫e_v + (β v^d + K_c s(v^d))/m and ω̇^d + k_ωi ∫e_ω +
        (b ω^d + K_ω s(ω^d))/J (the law's u_c and u_ω then carry a PI on the errors and what the
        wheels take, at the desired motion; docs/friction.md's smooth sign); each integral is
        held where its term reaches its bound (no windup)."""
        o = self.options
        ex, ey = desired.v[0] - est.v_c[0], desired.v[1] - est.v_c[1]
        ew = desired.omega - est.omega
        if self.mode != CONTROL:
            dt = 0.0  # integrate from the end of the blend: its transient is not friction
        elif o.k_agree and self._neighbour_integrals:
            # the pull toward the neighbours' integrals (module docstring), explicit Euler; its
            # rate k_agree · degree is far below 1/dt
            own_x, own_y = self.integral_v
            own_w = self.integral_omega
            gx = gy = gw = 0.0
            for jx, jy, jw in self._neighbour_integrals:
                gx += jx - own_x
                gy += jy - own_y
                gw += jw - own_w
            ex += o.k_agree * gx
            ey += o.k_agree * gy
            ew += o.k_agree * gw
        ix, iy = self.integral_v
        ix, iy = ix + ex * dt, iy + ey * dt
        if o.k_vi:
            cap = o.a_i_max / o.k_vi
            ix, iy = _clamped(ix, cap), _clamped(iy, cap)
        iw = self.integral_omega + ew * dt
        if o.k_omega_i:
            iw = _clamped(iw, o.alpha_i_max / o.k_omega_i)
        self.integral_v, self.integral_omega = (ix, iy), iw
        beta, k_c, b, k_w = est.friction
        vx, vy = desired.v
        speed = math.hypot(vx, vy)
        push = beta + (k_c * math.tanh(speed / FRICTION_V_SMOOTH) / speed if speed > 0 else 0.0)
        w = desired.omega
        turn = b * w + k_w * math.tanh(w / FRICTION_W_SMOOTH)
        return Desired(v=desired.v,
                       a=(desired.a[0] + o.k_vi * ix + push * vx / est.m,
                          desired.a[1] + o.k_vi * iy + push * vy / est.m),
                       omega=w, omega_dot=desired.omega_dot + o.k_omega_i * iw + turn / est.J)
