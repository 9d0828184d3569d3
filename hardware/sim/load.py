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
        """Ground truth now (the rig and the simulator make one per tick and hand it round)."""
        st = self.state
        c, s = math.cos(st.theta), math.sin(st.theta)
        offsets = [(c * r[0] - s * r[1], s * r[0] + c * r[1]) for r in self.params.contacts]
        (px, py), (vx, vy), w = st.p_c, st.v_c, st.omega
        pts = [(px + ox, py + oy) for ox, oy in offsets]
        n = len(pts)
        gx = sum([p[0] for p in pts]) / n
        gy = sum([p[1] for p in pts]) / n
        return Truth(self.t, st.p_c, st.theta, st.v_c, w, tuple(pts),
                     tuple([(vx - w * oy, vy + w * ox) for ox, oy in offsets]),
                     tuple([(x - gx, y - gy) for x, y in pts]), (gx - px, gy - py),
                     self.params.mass, self.params.inertia)

    def step(self, forces: Sequence[Vec2], dt: float, torques: Sequence[float] = ()) -> None:
        """Advance by dt (s) with contact forces (N, world frame) and torques (N·m) held.

        Written out on plain floats because the simulated rig runs it every tick in interpreted
        Python, where a state object per stage cost more than the arithmetic. The arithmetic is
        the textbook form's, operation for operation (the sums of the held forces and torques
        once instead of once per stage, being the same each time), so the result is the same
        bit for bit (tests/test_sim_exact.py)."""
        params = self.params
        m, J = params.mass, params.inertia
        fx = sum([f[0] for f in forces])
        fy = sum([f[1] for f in forces])
        applied = sum(list(torques) or [0.0] * params.n)
        arms = list(zip(params.contacts, forces))
        external = self.external
        cos, sin = math.cos, math.sin

        def rates(px: float, py: float, theta: float, vx: float, vy: float,
                  omega: float) -> tuple[float, float, float]:
            """v̇_C and ω̇ at a stage's state (its position only matters to ``external``)."""
            c, s = cos(theta), sin(theta)
            tau = applied
            for (rx, ry), (gx, gy) in arms:
                tau += (c * rx - s * ry) * gy - (s * rx + c * ry) * gx  # (R r)⊥ᵀ f
            if external is None:
                return fx / m, fy / m, tau / J
            (ex, ey), et = external(LoadState((px, py), theta, (vx, vy), omega))
            return (fx + ex) / m, (fy + ey) / m, (tau + et) / J

        s0 = self.state
        (p0x, p0y), th0, (v0x, v0y), w0 = s0.p_c, s0.theta, s0.v_c, s0.omega
        h = dt / 2
        a1x, a1y, b1 = rates(p0x, p0y, th0, v0x, v0y, w0)
        # stage 2: s0 + h k1, k1 = (v0, w0, a1, b1)
        v2x, v2y, w2 = v0x + h * a1x, v0y + h * a1y, w0 + h * b1
        a2x, a2y, b2 = rates(p0x + h * v0x, p0y + h * v0y, th0 + h * w0, v2x, v2y, w2)
        # stage 3: s0 + h k2, k2 = (v2, w2, a2, b2)
        v3x, v3y, w3 = v0x + h * a2x, v0y + h * a2y, w0 + h * b2
        a3x, a3y, b3 = rates(p0x + h * v2x, p0y + h * v2y, th0 + h * w2, v3x, v3y, w3)
        # stage 4: s0 + dt k3
        v4x, v4y, w4 = v0x + dt * a3x, v0y + dt * a3y, w0 + dt * b3
        a4x, a4y, b4 = rates(p0x + dt * v3x, p0y + dt * v3y, th0 + dt * w3, v4x, v4y, w4)
        self.state = LoadState(
            p_c=(p0x + dt * ((v0x + 2 * v2x + 2 * v3x + v4x) / 6.0),
                 p0y + dt * ((v0y + 2 * v2y + 2 * v3y + v4y) / 6.0)),
            theta=th0 + dt * ((w0 + 2 * w2 + 2 * w3 + w4) / 6.0),
            v_c=(v0x + dt * ((a1x + 2 * a2x + 2 * a3x + a4x) / 6.0),
                 v0y + dt * ((a1y + 2 * a2y + 2 * a3y + a4y) / 6.0)),
            omega=w0 + dt * ((b1 + 2 * b2 + 2 * b3 + b4) / 6.0))
        self.t += dt
