"""First-order low-pass gains `g = 1 - exp(-dt/τ)`, cached for the (nearly always) constant dt.

Every smoother in the estimator is `x += g (input - x)`; computing the exponential once per
distinct dt instead of once per sample keeps them cheap at 500 Hz.
"""

from __future__ import annotations

import math


class LowPassGain:
    """`gain(dt)` for time constant `tau_s` (s)."""

    __slots__ = ("_dt", "_g", "tau_s")

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self._dt = -1.0
        self._g = 0.0

    def __call__(self, dt: float) -> float:
        if dt != self._dt:
            self._dt = dt
            self._g = 1.0 - math.exp(-dt / self.tau_s) if self.tau_s > 0 else 1.0
        return self._g
