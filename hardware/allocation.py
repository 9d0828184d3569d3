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

A rotor that spins cannot push less than f_min = k_w · speed_min_hz² (≈ 0.17 N on ROSPO): below
it the turret idles and pushes *more* than asked, and a request whose direction wanders through
zero flips the rotor (through 0 Hz, τ = 50 ms) and slews the servo end to end (π at 5 rad/s).
On a circle the law asks for a few tenths of a newton per turret, so with mocap noise on the
estimates both happened all the time (closed loop on the ROSPO profile: 50–90 rotor reversals
per turret in 30 s, a third to a half of the turret-ticks below f_min). The set of forces a turret delivers
exactly is not convex (a disk with a hole), but it contains a convex *firm piece* on one side:

    F_i = { g : u_iᵀ g ≥ c f_min, ‖g − c f_min u_i‖ ≤ f_max − c f_min, g within the sector },

u_i the middle of the servo range (world) on a fixed side, c = ``min_thrust_margin``. Every g in
F_i has ‖g‖ ≥ c f_min and points into the same half-plane, so the rotor never reverses. The side
of a reversible rotor is the one the common squeeze λ (p̄ − p_i) pushes along (sign of
(p̄ − p_i)ᵀ u_i; fixed in the body, so it does not change from tick to tick); a squeeze large
enough therefore always lands in every F_i (unless (p̄ − p_i) ⊥ u_i or the sector is narrower
than 180°), and the nearest point of A ∩ F (below) is the smallest internal force that does.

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

With a minimum thrust the search runs on the firm pieces F_i first (requests already inside
every F_i are returned unchanged); only if A ∩ F is out of reach does it fall back to the K_i
(the minimum thrust then ignored, as without it).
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
    """A convex reachable set: the points apex + h with ‖h‖ ≤ radius and h within
    ``half_angle`` (≤ π/2; None: no direction limit) of the unit direction ``axis`` (N)."""

    radius: float
    axis: Vec2 = (1.0, 0.0)
    half_angle: float | None = None
    apex: Vec2 = (0.0, 0.0)

    def contains(self, g: Vec2) -> bool:
        if self.apex != (0.0, 0.0):
            return self._contains((g[0] - self.apex[0], g[1] - self.apex[1]))
        return self._contains(g)

    def project(self, g: Vec2) -> Vec2:
        """The nearest point of the set (N)."""
        ox, oy = self.apex
        if ox == 0.0 and oy == 0.0:
            return self._project(g)
        x, y = self._project((g[0] - ox, g[1] - oy))
        return (x + ox, y + oy)

    def _contains(self, g: Vec2) -> bool:
        if g[0] * g[0] + g[1] * g[1] > self.radius * self.radius:
            return False
        if self.half_angle is None or g == (0.0, 0.0):
            return True
        along = g[0] * self.axis[0] + g[1] * self.axis[1]
        if self.half_angle >= math.pi / 2.0:
            return along >= 0.0
        across = self.axis[0] * g[1] - self.axis[1] * g[0]
        return abs(math.atan2(across, along)) <= self.half_angle

    def _project(self, g: Vec2) -> Vec2:
        """The nearest point of the set with its apex at 0: onto the cone, then onto the disk
        (exact for a convex cone and a disk centred at its apex)."""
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


MIN_THRUST_MARGIN = 1.25
"""``min_thrust_margin``'s default: the firm pieces keep each turret's thrust at least this many
times its minimum. 1 would do for :func:`hardware.forces.turret_command`'s exact inverse; the
margin keeps the rotor clear of its idle clamp when what the turret is given differs a little
from what was allocated (rounding, the real rig's yaw moving between the two), for 0.04 N more
squeeze on ROSPO. A larger one calms a small force's direction (its servo follows at 5 rad/s) at
the price of more thrust, but little: on a platform spinning at 1.4 rad/s under 4 N (a test of
tests/test_closed_loop.py) the net force's transient shortfall was 0.70, 0.63, 0.53 N at 1.25, 2, 3."""


def firm_piece(model: ThrustModel, direction_rad: float, inward: Vec2, margin: float) -> _Piece | None:
    """The turret's firm piece (module docstring): a convex set of world forces (N) that it
    pushes with exactly, each with thrust ≥ ``margin`` · f_min, all on one side of its servo's
    neutral, whose direction is ``direction_rad`` (platform yaw + mounting offset, rad).
    ``inward``: p̄ − p_i (m), which picks the side of a reversible rotor (or, for a servo that
    turns all the way round, the axis). None when the model has no minimum thrust (nothing to
    keep clear of) or the margin leaves no room below f_max."""
    low = margin * model.min_thrust_n
    radius = model.max_thrust_n - low
    if not (low > 0.0 and radius > 0.0):
        return None
    inward_norm = math.hypot(inward[0], inward[1])
    if model.full_circle:
        axis = (inward[0] / inward_norm, inward[1] / inward_norm) if inward_norm > 0.0 else (1.0, 0.0)
        half = math.pi / 2.0
    else:
        axis = _unit(direction_rad + (model.servo_min_rad + model.servo_max_rad) / 2.0)
        if model.reversible and axis[0] * inward[0] + axis[1] * inward[1] < 0.0:
            axis = (-axis[0], -axis[1])  # the rotor runs backwards, the side the squeeze pushes
        half = min((model.servo_max_rad - model.servo_min_rad) / 2.0, math.pi / 2.0)
    return _Piece(radius=radius, axis=axis, half_angle=half, apex=(low * axis[0], low * axis[1]))


def _wrench(forces: Sequence[Vec2], arms: Sequence[Vec2]) -> tuple[float, float, float]:
    fx = fy = tau = 0.0
    for (gx, gy), (rx, ry) in zip(forces, arms):
        fx += gx
        fy += gy
        tau += rx * gy - ry * gx
    return fx, fy, tau


def allocate(desired: Sequence[Vec2], positions: Sequence[Vec2], yaw: float,
             thrust: ThrustModel | Sequence[ThrustModel], *, iterations: int = 200, tol: float = 1e-6,
             offsets: Sequence[float] | None = None,
             min_thrust_margin: float = MIN_THRUST_MARGIN) -> Allocation:
    """Forces within the turrets' reach with the net force and moment of ``desired`` (module
    docstring).

    desired: the forces asked for (N, world frame); positions: the turrets' positions p_i (m,
    world frame; only their offsets from their mean matter); yaw: the platform yaw ψ (rad);
    thrust: one model for every turret or one per turret; offsets: per-turret body-frame
    direction of servo neutral (rad, added to ψ; default 0, as :func:`hardware.forces.turret_command`
    sees them); iterations: the cap of each of the two phases; tol: the wrench error (largest of
    |e_x|, |e_y| N and |e_τ| N·m) below which the request counts as delivered;
    min_thrust_margin: the firm pieces' thrust floor in units of the rotor's minimum thrust
    (≥ 1; default :data:`MIN_THRUST_MARGIN`).

    If every desired force is in its turret's firm piece (or, for a model without a minimum
    thrust, reachable) they are returned unchanged (the very values), with ``saturated`` False —
    always so with :meth:`ThrustModel.unlimited`. Otherwise the result is inside every turret's
    set, and ``saturated`` says whether the wrench is off by more than tol.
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
    if not (math.isfinite(min_thrust_margin) and min_thrust_margin >= 1.0):
        raise ValueError(f"min_thrust_margin must be a number ≥ 1, got {min_thrust_margin!r}")
    want = [(float(f[0]), float(f[1])) for f in desired]
    if n == 0:
        return Allocation(forces=(), saturated=False, wrench_error=(0.0, 0.0, 0.0))
    pieces = [reachable_piece(model, yaw + turn, f) for model, turn, f in zip(models, turns, want)]
    cx = sum(p[0] for p in positions) / n
    cy = sum(p[1] for p in positions) / n
    arms = [(p[0] - cx, p[1] - cy) for p in positions]
    firm = [firm_piece(model, yaw + turn, (-r[0], -r[1]), min_thrust_margin)
            for model, turn, r in zip(models, turns, arms)]
    # Firm pieces only where the common squeeze alone reaches every one of them (its axis has a
    # component along p̄ − p_i): then A ∩ F is never empty short of f_max. One-way turrets pushing
    # across the centroid (tangential mountings) cannot squeeze and keep ignoring the minimum
    # thrust, as does a team with a turret without one.
    squeezable = all(f is not None and f.axis[0] * -r[0] + f.axis[1] * -r[1] > 1e-9 * math.hypot(*r)
                     for f, r in zip(firm, arms))
    if not squeezable:
        if all(p.contains(f) for p, f in zip(pieces, want)):
            return Allocation(forces=tuple(desired), saturated=False, wrench_error=(0.0, 0.0, 0.0))
        return _search(want, pieces, arms, iterations, tol)
    firm_pieces = [f for f in firm if f is not None]
    if all(p.contains(f) for p, f in zip(firm_pieces, want)):
        return Allocation(forces=tuple(desired), saturated=False, wrench_error=(0.0, 0.0, 0.0))
    quick = _clear_of_idle(want, firm_pieces, arms, tol)
    if quick is not None:
        return quick
    found = _search(want, firm_pieces, arms, iterations, tol)
    if not found.saturated:
        return found
    # Beyond f_max: as without the minimum thrust, whichever delivers more of the wrench.
    loose = _search(want, pieces, arms, iterations, tol)
    return loose if _size(loose.wrench_error) <= _size(found.wrench_error) else found


RIDGE = 1e-9
"""Added to the diagonal of the active set's Gram block (unitless, against its diagonal ≤ 1)."""


def _solve(a: list[list[float]], b: list[float]) -> list[float] | None:
    """a x = b by Gaussian elimination with partial pivoting; None if a is (nearly) singular."""
    n = len(b)
    m = [[*row, b[i]] for i, row in enumerate(a)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))
        if abs(m[pivot][col]) < 1e-12:
            return None
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(col + 1, n):
            k = m[r][col] / m[col][col]
            if k:
                for c in range(col, n + 1):
                    m[r][c] -= k * m[col][c]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (m[r][n] - sum(m[r][c] * x[c] for c in range(r + 1, n))) / m[r][r]
    return x


def _clear_of_idle(want: list[Vec2], pieces: Sequence[_Piece], arms: Sequence[Vec2],
                   tol: float) -> Allocation | None:
    """The allocation on half-plane pieces in closed form: the least internal forces δ
    (min ‖δ‖², M δ = 0) with u_iᵀ (f_i + δ_i) ≥ c_i for every turret (u_i its piece's axis, c_i
    its apex's length, N), by the KKT conditions: δ = P_N Σ_j μ_j U_j (U_j: u_j in slot j,
    P_N the projection onto the internal forces), μ ≥ 0 solving the linear complementarity
    problem G μ ≥ b ⟂ μ with G_jk = U_jᵀ P_N U_k = [j = k] − u_jᵀu_k / n − m_j m_k / S
    (m_j = (p_j − p̄)⊥ᵀ u_j, S = Σ‖p_j − p̄‖²) and b_j = c_j − u_jᵀ f_j, found by an active set
    (add the most violated, drop the most negative multiplier). What Dykstra's projections
    converge to when no disk or narrower sector binds, in microseconds instead of milliseconds.
    None when a piece is not a half-plane, the active set does not settle, or the result is
    not inside every piece (then the caller iterates)."""
    n = len(want)
    if any(p.half_angle is None or p.half_angle < math.pi / 2.0 for p in pieces):
        return None
    spread = sum(r[0] * r[0] + r[1] * r[1] for r in arms)
    if not spread > 0.0:
        return None
    u = [p.axis for p in pieces]
    c = [p.axis[0] * p.apex[0] + p.axis[1] * p.apex[1] for p in pieces]
    mom = [r[0] * a[1] - r[1] * a[0] for r, a in zip(arms, u)]
    gram = [[(1.0 if j == k else 0.0) - (u[j][0] * u[k][0] + u[j][1] * u[k][1]) / n
             - mom[j] * mom[k] / spread for k in range(n)] for j in range(n)]
    b = [c[j] - (u[j][0] * want[j][0] + u[j][1] * want[j][1]) for j in range(n)]
    eps = 1e-12
    active = [j for j in range(n) if b[j] > 0.0]
    mu = [0.0] * n
    for _ in range(3 * n + 3):
        mu = [0.0] * n
        if active:
            # a tiny ridge: a dependent active set (parallel axes, say) gets a huge negative
            # multiplier, which the next step drops, rather than no solution
            sol = _solve([[gram[j][k] + (RIDGE if j == k else 0.0) for k in active] for j in active],
                         [b[j] for j in active])
            if sol is None:
                return None
            for j, x in zip(active, sol):
                mu[j] = x
            low = min(active, key=lambda j: mu[j])
            if mu[low] < -eps:
                active.remove(low)
                continue
        slack = [sum(gram[j][k] * mu[k] for k in range(n)) - b[j] for j in range(n)]
        worst = min((j for j in range(n) if j not in active), key=lambda j: slack[j], default=None)
        if worst is not None and slack[worst] < -eps:
            active.append(worst)
            continue
        break
    else:
        return None
    # δ_i = Σ_j μ_j (u_j [i = j] − u_j / n − (m_j / S) (p_i − p̄)⊥)
    sx = sum(mu[j] * u[j][0] for j in range(n)) / n
    sy = sum(mu[j] * u[j][1] for j in range(n)) / n
    st = sum(mu[j] * mom[j] for j in range(n)) / spread
    out: list[Vec2] = []
    for i in range(n):
        gx = want[i][0] + mu[i] * u[i][0] - sx + st * arms[i][1]
        gy = want[i][1] + mu[i] * u[i][1] - sy - st * arms[i][0]
        g = pieces[i].project((gx, gy))  # rounding onto the boundary; a bound disk moves it far
        out.append(g)
    target = _wrench(want, arms)
    got = _wrench(out, arms)
    left = (target[0] - got[0], target[1] - got[1], target[2] - got[2])
    if _size(left) > tol:
        return None
    return Allocation(forces=tuple(out), saturated=False, wrench_error=left)


def _size(e: tuple[float, float, float]) -> float:
    return max(abs(e[0]), abs(e[1]), abs(e[2]))


def _search(want: list[Vec2], pieces: Sequence[_Piece], arms: Sequence[Vec2], iterations: int,
            tol: float) -> Allocation:
    """A point of A ∩ (pieces) (module docstring: Dykstra, then alternating projections);
    ``arms``: p_i − p̄ (m)."""
    n = len(want)
    spread = sum(r[0] * r[0] + r[1] * r[1] for r in arms)
    target = _wrench(want, arms)

    def error(g: Sequence[Vec2]) -> tuple[float, float, float]:
        w = _wrench(g, arms)
        return target[0] - w[0], target[1] - w[1], target[2] - w[2]

    size = _size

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
