"""Stage 11: the mass from `m v̇_C = f̃` (+ friction), without differentiating v̂_C.

* `FilteredMassRegression` (default). With forces held over each tick, the exact discrete relation
  is `m (v_C(k+1) - v_C(k)) = Ts f̃(k)`. Both sides pass through the same first-order low-pass
  filter (time constant `tau_s`), which commutes with the difference, so
  `Δv_f(k) = (Ts/m) f̃_f(k)` still holds exactly while the velocity noise is attenuated (docs/algorithm.md
  stage 11: "pass both sides through the same low-pass filter, then RLS"). Least squares for
  θ = (1/m [, β_v/m [, K/m]]) with the noise on the velocity side only, so the estimate is not biased
  towards zero by the noise. Friction terms (experimental, `mass_friction`; docs/algorithm.md,
  friction): `m v̇_C = f̃ + β_v v_C - K v_C/‖v_C‖` (viscous β_v ≤ 0, isotropic Coulomb K ≥ 0).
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


def new_mass_regression(cfg: EstimatorConfig, n_agents: int) -> MassRegression:
    """The regression `cfg.mass_method` for a team of n_agents."""
    if cfg.mass_method == "filtered":
        return FilteredMassRegression(tau_s=cfg.mass_filter_tau_s, friction=cfg.mass_friction,
                                      period_s=cfg.mass_period_s)
    return DifferencedMassRegression(n_agents=n_agents)


class FilteredMassRegression(MassRegression):
    """The filtered regression, run on blocks of `period_s` (`mass_period_s`, 20 ms; the sums over
    a block are exact: Δv over the block = (1/m) ∫ f̃ dt), so its cost per tick is a few
    additions. friction: "none", or (experimental) "viscous" | "coulomb"."""

    def __init__(self, *, tau_s: float, friction: str, period_s: float) -> None:
        self.tau_s = tau_s
        self.p = {"none": 1, "viscous": 2, "coulomb": 3}[friction]
        self.period_s = period_s
        self._v_start: Vec2 | None = None
        self._v_prev: Vec2 = (0.0, 0.0)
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
        self.theta = _solve_small(N, b)

    @property
    def mass(self) -> float | None:
        if not self.theta or self.theta[0] <= 0.0:
            return None
        return 1.0 / self.theta[0]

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
