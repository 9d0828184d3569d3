"""Stage 11: the mass from `m v̇_C = f̃` (+ friction), without differentiating v̂_C.

* `FilteredMassRegression` (default). With forces held over each tick, the exact discrete relation
  is `m (v_C(k+1) - v_C(k)) = Ts f̃(k)`. Both sides pass through the same first-order low-pass
  filter (time constant `tau_s`), which commutes with the difference, so
  `Δv_f(k) = (Ts/m) f̃_f(k)` still holds exactly while the velocity noise is attenuated (docs/algorithm.md
  stage 11: "pass both sides through the same low-pass filter, then RLS"). Least squares for
  θ = (1/m [, β_v/m [, K/m]]) with the noise on the velocity side only, so the estimate is not biased
  towards zero by the noise. Friction terms (`friction = "on"`, docs/friction.md; or the older
  experimental `mass_friction`): `m v̇_C = f̃ + β_v v_C - K s(v_C)` (viscous β_v = -β ≤ 0,
  isotropic Coulomb K ≥ 0; s the smooth sign tanh(‖v‖/v_s) v/‖v‖, or v/‖v‖ with mass_friction).
* `DifferencedMassRegression` (preset "thesis", eqs. 5.16-5.17): `v_C(t) = θ1 v_C(t-1) +
  θ2 f_mean(t-1)`, RLS with S(0) = I, m = n Ts / θ2. Kept for comparison: under velocity noise the
  regressor v_C(t-1) is noisy and m comes out badly biased.
"""

from __future__ import annotations

import math

from agents.estimator.config import EstimatorConfig
from agents.estimator.planar import Vec2


class MassRegression:
    """The interface of both regressions: fed v̂_C and f̃ once per tick, `mass` (kg) once known;
    `elapsed` is the time (s) the regression has run."""

    elapsed: float

    def update(self, v_c: Vec2, f_total: Vec2, dt: float) -> None:
        """Feed v̂_C(k) (m/s) and f̃(k) (N); dt = t_k - t_(k-1) (s)."""
        raise NotImplementedError

    def restart_block(self) -> None:
        """Forget what is open since the last exact sum (inputs unknown, e.g. a partition); the
        differenced regression has nothing open."""

    @property
    def mass(self) -> float | None:
        raise NotImplementedError

    def lin_friction(self, report_frac: float) -> tuple[float | None, float | None]:
        """(β̂ N·s/m, K̂_c N) of m v̇_C = f̃ - β v_C - K_c s(v_C), each None while not identifiable
        (docs/friction.md) or not modelled."""
        return None, None


def new_mass_regression(cfg: EstimatorConfig, n_agents: int) -> MassRegression:
    """The regression `cfg.mass_method` for a team of n_agents."""
    if cfg.mass_method == "filtered":
        if cfg.friction == "on":  # viscous + smooth Coulomb (docs/friction.md)
            return FilteredMassRegression(tau_s=cfg.mass_filter_tau_s, friction="coulomb",
                                          period_s=cfg.mass_period_s,
                                          v_smooth=cfg.friction_v_smooth)
        return FilteredMassRegression(tau_s=cfg.mass_filter_tau_s, friction=cfg.mass_friction,
                                      period_s=cfg.mass_period_s)
    return DifferencedMassRegression(n_agents=n_agents)


class FilteredMassRegression(MassRegression):
    """The filtered regression, run on blocks of `period_s` (`mass_period_s`, 20 ms; the sums over
    a block are exact: Δv over the block = (1/m) ∫ f̃ dt), so its cost per tick is a few
    additions. friction: "none", "viscous" | "coulomb"; with v_smooth > 0 (m/s) the Coulomb
    regressor is the smooth sign -s(v_C) = -tanh(‖v_C‖/v_s) v_C/‖v_C‖, else the sign
    -v_C/‖v_C‖ above 1 mm/s. θ = (1/m, β_v/m, K_c/m) with β_v = -β (docs/friction.md)."""

    def __init__(self, *, tau_s: float, friction: str, period_s: float,
                 v_smooth: float = 0.0) -> None:
        self.tau_s = tau_s
        self.v_smooth = v_smooth
        # Excitation scales for the friction report: Σ ‖f̄‖² T (N²·s), Σ ‖v̄‖² T (m²/s), Σ T.
        self._sum_f2 = self._sum_v2 = self._sum_t = 0.0
        self._fric_cache: tuple[int, float, tuple[float | None, float | None]] = (
            -1, 0.0, (None, None))
        self.p = {"none": 1, "viscous": 2, "coulomb": 3}[friction]
        self.period_s = period_s
        self._v_start: Vec2 | None = None
        self._v_prev: Vec2 = (0.0, 0.0)
        self._s_prev: Vec2 = (0.0, 0.0)  # s(v̂_C) at _v_prev: each tick's is the next one's start
        self._f_prev: Vec2 = (0.0, 0.0)
        self._block = [[0.0] * self.p for _ in range(2)]  # ∫ regressors dt over the block
        self._block_t = 0.0
        self._af = [0.0, 0.0]
        self._phif = [[0.0] * self.p for _ in range(2)]
        self._N = [[0.0] * self.p for _ in range(self.p)]
        self._b = [0.0] * self.p
        self._aa = 0.0
        self._count = 0
        self.elapsed = 0.0
        self.theta: list[float] | None = None

    def update(self, v_c: Vec2, f_total: Vec2, dt: float) -> None:
        if self._v_start is None:
            self._v_start = self._v_prev = v_c
            self._f_prev = f_total
            if self.v_smooth > 0.0:
                self._s_prev = _smooth_sign(v_c, self.v_smooth)
            return
        if dt <= 0:
            return
        # Over [t_(k-1), t_k] the force f̃(k-1) was held; v is integrated by the trapezoid rule.
        f, vp = self._f_prev, self._v_prev
        blk = self._block
        blk[0][0] += dt * f[0]
        blk[1][0] += dt * f[1]
        if self.p >= 2:
            blk[0][1] += 0.5 * dt * (vp[0] + v_c[0])
            blk[1][1] += 0.5 * dt * (vp[1] + v_c[1])
        if self.p >= 3:
            if self.v_smooth > 0.0:
                # The trapezoid rule here too: s(v) turns within a few ticks near v = 0, where a
                # rectangle's error is first order in Ts and biased with the acceleration.
                (s0x, s0y), (s1x, s1y) = self._s_prev, _smooth_sign(v_c, self.v_smooth)
                self._s_prev = (s1x, s1y)
                blk[0][2] -= 0.5 * dt * (s0x + s1x)
                blk[1][2] -= 0.5 * dt * (s0y + s1y)
            else:
                speed = math.hypot(vp[0], vp[1])
                if speed > 1e-3:
                    blk[0][2] -= dt * vp[0] / speed
                    blk[1][2] -= dt * vp[1] / speed
        self._block_t += dt
        self._v_prev, self._f_prev = v_c, f_total
        if self._block_t >= self.period_s * (1.0 - 1e-9):
            self._close_block(v_c)

    def restart_block(self) -> None:
        """Forget the open block (its inputs are unknown, e.g. a partition). The filtered relation
        Δv_f = (1/m) f̃_f holds on any subset of blocks, so the regression carries on."""
        self._v_start = None
        self._block_t = 0.0
        for row in self._block:
            for j in range(self.p):
                row[j] = 0.0

    def _close_block(self, v_end: Vec2) -> None:
        T = self._block_t
        alpha = math.exp(-T / self.tau_s)
        N, b = self._N, self._b
        v0 = self._v_start or v_end
        if self.p >= 2 and T > 0.0:
            blk = self._block
            self._sum_f2 += (blk[0][0] * blk[0][0] + blk[1][0] * blk[1][0]) / T
            self._sum_v2 += (blk[0][1] * blk[0][1] + blk[1][1] * blk[1][1]) / T
            self._sum_t += T
        for c in (0, 1):
            a = v_end[c] - v0[c]
            af = self._af[c] = alpha * self._af[c] + (1.0 - alpha) * a
            phi = self._phif[c]
            raw = self._block[c]
            for j in range(self.p):
                phi[j] = alpha * phi[j] + (1.0 - alpha) * raw[j]
                raw[j] = 0.0
            for i in range(self.p):
                b[i] += phi[i] * af
                row = N[i]
                for j in range(self.p):
                    row[j] += phi[i] * phi[j]
            self._aa += af * af
        self._count += 2
        self.elapsed += T
        self._block_t = 0.0
        self._v_start = v_end
        if self.p == 1:
            self.theta = _solve_small(N, b)
        else:  # a relative ridge of 1e-9 on the friction unknowns: a motion that cannot tell
            # them apart (constant speed) leaves 1/m determined instead of N singular
            Nr = [row[:] for row in N]
            for j in range(1, self.p):
                Nr[j][j] *= 1.0 + 1e-9
            self.theta = _solve_small(Nr, b)

    @property
    def mass(self) -> float | None:
        if not self.theta or self.theta[0] <= 0.0:
            return None
        return 1.0 / self.theta[0]

    def lin_friction(self, report_frac: float) -> tuple[float | None, float | None]:
        """(β̂ = -θ̂1/θ̂0 N·s/m, K̂_c = θ̂2/θ̂0 N) — None for a term not modelled, or while not
        identifiable: its standard error (residual variance × N⁻¹, delta method), times the rms
        of v̄_C for β, is above `report_frac` of the rms of f̄ (block means; docs/friction.md)."""
        th = self.theta
        if th is None or self.p < 2 or th[0] <= 0.0 or self._count <= self.p or self._sum_t <= 0:
            return None, None
        if self._fric_cache[0] == self._count and self._fric_cache[1] == report_frac:
            return self._fric_cache[2]
        N, b = self._N, self._b
        rss = max(self._aa - sum(t * bi for t, bi in zip(th, b)), 0.0)
        sigma2 = rss / (self._count - self.p)
        cols: list[list[float]] = []
        for j in range(self.p):
            e = [0.0] * self.p
            e[j] = 1.0
            sol = _solve_small(N, e)
            if sol is None:
                return None, None
            cols.append(sol)
        f_rms = math.sqrt(self._sum_f2 / self._sum_t)
        v_rms = math.sqrt(self._sum_v2 / self._sum_t)
        out: list[float | None] = []
        for idx, sign, scale in ((1, -1.0, v_rms), (2, 1.0, 1.0)):
            if idx >= self.p:
                out.append(None)
                continue
            value = th[idx] / th[0]
            # var(θi/θ0) ≈ (C_ii - 2 v C_i0 + v² C_00) / θ0², C = σ² N⁻¹
            var = sigma2 * (cols[idx][idx] - 2.0 * value * cols[idx][0]
                            + value * value * cols[0][0]) / (th[0] * th[0])
            std = math.sqrt(max(var, 0.0))
            out.append(sign * value if std * scale <= report_frac * f_rms else None)
        result = (out[0], out[1])
        self._fric_cache = (self._count, report_frac, result)
        return result

    @property
    def mass_rel_std(self) -> float | None:
        """Relative standard error of m̂ from the regression residuals."""
        if self.theta is None or self._count <= self.p or self.theta[0] <= 0.0:
            return None
        N, b = self._N, self._b
        rss = max(self._aa - sum(t * bi for t, bi in zip(self.theta, b)), 0.0)
        sigma2 = rss / (self._count - self.p)
        inv00 = _inverse_diag0(N)
        if inv00 is None:
            return None
        return math.sqrt(sigma2 * inv00) / self.theta[0]


def _smooth_sign(v: Vec2, v_smooth: float) -> Vec2:
    """s(v) = tanh(‖v‖/v_s) v/‖v‖ (dimensionless; docs/friction.md), 0 at rest."""
    speed = math.hypot(v[0], v[1])
    if speed <= 0.0:
        return 0.0, 0.0
    g = math.tanh(speed / v_smooth) / speed
    return g * v[0], g * v[1]


class DifferencedMassRegression(MassRegression):
    """The thesis's differenced regression (eq. 5.16) by RLS (eq. 5.17), x and y stacked."""

    def __init__(self, *, n_agents: int) -> None:
        self.n = n_agents
        self._theta = [1.0, 0.0]
        self._S = [[1.0, 0.0], [0.0, 1.0]]
        self._prev: tuple[Vec2, Vec2] | None = None
        self.elapsed = 0.0

    def update(self, v_c: Vec2, f_total: Vec2, dt: float) -> None:
        f_mean = (f_total[0] / self.n, f_total[1] / self.n)
        if self._prev is not None and dt > 0:
            v_prev, f_prev = self._prev
            for c in (0, 1):
                phi = (v_prev[c], f_prev[c])
                S = self._S
                S[0][0] += phi[0] * phi[0]
                S[0][1] += phi[0] * phi[1]
                S[1][0] += phi[1] * phi[0]
                S[1][1] += phi[1] * phi[1]
                e = v_c[c] - (phi[0] * self._theta[0] + phi[1] * self._theta[1])
                g = _solve_small(S, list(phi))
                if g is not None:
                    self._theta[0] += g[0] * e
                    self._theta[1] += g[1] * e
            self.elapsed += dt
            self._dt = dt
        self._prev = (v_c, f_mean)

    @property
    def mass(self) -> float | None:
        th2 = self._theta[1]
        if th2 <= 0.0 or self.elapsed == 0.0:
            return None
        return self.n * self._dt / th2


def _solve_small(N: list[list[float]], b: list[float]) -> list[float] | None:
    """Solve N θ = b for p ≤ 3 (Cramer's rule / explicit inverse); None if singular."""
    p = len(b)
    if p == 1:
        return [b[0] / N[0][0]] if N[0][0] > 0 else None
    if p == 2:
        det = N[0][0] * N[1][1] - N[0][1] * N[1][0]
        if det == 0.0:
            return None
        return [(b[0] * N[1][1] - b[1] * N[0][1]) / det, (N[0][0] * b[1] - N[1][0] * b[0]) / det]
    det = _det3(N)
    if det == 0.0:
        return None
    out = []
    for col in range(3):
        M = [row[:] for row in N]
        for r in range(3):
            M[r][col] = b[r]
        out.append(_det3(M) / det)
    return out


def _det3(M: list[list[float]]) -> float:
    return (M[0][0] * (M[1][1] * M[2][2] - M[1][2] * M[2][1])
            - M[0][1] * (M[1][0] * M[2][2] - M[1][2] * M[2][0])
            + M[0][2] * (M[1][0] * M[2][1] - M[1][1] * M[2][0]))


def _inverse_diag0(N: list[list[float]]) -> float | None:
    """(N⁻¹)₀₀ for p ≤ 3."""
    e0 = [1.0] + [0.0] * (len(N) - 1)
    sol = _solve_small(N, e0)
    return sol[0] if sol is not None and sol[0] > 0 else None
