"""Stage 3: the length |d_ij| of an edge from the turning of its direction (docs/algorithm.md, stage 3).

Two estimators with the same duck-typed interface (`restart()`, `add(sample)`, `abs_d`, `ready`,
`std_error`):

* `ArcLengthFit` (default). The edge direction y_ij turns at the body's rate ω while the edge's end
  points separate at speed ‖ż_ij‖ = |ω|·|d_ij|, so its unwrapped angle φ against the arc length
  s = ∫‖ż_ij‖dt is a straight line of slope dφ/ds = ω/‖ż_ij‖ = -1/d_ij. Both φ and s are
  accumulated, never differenced, so velocity noise enters φ once (white, ~σ_v/‖ż‖ rad) instead of
  twice per sample as in the thesis's increments; the fit's error falls as 1/(angle turned).
  Least squares per segment of constant sign(ω) (a sign flip or a gap starts a new segment, with its
  own intercept); segments are pooled for the common |slope|.
* `IncrementRLS` (thesis, eqs. 4.3-4.4). `y(t) - y(t-1) = (Ts/d) ż(t-1)` per component, RLS for
  θ = Ts/d, `d = Ts/θ`, the two components averaged, saturated at ±d_max; ready once
  |d(t) - d(t-1)| < d_steady_tol for d_steady_samples samples, then frozen (thesis §4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agents.estimator.planar import Vec2


@dataclass(slots=True, init=False)  # a written __init__ compiles (see estimator/messages.py)
class EdgeSample:
    """One stage-1/2 sample of an edge, as the stage-3 estimators see it.

    dt: time since the previous sample (s); zdot: ż_ij (m/s); speed: ‖ż_ij‖; y: unit direction
    Q ż/‖ż‖; phi: unwrapped angle of y (rad); s: arc length ∫‖ż‖dt (m); dphi, ds: increments since
    the previous sample (valid only when `continuous`).
    """

    t: float
    dt: float
    zdot: Vec2
    speed: float
    y: Vec2
    phi: float
    s: float
    dphi: float
    ds: float
    continuous: bool

    def __init__(self, t: float, dt: float, zdot: Vec2, speed: float, y: Vec2, phi: float,
                 s: float, dphi: float, ds: float, continuous: bool) -> None:
        self.t = t
        self.dt = dt
        self.zdot = zdot
        self.speed = speed
        self.y = y
        self.phi = phi
        self.s = s
        self.dphi = dphi
        self.ds = ds
        self.continuous = continuous


class _Moments:
    """Running centred moments of (s, φ) for one fit segment (Welford's update)."""

    __slots__ = ("cpp", "csp", "css", "mp", "ms", "n")

    def __init__(self) -> None:
        self.n = 0
        self.ms = self.mp = 0.0
        self.css = self.csp = self.cpp = 0.0

    def add(self, s: float, p: float) -> None:
        self.n += 1
        ds = s - self.ms
        self.ms += ds / self.n
        dp = p - self.mp
        self.mp += dp / self.n
        self.css += ds * (s - self.ms)
        self.csp += ds * (p - self.mp)
        self.cpp += dp * (p - self.mp)

    def residual(self) -> float:
        return max(self.cpp - self.csp * self.csp / self.css, 0.0) if self.css > 0 else 0.0


class ArcLengthFit:
    """Least-squares fit of φ = φ0_g + κ_g s per segment g, |κ| pooled; |d| = 1/|κ|."""

    __slots__ = ("_csp_abs", "_css", "_dof", "_res", "_seg", "abs_d", "d_max", "min_samples",
                 "ready", "samples", "se_tol", "std_error")

    def __init__(self, *, min_samples: int, se_tol: float, d_max: float) -> None:
        self.min_samples = min_samples
        self.se_tol = se_tol
        self.d_max = d_max
        self._seg = _Moments()
        # Pooled statistics of closed, significant segments.
        self._csp_abs = 0.0
        self._css = 0.0
        self._res = 0.0
        self._dof = 0
        self.samples = 0
        self.abs_d: float | None = None
        self.std_error: float | None = None
        self.ready = False

    def restart(self) -> None:
        """Close the current segment (continuity lost or sign flipped)."""
        seg = self._seg
        if seg.n >= self.min_samples and seg.css > 0:
            kappa = seg.csp / seg.css
            se = math.sqrt(seg.residual() / max(seg.n - 2, 1) / seg.css)
            if abs(kappa) > 10.0 * se:
                self._csp_abs += abs(seg.csp)
                self._css += seg.css
                self._res += seg.residual()
                self._dof += seg.n - 2
        self._seg = _Moments()

    def add(self, sample: EdgeSample) -> None:
        seg = self._seg
        seg.add(sample.s, sample.phi)
        self.samples += 1
        if self.ready and self.samples & 7:
            return  # converged: |d| moves by parts per million; refresh it every 8th sample
        css = self._css + seg.css
        if css <= 0.0 or self._dof + seg.n < 3:
            return
        kappa = (self._csp_abs + abs(seg.csp)) / css
        if kappa <= 1.0 / self.d_max:
            self.abs_d = self.d_max
            return
        self.abs_d = 1.0 / kappa
        if self.ready:
            return  # the standard error only decides readiness
        dof = max(self._dof + seg.n - 2, 1)
        se_kappa = math.sqrt((self._res + seg.residual()) / dof / css)
        self.std_error = se_kappa / (kappa * kappa)
        if self.samples >= self.min_samples and self.std_error < self.se_tol:
            self.ready = True


class IncrementRLS:
    """The thesis's per-component RLS on direction increments (eqs. 4.3-4.4)."""

    def __init__(self, *, steady_tol: float, steady_samples: int, d_max: float,
                 min_samples: int) -> None:
        self.steady_tol = steady_tol
        self.steady_samples = steady_samples
        self.d_max = d_max
        self.min_samples = min_samples
        self._theta = [0.0, 0.0]
        self._S = [1e-9, 1e-9]
        self._prev: EdgeSample | None = None
        self._steady = 0
        self.samples = 0
        self.abs_d: float | None = None
        self.std_error: float | None = None
        self.ready = False

    def restart(self) -> None:
        self._prev = None

    def add(self, sample: EdgeSample) -> None:
        prev, self._prev = self._prev, sample
        if self.ready or prev is None or not sample.continuous:
            return
        d_comp = []
        for c in (0, 1):
            u = prev.zdot[c]
            h = sample.y[c] - prev.y[c]
            self._S[c] += u * u
            self._theta[c] += (u / self._S[c]) * (h - self._theta[c] * u)
            th = self._theta[c]
            d_comp.append(math.copysign(self.d_max, th) if abs(th) < sample.dt / self.d_max
                          else sample.dt / th)
        d = max(-self.d_max, min(self.d_max, 0.5 * (d_comp[0] + d_comp[1])))
        self.samples += 1
        if self.abs_d is not None and abs(abs(d) - self.abs_d) < self.steady_tol:
            self._steady += 1
        else:
            self._steady = 0
        self.abs_d = abs(d)
        if self._steady >= self.steady_samples and self.samples >= self.min_samples:
            self.ready = True
