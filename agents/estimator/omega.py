"""Stage 6: the angular rate from the edges, and its tracking filter.

Per edge, `ω = (Q z_ij)ᵀ ż_ij / ‖z_ij‖²` (docs/algorithm.md stage 6; the thesis's
`-(z_ijᵀ ż_ij⊥)/(z_ijᵀ z_ij)`), computed in `edge.py`; the agent averages its edges. The average
carries the velocity noise undiminished (σ ≈ √2 σ_v / ‖z_ij‖ per sample), so it is smoothed by an
α-β tracker (a steady-state Kalman filter for a constant-ω̇ model): no lag on ramps of ω, a lag of
about ω̈/ω_n² on curvature, noise reduced by about √(ω_n Ts).
"""

from __future__ import annotations

import math


class RateTracker:
    """α-β tracking filter on ω (rad/s) with natural frequency `natural_hz` and damping `damping`.

    `natural_hz = 0` passes the measurement through unfiltered (the thesis's choice).
    """

    def __init__(self, natural_hz: float, damping: float) -> None:
        self.wn = 2.0 * math.pi * natural_hz
        self.zeta = damping
        self.t: float | None = None
        self.rate = 0.0
        self.accel = 0.0

    def update(self, t: float, measured: float) -> None:
        """Correct with a measurement of ω taken at time t (s)."""
        if self.t is None or self.wn == 0.0:
            self.t, self.rate, self.accel = t, measured, 0.0
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        self.t = t
        self.rate += self.accel * dt
        nu = measured - self.rate
        wdt = min(self.wn * dt, 1.0)
        self.rate += 2.0 * self.zeta * wdt * nu
        self.accel += wdt * wdt / dt * nu

    def at(self, t: float) -> float | None:
        """ω̂ extrapolated to time t."""
        if self.t is None:
            return None
        return self.rate + self.accel * (t - self.t)
