"""Stage 6: the angular rate from the edges, and its tracking filter.

Per edge, `ω = (Q z_ij)ᵀ ż_ij / ‖z_ij‖²` (docs/algorithm.md stage 6; the thesis's
`-(z_ijᵀ ż_ij⊥)/(z_ijᵀ z_ij)`), computed in `edge.py`; the agent averages its edges. The average
carries the velocity noise undiminished (σ ≈ √2 σ_v / ‖z_ij‖ per sample), so it is smoothed by an
α-β tracker (a steady-state Kalman filter for a constant-ω̇ model): no lag on ramps of ω, a lag of
about ω̈/ω_n² on curvature, noise reduced by about √(ω_n Ts).
"""

from __future__ import annotations

import math

GAP_RESET_S = 0.25
"""Samples further apart than this (s) restart the tracker from the new one."""
EXTRAPOLATE_S = 0.25
"""ω̂ is extrapolated at most this long (s) past the last sample."""


def _stable_wdt(zeta: float) -> float:
    """The largest ω_n·Δt with margin for which the α-β gains stay stable: w² + 4ζw < 4, that is
    w < 2(√(ζ² + 1) − ζ); 90 % of it, and never above the original cap of 1."""
    return min(1.0, 0.9 * 2.0 * (math.sqrt(zeta * zeta + 1.0) - zeta))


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
        self.wdt_cap = _stable_wdt(damping)

    def update(self, t: float, measured: float) -> None:
        """Correct with a measurement of ω taken at time t (s).

        The gains are α = 2ζ·ω_n·Δt and β = (ω_n·Δt)², and an α-β filter is stable only while
        β < 4 − 2α. Samples far apart — a loaded host, loss, a partition — would break that, and
        did: ω̂ grew to 1e58 rad/s on an oversubscribed machine. So ω_n·Δt is capped below the
        bound (`wdt_cap`, from `_stable_wdt`). After a gap of `GAP_RESET_S` the tracker starts
        again from the sample, because a rate of change that old says nothing."""
        if self.t is None or self.wn == 0.0:
            self.t, self.rate, self.accel = t, measured, 0.0
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        if dt > GAP_RESET_S:
            self.t, self.rate, self.accel = t, measured, 0.0
            return
        self.t = t
        self.rate += self.accel * dt
        nu = measured - self.rate
        wdt = min(self.wn * dt, self.wdt_cap)
        self.rate += 2.0 * self.zeta * wdt * nu
        self.accel += wdt * wdt / dt * nu

    def at(self, t: float) -> float | None:
        """ω̂ extrapolated to time t, at most `EXTRAPOLATE_S` past the last sample (beyond it,
        held: a slope extrapolated for seconds is not an estimate)."""
        if self.t is None:
            return None
        return self.rate + self.accel * min(t - self.t, EXTRAPOLATE_S)
