"""Stage 9: the observer of the centre of mass z_C and the inertia J (thesis §5, eq. 5.10).

True system (docs/algorithm.md), with x1,2 = z_C (m, body offsets in the world frame), x3 = ω
(rad/s), x4 = 1/J (1/(kg·m²)), inputs u1,2 = f̃ (N), u3 = η̃ (N·m):
`ẋ1 = -x2 x3, ẋ2 = x1 x3, ẋ3 = x4 (x1 u2 - x2 u1) + x4 u3, ẋ4 = 0, y = x3`.
In ξ = (x1 x4, x2 x4, x3, x4) and with the measured y in place of x3 in the rotation, the model is
linear in ξ with time-varying coefficients:

    ξ̇ = A(y, u) ξ,   A = [[0, -y, 0, 0], [y, 0, 0, 0], [u2, -u1, 0, u3], [0, 0, 0, 0]],   y = ξ3.

* `KalmanCoMObserver` (default): the thesis's observer corrects every state in proportion to the
  output error y - ξ̂3 with fixed gains (u2, -u1, k_e, k u3); here the same structure gets its gains
  from a Kalman filter on this linear model, so they are large while the estimates are uncertain and
  shrink as information accumulates (least-squares averaging of the noise). It runs on blocks of
  `period_s` (`obs_period_s`, 40 ms = 20 ticks at 500 Hz): the inputs u and the rotation rate are
  averaged over the block and the block's ω measurements enter as one averaged measurement
  (variance R/count) at their mean time — the parameters change on a scale of seconds, so this
  loses nothing, and the filter's matrices are touched once per block instead of every tick.

  State ξ = (ξ1, ξ2, ξ3, ξ4) = (z_Cx/J, z_Cy/J, ω, 1/J); units 1/(kg·m), 1/(kg·m), rad/s,
  1/(kg·m²). Prior ξ(0) = (0, 0, ω̂0, 1/j_init), P(0) = diag(100, 100, σ², 100) (diffuse:
  |z_C|/J and 1/J up to ~10).

  Transition over a step of Δ (s) with the block's mean rate y and inputs u held (`predict`): the
  exact F = exp(A Δ) of that held model (`_transition`),

      F = [[ c,                  -s,                  0, 0    ],      c = cos(y Δ), s = sin(y Δ)
           [ s,                   c,                  0, 0    ],      C = ∫₀^Δ cos(y τ) dτ = s/y
           [ u2 C - u1 D,       -u1 C - u2 D,         1, u3 Δ ],      D = ∫₀^Δ sin(y τ) dτ
           [ 0,                   0,                  0, 1    ]]          = (1 - c)/y

  (rows 1-2 turn z_C/J with the body, row 3 integrates ω̇ = (z_C × f̃ + η̃)/J over the turn); in
  units, F's row 3 maps ξ1,2 (1/(kg·m)) and ξ4 (1/(kg·m²)) to rad/s through N·s and N·m·s. The
  rotation must be exact, not the expansion I + A Δ + (A Δ)²/2 (c = 1 - y²Δ²/2, s = y Δ): that
  turns ẑ_C by y Δ + (y Δ)³/6 per step, ω³Δ²/6 too fast (4 µrad/s at 0.4 rad/s in 20 ms steps,
  7e-5 rad/s at 1 rad/s), and once the filter is confident (its P of ξ1,2 small, no process
  noise on the parameters) nothing pulls the estimate back: ẑ_C's error grew by 0.8 µm/s on a
  steady turn at 0.4 rad/s (|z_C| 18 cm), 30 µm a minute.
  Process noise Q = diag(0, 0, q Δ, 0): only ω is driven (q = `obs_omega_q`, rad²/s³, which covers
  the input errors); the parameters are constants. P ← F P Fᵀ + Q.

  Measurement (`correct`): y = H ξ + v with H = [0, 0, 1, 0], y the block's mean per-edge ω
  sample (rad/s, stage 6 before the tracker), R = σ²/count with σ = `obs_meas_std` (rad/s).
  K = P Hᵀ / (H P Hᵀ + R), ξ ← ξ + K (y - ξ3), P ← P - K H P.

  With friction (`friction = "on"`, docs/friction.md): J ω̇ = τ_C - b ω - K_ω s(ω),
  s(ω) = tanh(ω/ω_s), adds ξ5 = b/J (1/s) and ξ6 = K_ω/J (rad/s²), constants, to the state;
  ξ̇3 gains -ξ5 ω̄ - ξ6 s(ω̄) with ω̄ = ξ̂3 taken as known over each step (pseudo-linear), i.e.
  F[3,5] = -ω̄ Δ, F[3,6] = -s(ω̄) Δ. b = ξ̂5/ξ̂4 (N·m·s/rad), K_ω = ξ̂6/ξ̂4 (N·m).
* `ThesisCoMObserver` (preset "thesis"): eq. 5.10 in ξ = (x1 x4, x2 x4, x3, x4/k) with fixed k_e
  and k, integrated by backward Euler as in the thesis's Simulink set-up. Its Lyapunov function
  V = ½‖e‖² has V̇ = -k_e e3² exactly.

Both recover **J = 1/x̂4 and z_C = (ξ̂1, ξ̂2)/x̂4** — the thesis's (ξ̂1/ξ̂4, ξ̂2/ξ̂4) is off by k.
"""

from __future__ import annotations

import math

from agents.estimator.config import EstimatorConfig
from agents.estimator.planar import Vec2

_X4_MIN = 1e-3  # 1/J floor: keeps the recovery finite (J ≤ 1000 kg·m²)


class CoMObserver:
    """The interface of both observers, and the recovery J = 1/x̂4, z_C = (ξ̂1, ξ̂2)/x̂4 (the
    corrected one) they share. `elapsed` is the time (s) the observer has integrated."""

    elapsed: float

    def step(self, y_meas: float | None, y_rot: float, u: tuple[float, float, float],
             dt: float) -> None:
        """One tick of dt (s): ω measured at its start (rad/s, or None), the filtered ω̂ at its
        end for the rotation (rad/s), and the inputs u = (f̃x N, f̃y N, η̃ N·m) held over it."""
        raise NotImplementedError

    def bridge_gap(self, angle: float, omega: float) -> None:
        """Cross a stretch of unknown inputs during which the body turned by `angle` (rad) and
        ends turning at `omega` (rad/s). The fixed-gain observer has nothing to restart."""

    @property
    def pending_s(self) -> float:
        """Time (s) from the state's instant to now: the part of an open block not yet run."""
        return 0.0

    @property
    def inertia_rel_std(self) -> float:
        """Relative standard deviation of Ĵ; 0 for an observer without an uncertainty estimate."""
        return 0.0

    @property
    def inv_inertia(self) -> float:
        raise NotImplementedError

    def rot_friction(self, report_frac: float) -> tuple[float | None, float | None]:
        """(b̂ N·m·s/rad, K̂_ω N·m) of J ω̇ = τ_C - b ω - K_ω s(ω), each None while not
        identifiable (docs/friction.md) or not modelled."""
        return None, None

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


def new_observer(cfg: EstimatorConfig, omega0: float) -> CoMObserver:
    """The observer `cfg.observer`, started at ω = omega0 (rad/s); the Kalman one with the
    rotational friction states when `cfg.friction` is "on" (docs/friction.md)."""
    if cfg.observer == "kalman":
        return KalmanCoMObserver(omega0=omega0, j_init=cfg.j_init, meas_std=cfg.obs_meas_std,
                                 omega_q=cfg.obs_omega_q, period_s=cfg.obs_period_s,
                                 friction=cfg.friction == "on", w_smooth=cfg.friction_w_smooth)
    return ThesisCoMObserver(omega0=omega0, j_init=cfg.j_init, ke=cfg.observer_ke,
                             k=cfg.observer_k)


def _transition(y: float, u1: float, u2: float, dt: float) -> tuple[float, float, float, float]:
    """The exact rotation and input-coupling entries of F = exp(A Δ) over dt = Δ (s) at the rate y
    (rad/s) with the force u = (u1, u2) (N) held (module docstring): (c, s, F[3,1], F[3,2]) with
    c = cos(y Δ), s = sin(y Δ), F[3,1] = u2 C - u1 D, F[3,2] = -u1 C - u2 D, C = ∫₀^Δ cos(y τ) dτ
    and D = ∫₀^Δ sin(y τ) dτ (s); F[3,·] in rad/s per 1/(kg·m)."""
    phi = y * dt
    c, s = math.cos(phi), math.sin(phi)
    if abs(phi) < 1e-4:  # the series, where s/y and (1 - c)/y would lose digits
        big_c = dt * (1.0 - phi * phi / 6.0)
        big_d = 0.5 * dt * phi * (1.0 - phi * phi / 12.0)
    else:
        half = math.sin(0.5 * phi)
        big_c = s / y
        big_d = 2.0 * half * half / y
    return c, s, u2 * big_c - u1 * big_d, -u1 * big_c - u2 * big_d


class KalmanCoMObserver(CoMObserver):
    """Kalman-gain version of eq. 5.10 (F, H, Q above). Units: ξ1,2 in 1/(kg·m), ξ3 rad/s,
    ξ4 1/(kg·m²)."""

    def __init__(self, *, omega0: float, j_init: float, meas_std: float, omega_q: float,
                 period_s: float, friction: bool = False, w_smooth: float = 0.01) -> None:
        self.period_s = period_s
        self._blk_t = self._blk_y = self._blk_ty = self._blk_rot = 0.0
        self._blk_n = 0
        self._blk_u = [0.0, 0.0, 0.0]
        # With friction: ξ5 = b/J (1/s), ξ6 = K_ω/J (rad/s²), diffuse priors around 0.
        self.friction = friction
        self.w_smooth = w_smooth
        self.p = 6 if friction else 4
        self.x = [0.0, 0.0, omega0, 1.0 / j_init] + ([0.0, 0.0] if friction else [])
        p0 = [100.0, 100.0, meas_std * meas_std, 100.0] + ([100.0, 100.0] if friction else [])
        n = self.p
        self.P = [[p0[i] if i == j else 0.0 for j in range(n)] for i in range(n)]
        self.r = meas_std * meas_std
        self.omega_q = omega_q
        self.elapsed = 0.0
        self._prev_rot: float | None = None  # the rate passed with the previous tick (rad/s)
        # Excitation scales for the friction report: Σ ω² dt, Σ τ̂_C² dt (N·m)², Σ dt.
        self._sum_w2 = self._sum_tau2 = self._sum_t = 0.0
        # rot_friction of (elapsed, report_frac): the state moves once per fed block, the
        # estimate is read every tick
        self._fric_cache: tuple[float, float, tuple[float | None, float | None]] = (
            -1.0, -1.0, (None, None))

    def step(self, y_meas: float | None, y_rot: float, u: tuple[float, float, float],
             dt: float) -> None:
        """One tick into the open block; at the block's end: predict to the mean time of its ω
        measurements, correct with their mean, predict to the block's end (or only predict).

        The block turns ẑ_C/J by its ticks' turns, each the trapezoid of the rates at the tick's
        two ends (the previous tick's y_rot and this one's, rad/s). With the end rate alone the
        turn is that of half a tick later whenever ω changes; the filter fits ẑ_C's angle to
        that timing, an error |z_C| ω · 1 ms along the turn that, once confident, it keeps (line4
        closed loop, 0.4 rad/s: ẑ_C 57 µm off at the take-over with the end rate, 40 µm with
        the trapezoid)."""
        if y_meas is not None:
            self._blk_y += y_meas
            self._blk_ty += self._blk_t
            self._blk_n += 1
        bu = self._blk_u
        bu[0] += u[0] * dt
        bu[1] += u[1] * dt
        bu[2] += u[2] * dt
        prev = self._prev_rot if self._prev_rot is not None else y_rot
        self._prev_rot = y_rot
        self._blk_rot += 0.5 * (prev + y_rot) * dt  # the tick's turn: trapezoid of its ends' rates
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

    def correct(self, y_meas: float, r: float) -> None:
        """Measurement update with H = [0, 0, 1, 0]: ω measured (rad/s) at the state's time, of
        variance r ((rad/s)²)."""
        P, x, n = self.P, self.x, self.p
        s = P[2][2] + r
        nu = y_meas - x[2]
        k = [P[i][2] / s for i in range(n)]
        p2 = list(P[2])
        for i in range(n):
            x[i] += k[i] * nu
            ki = k[i]
            row = P[i]
            for j in range(n):
                row[j] -= ki * p2[j]

    def predict(self, y_rot: float, u: tuple[float, float, float], dt: float) -> None:
        """ξ ← F ξ, P ← F P Fᵀ + Q over dt (s), with ω = y_rot in the rotation and the inputs
        u = (f̃x, f̃y, η̃) held over the interval (zero-order hold). With friction, row 3 also
        has -ω̄ Δ and -s(ω̄) Δ in the columns of ξ5 = b/J and ξ6 = K_ω/J, ω̄ = ξ̂3 (pseudo-linear:
        the rate is the filter's own, delay-free estimate; docs/friction.md)."""
        if self.friction:
            self._predict_friction(y_rot, u, dt)
            return
        u1, u2, u3 = u
        c, sn, p20, p21 = _transition(y_rot, u1, u2, dt)
        p23 = u3 * dt
        x = self.x
        x0, x1 = x[0], x[1]
        x[2] += p20 * x0 + p21 * x1 + p23 * x[3]
        x[0] = c * x0 - sn * x1
        x[1] = sn * x0 + c * x1
        # P ← F P Fᵀ with the structured F: rows first (F P), then columns ((F P) Fᵀ).
        P = self.P
        r0, r1, r2, r3 = P[0], P[1], P[2], P[3]
        new2 = [p20 * a + p21 * b + d + p23 * e for a, b, d, e in zip(r0, r1, r2, r3)]
        P[0] = [c * a - sn * b for a, b in zip(r0, r1)]
        P[1] = [sn * a + c * b for a, b in zip(r0, r1)]
        P[2] = new2
        for row in P:
            a, b = row[0], row[1]
            row[0] = c * a - sn * b
            row[1] = sn * a + c * b
            row[2] = p20 * a + p21 * b + row[2] + p23 * row[3]
        P[2][2] += self.omega_q * dt
        self.elapsed += dt

    def _predict_friction(self, y_rot: float, u: tuple[float, float, float], dt: float) -> None:
        """`predict` for the 6-state model ξ = (z_C/J, ω, 1/J, b/J, K_ω/J):
        ω̇ = ξ1 u2 - ξ2 u1 + ξ4 u3 - ξ5 ω - ξ6 s(ω), s(ω) = tanh(ω/ω_s) (rad/s²)."""
        u1, u2, u3 = u
        c, sn, p20, p21 = _transition(y_rot, u1, u2, dt)
        x = self.x
        w = x[2]
        p23 = u3 * dt
        p24 = -w * dt
        p25 = -math.tanh(w / self.w_smooth) * dt
        x0, x1 = x[0], x[1]
        if dt > 0.0 and x[3] > _X4_MIN:
            tau = (x0 * u2 - x1 * u1) / x[3] + u3
            self._sum_tau2 += tau * tau * dt
            self._sum_w2 += w * w * dt
            self._sum_t += dt
        x[2] += p20 * x0 + p21 * x1 + p23 * x[3] + p24 * x[4] + p25 * x[5]
        x[0] = c * x0 - sn * x1
        x[1] = sn * x0 + c * x1
        P = self.P
        r0, r1, r2, r3, r4, r5 = P
        new2 = [p20 * a + p21 * b + d + p23 * e + p24 * g + p25 * q
                for a, b, d, e, g, q in zip(r0, r1, r2, r3, r4, r5)]
        P[0] = [c * a - sn * b for a, b in zip(r0, r1)]
        P[1] = [sn * a + c * b for a, b in zip(r0, r1)]
        P[2] = new2
        for row in P:
            a, b = row[0], row[1]
            row[0] = c * a - sn * b
            row[1] = sn * a + c * b
            row[2] = p20 * a + p21 * b + row[2] + p23 * row[3] + p24 * row[4] + p25 * row[5]
        P[2][2] += self.omega_q * dt
        self.elapsed += dt

    def rot_friction(self, report_frac: float) -> tuple[float | None, float | None]:
        """(b̂ = ξ̂5/ξ̂4 N·m·s/rad, K̂_ω = ξ̂6/ξ̂4 N·m), each reported once identifiable: its
        standard deviation (delta method on P), times the rms rate for b, is at most
        `report_frac` of the rms torque about C applied so far (docs/friction.md)."""
        if not self.friction or self._sum_t <= 0.0:
            return None, None
        cache = self._fric_cache
        if cache[0] == self.elapsed and cache[1] == report_frac:
            return cache[2]
        x, P = self.x, self.P
        inv_j = self.inv_inertia
        tau_rms = math.sqrt(self._sum_tau2 / self._sum_t)
        w_rms = math.sqrt(self._sum_w2 / self._sum_t)
        out: list[float | None] = []
        for idx, scale in ((4, w_rms), (5, 1.0)):
            value = x[idx] / inv_j
            # var(ξi/ξ4) ≈ (P_ii - 2 v P_i4 + v² P_44) / ξ4²
            var = (P[idx][idx] - 2.0 * value * P[idx][3] + value * value * P[3][3]) / (inv_j * inv_j)
            std = math.sqrt(max(var, 0.0))
            out.append(value if std * scale <= report_frac * tau_rms else None)
        result = (out[0], out[1])
        self._fric_cache = (self.elapsed, report_frac, result)
        return result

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
        self._prev_rot = None
        for j in range(self.p):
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


class ThesisCoMObserver(CoMObserver):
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

    @property
    def inv_inertia(self) -> float:
        return max(self.k * self.xi[3], _X4_MIN)

    def _xi12(self) -> Vec2:
        return (self.xi[0], self.xi[1])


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
