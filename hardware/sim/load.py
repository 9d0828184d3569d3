"""A planar rigid load pushed at n contact points: the physics and the ground truth.

State: CoM position p_C (m), heading θ (rad), CoM velocity v_C (m/s), rate ω (rad/s), world frame.
Dynamics (docs/algorithm.md): `m v̇_C = Σ f_i + f_ext`, `J ω̇ = Σ (R(θ) r_i)⊥ᵀ f_i + Σ τ_i + τ_ext`,
with r_i the body-frame contact offsets from the CoM. `f_ext`, `τ_ext` are what extensions add
(wheel friction, in `friction.py`). Contact kinematics are exact: `p_i = p_C + R(θ) r_i`,
`v_i = v_C + ω Q R(θ) r_i`.

Forces are held over each step (zero-order hold, as a digital controller applies them) and the
state is advanced by one classical Runge-Kutta step per tick (error ~ (ω Ts)⁵, far below anything
the estimator resolves); the translational part is exact.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class LoadParams:
    """mass (kg), inertia about the CoM (kg·m²), contacts: body-frame offsets r_i from the CoM (m)."""

    mass: float
    inertia: float
    contacts: tuple[Vec2, ...]

    def __post_init__(self) -> None:
        if self.mass <= 0 or self.inertia <= 0:
            raise ValueError("load mass and inertia must be positive")
        if len(self.contacts) < 2:
            raise ValueError("a load needs at least two contact points")

    @property
    def n(self) -> int:
        return len(self.contacts)

    @property
    def centroid_offset(self) -> Vec2:
        """z_C = p_G - p_C in the body frame (m)."""
        n = self.n
        return (sum(r[0] for r in self.contacts) / n, sum(r[1] for r in self.contacts) / n)

    @classmethod
    def rospo(cls) -> LoadParams:
        """The ROSPO platform of the thesis (chapter 3): 5.35 kg, J ≈ 0.6156 kg·m², turrets 0.39-0.42 m
        from the CoM, arranged so that |z_C| ≈ 18 cm as in the last experiment."""
        radii = (0.42, 0.39, 0.41, 0.41)
        angles_deg = (-25.0, 35.0, 95.0, 150.0)
        contacts = tuple((r * math.cos(math.radians(a)), r * math.sin(math.radians(a)))
                         for r, a in zip(radii, angles_deg))
        return cls(mass=5.35, inertia=0.6156, contacts=contacts)

    @classmethod
    def random(cls, seed: int, n: int, *, mass: tuple[float, float] = (1.0, 10.0),
               z_c_max: float = 0.2, radius: tuple[float, float] = (0.25, 0.6)) -> LoadParams:
        """A random "reasonable" load: n contacts spread around the centroid at radii in `radius`
        (m), the CoM up to `z_c_max` (m) from the centroid, mass uniform in `mass` (kg), radius of
        gyration 0.2-0.5 m."""
        import random as _random

        rng = _random.Random(seed)
        base = rng.uniform(0.0, 2.0 * math.pi)
        pts = []
        for i in range(n):
            a = base + 2.0 * math.pi * (i + rng.uniform(-0.3, 0.3)) / n
            r = rng.uniform(*radius)
            pts.append((r * math.cos(a), r * math.sin(a)))
        gx = sum(p[0] for p in pts) / n
        gy = sum(p[1] for p in pts) / n
        zc_len = rng.uniform(0.0, z_c_max)
        zc_dir = rng.uniform(0.0, 2.0 * math.pi)
        # Contacts relative to the CoM: r_i = (p_i - p_G) + z_C.
        zcx, zcy = zc_len * math.cos(zc_dir), zc_len * math.sin(zc_dir)
        contacts = tuple((p[0] - gx + zcx, p[1] - gy + zcy) for p in pts)
        m = rng.uniform(*mass)
        J = m * rng.uniform(0.2, 0.5) ** 2
        return cls(mass=m, inertia=J, contacts=contacts)


@dataclass
class LoadState:
    p_c: Vec2 = (0.0, 0.0)
    theta: float = 0.0
    v_c: Vec2 = (0.0, 0.0)
    omega: float = 0.0


@dataclass(frozen=True)
class Truth:
    """Ground truth at one instant, in the estimator's quantities (docs/design.md truth message)."""

    t: float
    p_c: Vec2
    theta: float
    v_c: Vec2
    omega: float
    contacts: tuple[Vec2, ...]
    contact_velocities: tuple[Vec2, ...]
    z: tuple[Vec2, ...]
    z_c: Vec2
    m: float
    J: float

    def advanced(self, dt: float) -> Truth:
        """The state ``dt`` s later (or earlier, dt < 0) under constant v_C and ω: the CoM
        moves by v_C dt, the body turns by ω dt about it (contacts, z_i, z_C and the contact
        velocities' rotating part turn with it). For carrying a truth sampled a few ms off
        to the instant a tick describes; exact for the rates, first order for positions."""
        turn = self.omega * dt
        c, s = math.cos(turn), math.sin(turn)

        def rot(v: Vec2) -> Vec2:
            return (c * v[0] - s * v[1], s * v[0] + c * v[1])

        p_c = (self.p_c[0] + self.v_c[0] * dt, self.p_c[1] + self.v_c[1] * dt)
        contacts = tuple(
            (p_c[0] + r[0], p_c[1] + r[1])
            for r in (rot((q[0] - self.p_c[0], q[1] - self.p_c[1])) for q in self.contacts))
        velocities = tuple(
            (self.v_c[0] + w[0], self.v_c[1] + w[1])
            for w in (rot((u[0] - self.v_c[0], u[1] - self.v_c[1]))
                      for u in self.contact_velocities))
        return replace(self, t=self.t + dt, p_c=p_c, theta=self.theta + turn,
                       contacts=contacts, contact_velocities=velocities,
                       z=tuple(rot(z) for z in self.z), z_c=rot(self.z_c))

    def as_message(self) -> dict[str, object]:
        """The truth message's fields (docs/design.md), JSON-ready."""
        return {"p_c": [self.p_c[0], self.p_c[1]], "theta": self.theta,
                "v_c": [self.v_c[0], self.v_c[1]], "omega": self.omega,
                "contacts": [[p[0], p[1]] for p in self.contacts], "m": self.m, "J": self.J,
                "z_c": [self.z_c[0], self.z_c[1]], "z": [[z[0], z[1]] for z in self.z]}


ExternalWrench = Callable[[LoadState], tuple[Vec2, float]]


@dataclass
class RigidLoad:
    """The load and its state; `step` advances by one tick under held contact forces."""

    params: LoadParams
    state: LoadState = field(default_factory=LoadState)
    external: ExternalWrench | None = None
    t: float = 0.0

    def world_offsets(self, theta: float | None = None) -> list[Vec2]:
        th = self.state.theta if theta is None else theta
        c, s = math.cos(th), math.sin(th)
        return [(c * r[0] - s * r[1], s * r[0] + c * r[1]) for r in self.params.contacts]

    def contact_positions(self) -> list[Vec2]:
        px, py = self.state.p_c
        return [(px + ox, py + oy) for ox, oy in self.world_offsets()]

    def contact_velocities(self) -> list[Vec2]:
        vx, vy = self.state.v_c
        w = self.state.omega
        return [(vx - w * oy, vy + w * ox) for ox, oy in self.world_offsets()]

    def truth(self) -> Truth:
        pts = self.contact_positions()
        n = len(pts)
        g = (sum(p[0] for p in pts) / n, sum(p[1] for p in pts) / n)
        pc = self.state.p_c
        return Truth(
            t=self.t, p_c=pc, theta=self.state.theta, v_c=self.state.v_c,
            omega=self.state.omega, contacts=tuple(pts),
            contact_velocities=tuple(self.contact_velocities()),
            z=tuple((p[0] - g[0], p[1] - g[1]) for p in pts),
            z_c=(g[0] - pc[0], g[1] - pc[1]), m=self.params.mass, J=self.params.inertia)

    def _derivative(self, st: LoadState, forces: Sequence[Vec2],
                    torques: Sequence[float]) -> tuple[Vec2, float, Vec2, float]:
        fx = sum(f[0] for f in forces)
        fy = sum(f[1] for f in forces)
        tau = sum(torques)
        for (ox, oy), (gx, gy) in zip(self.world_offsets(st.theta), forces):
            tau += ox * gy - oy * gx  # (R r)⊥ᵀ f
        if self.external is not None:
            (ex, ey), et = self.external(st)
            fx, fy, tau = fx + ex, fy + ey, tau + et
        m, J = self.params.mass, self.params.inertia
        return st.v_c, st.omega, (fx / m, fy / m), tau / J

    def step(self, forces: Sequence[Vec2], dt: float, torques: Sequence[float] = ()) -> None:
        """Advance by dt (s) with contact forces (N, world frame) and torques (N·m) held."""
        tq = list(torques) or [0.0] * self.params.n

        def shifted(st: LoadState, d: tuple[Vec2, float, Vec2, float], h: float) -> LoadState:
            (dpx, dpy), dth, (dvx, dvy), dw = d
            return replace(st, p_c=(st.p_c[0] + h * dpx, st.p_c[1] + h * dpy),
                           theta=st.theta + h * dth,
                           v_c=(st.v_c[0] + h * dvx, st.v_c[1] + h * dvy),
                           omega=st.omega + h * dw)

        s0 = self.state
        k1 = self._derivative(s0, forces, tq)
        k2 = self._derivative(shifted(s0, k1, dt / 2), forces, tq)
        k3 = self._derivative(shifted(s0, k2, dt / 2), forces, tq)
        k4 = self._derivative(shifted(s0, k3, dt), forces, tq)

        def comb(i: int, c: int | None = None) -> float:
            vals = [k[i] if c is None else k[i][c] for k in (k1, k2, k3, k4)]
            return (vals[0] + 2 * vals[1] + 2 * vals[2] + vals[3]) / 6.0

        self.state = LoadState(
            p_c=(s0.p_c[0] + dt * comb(0, 0), s0.p_c[1] + dt * comb(0, 1)),
            theta=s0.theta + dt * comb(1),
            v_c=(s0.v_c[0] + dt * comb(2, 0), s0.v_c[1] + dt * comb(2, 1)),
            omega=s0.omega + dt * comb(3))
        self.t += dt
