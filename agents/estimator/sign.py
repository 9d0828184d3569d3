"""Stage 3b: the sign of d_ij, i.e. the sense of rotation (docs/algorithm.md, stage 3b).

Velocities at one instant cannot tell (ω, z_ij) from (-ω, -z_ij); only the sense in which the edge
direction y_ij turns over time can, and sign(d_ij) = -sign(ω). Both trackers return sign(ω) as
+1, -1, or 0 while unknown, and set `flipped` on the sample where it changes.
"""

from __future__ import annotations

import math

from agents.estimator.distance import EdgeSample
from agents.estimator.lowpass import LowPassGain


class TurnRateSign:
    """sign(ω) = sign of the low-passed turn rate dφ/dt of the edge direction.

    The rate r is an exponential average (time constant `tau_s`) of dφ/dt. Its noise is estimated
    from the data alone — the second difference of φ has variance 6σ_φ² for white direction noise,
    whatever the sign — so a wrong sign cannot inflate its own threshold. A sign is taken (or
    flipped) when r, with that sign, exceeds both `rate_min` (rad/s) and five times its noise
    level √2·σ_φ/τ.
    """

    __slots__ = ("_d2_var", "_gain", "_noise_gain", "_prev_dphi", "_warm", "flipped", "rate",
                 "rate_min", "sign", "tau_s")

    def __init__(self, *, tau_s: float, rate_min: float) -> None:
        self.tau_s = tau_s
        self.rate_min = rate_min
        self.rate = 0.0
        self.sign = 0
        self.flipped = False
        self._warm = 0.0
        self._prev_dphi: float | None = None
        self._d2_var = 0.0
        self._gain = LowPassGain(tau_s)
        self._noise_gain = LowPassGain(5.0 * tau_s)

    def update(self, sample: EdgeSample, abs_d: float | None) -> int:
        self.flipped = False
        dt = sample.dt
        if not sample.continuous or dt <= 0:
            self._warm = 0.0
            self._prev_dphi = None
            self.rate = 0.0
            return self.sign
        dphi = sample.dphi
        if self._prev_dphi is not None:
            d2 = dphi - self._prev_dphi
            self._d2_var += self._noise_gain(dt) * (d2 * d2 - self._d2_var)
        self._prev_dphi = dphi
        rate = self.rate = self.rate + self._gain(dt) * (dphi / dt - self.rate)
        self._warm += dt
        if self._warm < 2.0 * self.tau_s:
            return self.sign
        sign = self.sign
        if sign != 0 and rate * sign > 0.0:
            return sign  # turning the way we think: nothing to decide
        # 5·√2·σ_φ/τ with σ_φ² = var(second difference)/6.
        threshold = 2.886751345948129 * math.sqrt(self._d2_var) / self.tau_s
        if threshold < self.rate_min:
            threshold = self.rate_min
        if (sign == 0 and abs(rate) > threshold) or rate * sign < -threshold:
            self.flipped = sign != 0
            self.sign = 1 if rate > 0 else -1
        return self.sign


class ComplementarySign:
    """The thesis's two complementary filters (eq. 4.6): ŷ₁' = +α ż + kp (y - ŷ₁),
    ŷ₂' = -α ż + kp (y - ŷ₂) with α = 1/|d̂|; the filter with the smaller low-passed squared
    tracking error tells sign(d) (filter 1: d > 0), hence sign(ω) = -sign(d)."""

    def __init__(self, *, kp: float, tau_s: float) -> None:
        self.kp = kp
        self.tau_s = tau_s
        self._y1: list[float] | None = None
        self._y2: list[float] | None = None
        self._e1 = self._e2 = 0.0
        self._prev_zdot: tuple[float, float] | None = None
        self.sign = 0
        self.flipped = False
        self._gain = LowPassGain(tau_s)

    def update(self, sample: EdgeSample, abs_d: float | None) -> int:
        self.flipped = False
        if self._y1 is None or self._y2 is None or not sample.continuous or not abs_d:
            self._y1 = list(sample.y)
            self._y2 = list(sample.y)
            self._prev_zdot = sample.zdot
            return self.sign
        alpha = 1.0 / abs_d
        u = self._prev_zdot or sample.zdot
        dt = sample.dt
        for c in (0, 1):
            self._y1[c] += dt * (alpha * u[c] + self.kp * (sample.y[c] - self._y1[c]))
            self._y2[c] += dt * (-alpha * u[c] + self.kp * (sample.y[c] - self._y2[c]))
        self._prev_zdot = sample.zdot
        e1 = (sample.y[0] - self._y1[0]) ** 2 + (sample.y[1] - self._y1[1]) ** 2
        e2 = (sample.y[0] - self._y2[0]) ** 2 + (sample.y[1] - self._y2[1]) ** 2
        g = self._gain(dt)
        self._e1 += g * (e1 - self._e1)
        self._e2 += g * (e2 - self._e2)
        if self._e1 == self._e2:
            return self.sign
        new = -1 if self._e1 < self._e2 else 1  # filter 1 better: d > 0, so ω < 0
        self.flipped = self.sign != 0 and new != self.sign
        self.sign = new
        return self.sign
