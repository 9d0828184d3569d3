"""Stage 9: the observer of the centre of mass z_C and the inertia J (thesis §5, eq. 5.10).

True system (ALGORITHM.md), with x1,2 = z_C, x3 = ω, x4 = 1/J, inputs u1,2 = f̃, u3 = η̃:
`ẋ1 = -x2 x3, ẋ2 = x1 x3, ẋ3 = x4 (x1 u2 - x2 u1) + x4 u3, ẋ4 = 0, y = x3`.
In ξ = (x1 x4, x2 x4, x3, x4) and with the measured y in place of x3 in the rotation, the model is
linear in ξ with time-varying coefficients:

    ξ̇ = A(y, u) ξ,   A = [[0, -y, 0, 0], [y, 0, 0, 0], [u2, -u1, 0, u3], [0, 0, 0, 0]],   y = ξ3.

* `KalmanCoMObserver` (default): the thesis's observer corrects every state in proportion to the
  output error y - ξ̂3 with fixed gains (u2, -u1, k_e, k u3); here the same structure gets its gains
  from a Kalman filter on this linear model, so they are large while the estimates are uncertain and
  shrink as information accumulates (least-squares averaging of the noise). The prediction uses the
  second-order transition `I + A dt + (A dt)²/2` (error ~(|A| dt)³, 1e-8 here), in a structured
  form. It runs on blocks of `period_s` (10 ms): the inputs are averaged over the block and the
  block's ω measurements enter as one averaged measurement (variance R/count) at their mean time —
  the parameters change on a scale of seconds, so this loses nothing and costs a fifth.
  Optional 5th state β = b/J: viscous rotational friction, `ẋ3 -= β y`.
* `ThesisCoMObserver` (preset "thesis"): eq. 5.10 in ξ = (x1 x4, x2 x4, x3, x4/k) with fixed k_e
  and k, integrated by backward Euler as in the thesis's Simulink set-up. Its Lyapunov function
  V = ½‖e‖² has V̇ = -k_e e3² exactly.

Both recover **J = 1/x̂4 and z_C = (ξ̂1, ξ̂2)/x̂4** — the thesis's (ξ̂1/ξ̂4, ξ̂2/ξ̂4) is off by k.
"""

from __future__ import annotations

import math

from agents.estimator.planar import Vec2

_X4_MIN = 1e-3  # 1/J floor: keeps the recovery finite (J ≤ 1000 kg·m²)


class _Recovery:
    """J = 1/x̂4 and z_C = (ξ̂1, ξ̂2)/x̂4, shared by both observers (the corrected recovery)."""

    @property
    def inv_inertia(self) -> float:
        raise NotImplementedError

    def _xi12(self) -> Vec2:
        raise NotImplementedError

    @property
    def inertia(self) -> float:
        """Ĵ = 1/x̂4 (kg·m²)."""
        return 1.0 / self.inv_inertia

    @property
    def z_c(self) -> Vec2:
        """ẑ_C = (ξ̂1, ξ̂2)/x̂4 (m)."""
        a, b = self._xi12()
        c = self.inv_inertia
        return (a / c, b / c)


class KalmanCoMObserver(_Recovery):
    """Kalman-gain version of eq. 5.10. Units: ξ1,2 in 1/(kg·m), ξ3 rad/s, ξ4 1/(kg·m²)."""

    def __init__(self, *, omega0: float, j_init: float, meas_std: float, omega_q: float,
                 param_memory_s: float, friction: bool, period_s: float = 0.01) -> None:
        self.n = 5 if friction else 4
        self.period_s = period_s
        self._blk_t = self._blk_y = self._blk_ty = self._blk_rot = 0.0
        self._blk_n = 0
        self._blk_u = [0.0, 0.0, 0.0]
        self.x = [0.0, 0.0, omega0, 1.0 / j_init] + ([0.0] if friction else [])
        # Diffuse prior: |z_C|/J up to ~10, 1/J up to ~10, β up to ~3.
        p0 = [100.0, 100.0, meas_std * meas_std, 100.0] + ([10.0] if friction else [])
        self.P = [[p0[i] if i == j else 0.0 for j in range(self.n)] for i in range(self.n)]
        self.r = meas_std * meas_std
        self.omega_q = omega_q
        self.memory = param_memory_s
        self.elapsed = 0.0

    def step(self, y_meas: float | None, y_rot: float, u: tuple[float, float, float],
             dt: float) -> None:
        """One tick: ω measured at the start of the interval (or None), the filtered ω for the
        rotation, and the inputs u = (f̃x, f̃y, η̃) held over the interval of dt (s)."""
        if y_meas is not None:
            self._blk_y += y_meas
            self._blk_ty += self._blk_t
            self._blk_n += 1
        bu = self._blk_u
        bu[0] += u[0] * dt
        bu[1] += u[1] * dt
        bu[2] += u[2] * dt
        self._blk_rot += y_rot * dt
        self._blk_t += dt
        if self._blk_t >= self.period_s * (1.0 - 1e-9):
            T = self._blk_t
            ubar = (bu[0] / T, bu[1] / T, bu[2] / T)
            rot = self._blk_rot / T
            if self._blk_n:
                t_m = self._blk_ty / self._blk_n
                if t_m > 0.0:
                    self.predict(rot, ubar, t_m)
                self.correct(self._blk_y / self._blk_n, self.r / self._blk_n)
                self.predict(rot, ubar, T - t_m)
            else:
                self.predict(rot, ubar, T)
            self._blk_t = self._blk_y = self._blk_ty = self._blk_rot = 0.0
            self._blk_n = 0
            bu[0] = bu[1] = bu[2] = 0.0

    def correct(self, y_meas: float, r: float | None = None) -> None:
        """Measurement update with a measurement of ω (rad/s) at the state's time, of variance r
        ((rad/s)², default: obs_meas_std²)."""
        P, x = self.P, self.x
        s = P[2][2] + (self.r if r is None else r)
        nu = y_meas - x[2]
        k = [P[i][2] / s for i in range(self.n)]
        p2 = list(P[2])
        for i in range(self.n):
            x[i] += k[i] * nu
            ki = k[i]
            row = P[i]
            for j in range(self.n):
                row[j] -= ki * p2[j]

    def predict(self, y_rot: float, u: tuple[float, float, float], dt: float) -> None:
        """Propagate by dt (s) with ω = y_rot in the rotation and inputs u = (f̃x, f̃y, η̃)
        held over the interval (zero-order hold)."""
        u1, u2, u3 = u
        n = self.n
        h = 0.5 * dt * dt
        c = 1.0 - y_rot * y_rot * h
        sn = y_rot * dt
        p20 = u2 * dt - u1 * y_rot * h
        p21 = -u1 * dt - u2 * y_rot * h
        p23 = u3 * dt
        p24 = -y_rot * dt if n == 5 else 0.0
        x = self.x
        x0, x1 = x[0], x[1]
        x[2] += p20 * x0 + p21 * x1 + p23 * x[3] + (p24 * x[4] if n == 5 else 0.0)
        x[0] = c * x0 - sn * x1
        x[1] = sn * x0 + c * x1
        # P ← Φ P Φᵀ with the structured Φ: rows first (Φ P), then columns ((Φ P) Φᵀ).
        P = self.P
        r0, r1, r2, r3 = P[0], P[1], P[2], P[3]
        new2 = [p20 * a + p21 * b + d + p23 * e for a, b, d, e in zip(r0, r1, r2, r3)]
        if n == 5:
            new2 = [v + p24 * f for v, f in zip(new2, P[4])]
        P[0] = [c * a - sn * b for a, b in zip(r0, r1)]
        P[1] = [sn * a + c * b for a, b in zip(r0, r1)]
        P[2] = new2
        for row in P:
            a, b = row[0], row[1]
            row[0] = c * a - sn * b
            row[1] = sn * a + c * b
            v = p20 * a + p21 * b + row[2] + p23 * row[3]
            if n == 5:
                v += p24 * row[4]
            row[2] = v
        P[2][2] += self.omega_q * dt
        if self.memory > 0.0:
            # Exponential forgetting of the parameter block: P ← D P D, D = diag(√g, √g, 1, √g..).
            g = math.sqrt(1.0 + dt / self.memory)
            scale = [g, g, 1.0, g, g][:n]
            for i in range(n):
                row = P[i]
                for j in range(n):
                    row[j] *= scale[i] * scale[j]
        self.elapsed += dt

    def bridge_gap(self, angle: float, omega: float) -> None:
        """Cross a stretch whose inputs are unknown (a partition): z_C/J turns with the body by
        `angle` (rad, from the agent's own ω̂), the parameters keep what they learnt, and ω restarts
        from `omega` (rad/s) with no memory of its correlation with them."""
        c, s = math.cos(angle), math.sin(angle)
        x, P = self.x, self.P
        x[0], x[1] = c * x[0] - s * x[1], s * x[0] + c * x[1]
        for row in P:
            row[0], row[1] = c * row[0] - s * row[1], s * row[0] + c * row[1]
        P[0], P[1] = ([c * a - s * b for a, b in zip(P[0], P[1])],
                      [s * a + c * b for a, b in zip(P[0], P[1])])
        x[2] = omega
        for j in range(self.n):
            P[2][j] = P[j][2] = 0.0
        P[2][2] = 10.0 * self.r
        self._blk_t = self._blk_y = self._blk_ty = self._blk_rot = 0.0
        self._blk_n = 0
        self._blk_u = [0.0, 0.0, 0.0]

    @property
    def pending_s(self) -> float:
        """Time (s) from the state's instant to now: the part of the current block not yet run."""
        return self._blk_t

    @property
    def inv_inertia(self) -> float:
        return max(self.x[3], _X4_MIN)

    def _xi12(self) -> Vec2:
        return (self.x[0], self.x[1])

    @property
    def inertia_rel_std(self) -> float:
        """Relative standard deviation of Ĵ from the filter's covariance."""
        return math.sqrt(max(self.P[3][3], 0.0)) / self.inv_inertia

    @property
    def friction(self) -> float | None:
        """b̂ = β̂ Ĵ (N·m·s/rad) when the friction state is on."""
        return self.x[4] * self.inertia if self.n == 5 else None


class ThesisCoMObserver(_Recovery):
    """Eq. 5.10 with fixed gains k_e (`ke`) and k (`k`), backward Euler (thesis Fig. 5.13 set-up)."""

    def __init__(self, *, omega0: float, j_init: float, ke: float, k: float) -> None:
        self.ke = ke
        self.k = k
        self.xi = [0.0, 0.0, omega0, 1.0 / (k * j_init)]
        self.elapsed = 0.0
        self._y = omega0

    def step(self, y_meas: float | None, y_rot: float, u: tuple[float, float, float],
             dt: float) -> None:
        """One tick, as the thesis's fixed-step integration: latest y, then a backward Euler step."""
        if y_meas is not None:
            self._y = y_meas
        self.predict(y_rot, u, dt)

    def predict(self, y_rot: float, u: tuple[float, float, float], dt: float) -> None:
        """ξ(t+dt) from (I - dt A) ξ(t+dt) = ξ(t) + dt B (backward Euler of eq. 5.10)."""
        u1, u2, u3 = u
        y, ke, k = self._y, self.ke, self.k
        A = [[0.0, -y, -u2, 0.0],
             [y, 0.0, u1, 0.0],
             [u2, -u1, -ke, k * u3],
             [0.0, 0.0, -k * u3, 0.0]]
        B = [u2 * y, -u1 * y, ke * y, k * u3 * y]
        M = [[(1.0 if i == j else 0.0) - dt * A[i][j] for j in range(4)] for i in range(4)]
        rhs = [self.xi[i] + dt * B[i] for i in range(4)]
        self.xi = _solve4(M, rhs)
        if self.xi[3] * self.k < _X4_MIN:
            self.xi[3] = _X4_MIN / self.k
        self.elapsed += dt

    pending_s = 0.0  # integrates every tick

    @property
    def inv_inertia(self) -> float:
        return max(self.k * self.xi[3], _X4_MIN)

    def _xi12(self) -> Vec2:
        return (self.xi[0], self.xi[1])

    @property
    def inertia_rel_std(self) -> float:
        return 0.0  # fixed-gain observer: no uncertainty estimate

    friction = None


def _solve4(M: list[list[float]], b: list[float]) -> list[float]:
    """Gaussian elimination with partial pivoting for a 4×4 system."""
    n = 4
    a = [[*row[:], b[i]] for i, row in enumerate(M)]
    for col in range(n):
        piv = max(range(col, n), key=lambda r: abs(a[r][col]))
        a[col], a[piv] = a[piv], a[col]
        p = a[col][col]
        for r in range(col + 1, n):
            f = a[r][col] / p
            if f:
                for c in range(col, n + 1):
                    a[r][c] -= f * a[col][c]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (a[r][n] - sum(a[r][c] * x[c] for c in range(r + 1, n))) / a[r][r]
    return x
