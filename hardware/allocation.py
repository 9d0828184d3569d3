"""Force allocation for turrets of limited reach (sans-I/O): forces the turrets can push with the
same net force and moment as the ones asked for (docs/control.md, "Force allocation").

A turret's reachable forces (world frame) form a convex set K_i, from its
:class:`~hardware.forces.ThrustModel`:

* the disk ‖g‖ ≤ f_max, f_max = k_w · speed_max_hz² (N) — the minimum thrust is ignored (an
  idling rotor pushes a little more than asked; that set is not convex);
* intersected, for a servo that does not turn all the way round, with the sector of world
  directions ψ + o_i + [servo_min, servo_max] (ψ the platform yaw, o_i the turret's mounting
  offset, 0 unless given) and, for a reversible rotor, the opposite sector too. With servo ±90°
  that is the half-disk of positive body x (non-reversible) or the whole disk (reversible). Where
  that set is not convex (a servo range above 180° on a one-way rotor, or below 180° on a
  reversible one) the convex piece of it nearest the request is used.

The desired forces f_i at turret positions p_i have the wrench w = (Σ f_i, Σ (p_i − p̄)⊥ᵀ f_i),
p̄ = mean p_i. Forces with the same wrench form the affine set A = {g : M g = w}; adding internal
forces (M δ = 0, e.g. a common squeeze λ (p̄ − p_i)) moves within A. :func:`allocate` looks for a
point of A ∩ (K_1 × … × K_n) by Dykstra's alternating projections started at f (the nearest such
point to f, in the limit), then, if that has not met the tolerance, by plain alternating
projections (which, when A ∩ K is empty, approach the point of K nearest A: the best
compromise). Both projections are closed-form: P_K is per turret (the cone, then the disk), and
since Σ (p_i − p̄) = 0, M Mᵀ = diag(n, n, Σ‖p_i − p̄‖²), so P_A subtracts (e_x/n, e_y/n) +
(e_τ / Σ‖p_j − p̄‖²) (p_i − p̄)⊥ from every force. A fixed number of iterations, no randomness:
the same input gives the same output. The forces returned are always inside the K_i.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hardware.forces import ThrustModel

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class Allocation:
    """What to ask the turrets for: ``forces`` (N, world frame, each within its turret's limits),
    ``saturated`` when the requested wrench could not be delivered within ``tol``, and
    ``wrench_error`` = requested − delivered (net force x, y in N; moment about the turrets'
    mean position in N·m)."""

    forces: tuple[Vec2, ...]
    saturated: bool
    wrench_error: tuple[float, float, float]


@dataclass(frozen=True)
class _Piece:
    """A convex reachable set: ‖g‖ ≤ radius, within ``half_angle`` (≤ π/2; None: no direction
    limit) of the unit direction ``axis``."""

    radius: float
    axis: Vec2 = (1.0, 0.0)
    half_angle: float | None = None

    def contains(self, g: Vec2) -> bool:
        if g[0] * g[0] + g[1] * g[1] > self.radius * self.radius:
            return False
        if self.half_angle is None or g == (0.0, 0.0):
            return True
        along = g[0] * self.axis[0] + g[1] * self.axis[1]
        if self.half_angle >= math.pi / 2.0:
            return along >= 0.0
        across = self.axis[0] * g[1] - self.axis[1] * g[0]
        return abs(math.atan2(across, along)) <= self.half_angle

    def project(self, g: Vec2) -> Vec2:
        """The nearest point of the set: onto the cone, then onto the disk (exact for a convex
        cone and a disk centred at its apex)."""
        x, y = g
        if self.half_angle is not None:
            ax, ay = self.axis
            along = x * ax + y * ay
            across = ax * y - ay * x
            if self.half_angle >= math.pi / 2.0:
                if along < 0.0:  # onto the boundary line of the half-plane
                    x, y = x - along * ax, y - along * ay
            elif abs(math.atan2(across, along)) > self.half_angle:
                h = self.half_angle if across >= 0.0 else -self.half_angle
                c, s = math.cos(h), math.sin(h)
                dx, dy = c * ax - s * ay, s * ax + c * ay  # the nearer edge ray
                t = max(0.0, x * dx + y * dy)
                x, y = t * dx, t * dy
        r2 = x * x + y * y
        if r2 > self.radius * self.radius:
            k = self.radius / math.sqrt(r2)
            x, y = x * k, y * k
            if x * x + y * y > self.radius * self.radius:  # rounding: never a hair outside
                x, y = x * (1.0 - 1e-12), y * (1.0 - 1e-12)
        return (x, y)


def _unit(angle: float) -> Vec2:
    return (math.cos(angle), math.sin(angle))


def _sector(lo: float, hi: float, radius: float) -> _Piece:
    """Directions [lo, hi] (width ≤ π) as a convex piece."""
    return _Piece(radius=radius, axis=_unit((lo + hi) / 2.0), half_angle=(hi - lo) / 2.0)


def _distance2(piece: _Piece, g: Vec2) -> float:
    p = piece.project(g)
    return (p[0] - g[0]) ** 2 + (p[1] - g[1]) ** 2


def reachable_piece(model: ThrustModel, direction_rad: float, request: Vec2) -> _Piece:
    """The convex set of world forces the turret can push with (module docstring) whose servo
    neutral points along ``direction_rad`` (platform yaw + mounting offset, rad); where the
    reachable set is not convex, its convex piece nearest ``request``."""
    radius = model.max_thrust_n
    if model.full_circle:
        return _Piece(radius=radius)
    width = model.servo_max_rad - model.servo_min_rad
    lo = direction_rad + model.servo_min_rad
    hi = direction_rad + model.servo_max_rad
    if model.reversible:
        if width >= math.pi:
            return _Piece(radius=radius)
        pieces = [_sector(lo, hi, radius), _sector(lo + math.pi, hi + math.pi, radius)]
        return min(pieces, key=lambda p: _distance2(p, request))
    if width <= math.pi:
        return _sector(lo, hi, radius)
    # A one-way rotor with more than 180° of servo: the half-disk within the range nearest the request.
    ask = math.atan2(request[1], request[0]) if request != (0.0, 0.0) else (lo + hi) / 2.0
    mid = (lo + hi) / 2.0
    centre = mid + math.remainder(ask - mid, 2.0 * math.pi)
    centre = min(max(centre, lo + math.pi / 2.0), hi - math.pi / 2.0)
    return _Piece(radius=radius, axis=_unit(centre), half_angle=math.pi / 2.0)


def _wrench(forces: Sequence[Vec2], arms: Sequence[Vec2]) -> tuple[float, float, float]:
    fx = fy = tau = 0.0
    for (gx, gy), (rx, ry) in zip(forces, arms):
        fx += gx
        fy += gy
        tau += rx * gy - ry * gx
    return fx, fy, tau


def allocate(desired: Sequence[Vec2], positions: Sequence[Vec2], yaw: float,
             thrust: ThrustModel | Sequence[ThrustModel], *, iterations: int = 200, tol: float = 1e-6,
             offsets: Sequence[float] | None = None) -> Allocation:
    """Forces within the turrets' reach with the net force and moment of ``desired`` (module
    docstring).

    desired: the forces asked for (N, world frame); positions: the turrets' positions p_i (m,
    world frame; only their offsets from their mean matter); yaw: the platform yaw ψ (rad);
    thrust: one model for every turret or one per turret; offsets: per-turret body-frame
    direction of servo neutral (rad, added to ψ; default 0, as :func:`hardware.forces.turret_command`
    sees them); iterations: the cap of each of the two phases; tol: the wrench error (largest of
    |e_x|, |e_y| N and |e_τ| N·m) below which the request counts as delivered.

    If every desired force is reachable they are returned unchanged (the very values), with
    ``saturated`` False — always so with :meth:`ThrustModel.unlimited`. Otherwise the result is
    inside every turret's set, and ``saturated`` says whether the wrench is off by more than tol.
    ``ValueError`` on lengths that do not match or non-finite input."""
    n = len(desired)
    if len(positions) != n:
        raise ValueError(f"{n} desired forces but {len(positions)} turret positions")
    models = [thrust] * n if isinstance(thrust, ThrustModel) else list(thrust)
    if len(models) != n:
        raise ValueError(f"{n} desired forces but {len(models)} thrust models")
    turns = [0.0] * n if offsets is None else [float(o) for o in offsets]
    if len(turns) != n:
        raise ValueError(f"{n} desired forces but {len(turns)} servo offsets")
    values = [c for v in (*desired, *positions) for c in v] + [yaw, *turns]
    if not all(math.isfinite(c) for c in values):
        raise ValueError("allocation needs finite forces, positions, yaw and offsets")
    if iterations < 0 or not tol >= 0.0:
        raise ValueError("iterations and tol must be non-negative")
    want = [(float(f[0]), float(f[1])) for f in desired]
    if n == 0:
        return Allocation(forces=(), saturated=False, wrench_error=(0.0, 0.0, 0.0))
    pieces = [reachable_piece(model, yaw + turn, f) for model, turn, f in zip(models, turns, want)]
    if all(p.contains(f) for p, f in zip(pieces, want)):
        return Allocation(forces=tuple(desired), saturated=False, wrench_error=(0.0, 0.0, 0.0))

    cx = sum(p[0] for p in positions) / n
    cy = sum(p[1] for p in positions) / n
    arms = [(p[0] - cx, p[1] - cy) for p in positions]
    spread = sum(r[0] * r[0] + r[1] * r[1] for r in arms)
    target = _wrench(want, arms)

    def error(g: Sequence[Vec2]) -> tuple[float, float, float]:
        w = _wrench(g, arms)
        return target[0] - w[0], target[1] - w[1], target[2] - w[2]

    def size(e: tuple[float, float, float]) -> float:
        return max(abs(e[0]), abs(e[1]), abs(e[2]))

    def onto_a(g: list[Vec2]) -> list[Vec2]:
        ex, ey, et = error(g)  # P_A(g) = g + Mᵀ (M Mᵀ)⁻¹ (w − M g)
        kx, ky = ex / n, ey / n
        kt = et / spread if spread > 0.0 else 0.0
        return [(gx + kx - kt * ry, gy + ky + kt * rx) for (gx, gy), (rx, ry) in zip(g, arms)]

    def onto_k(g: Sequence[Vec2]) -> list[Vec2]:
        return [p.project(v) for p, v in zip(pieces, g)]

    # Dykstra: x in A (it starts at the request), y = P_K(x + q), q the correction of the K step
    # (the affine step needs none).
    x = list(want)
    q = [(0.0, 0.0)] * n
    best = onto_k(x)
    best_err = size(error(best))
    for _ in range(iterations):
        if best_err <= tol:
            break
        z = [(a[0] + b[0], a[1] + b[1]) for a, b in zip(x, q)]
        y = onto_k(z)
        q = [(a[0] - b[0], a[1] - b[1]) for a, b in zip(z, y)]
        e = size(error(y))
        if e < best_err:
            best, best_err = y, e
        x = onto_a(y)
    # Plain alternating projections from the best point: a feasible point if Dykstra was slow,
    # the point of K nearest A when there is none.
    y = best
    for _ in range(iterations):
        if best_err <= tol:
            break
        y = onto_k(onto_a(y))
        e = size(error(y))
        if e < best_err:
            best, best_err = y, e
    left = error(best)
    return Allocation(forces=tuple(best), saturated=size(left) > tol, wrench_error=left)
