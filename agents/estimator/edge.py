"""Stages 1-4 for one edge (i, j), and the edge's own ω (stage 6, one term).

Stage 1  ż_ij = v_i - v_j, with v_i and v_j **of the same tick** (the caller pairs them).
Stage 2  y_ij = Q ż_ij / ‖ż_ij‖, frozen while ‖ż_ij‖ < Th1.
Stage 3  |d_ij| from `distance`, sign(d_ij) = -sign(ω) from `sign`.
Stage 4  ẑ_ij = d_ij ŷ_ij.

Both ends of an edge see the same pairs of velocities (mirrored), so they run mirrored copies of
this state and their ẑ_ij, ẑ_ji come out antisymmetric; stage 4's explicit antisymmetrisation (in
`agent.py`) repairs what faults break.

With `smooth_direction`, ŷ_ij is a complementary filter of the measured direction: the turn since
the last sample is predicted as sign(ω)·‖ż‖Δt/|d| (exact for a rigid body) and corrected with gain
Δt/τ towards the measured y. It removes most of the direction noise (σ_v/‖ż‖ per sample) without
lag. Between samples, `direction_at(t)` extrapolates with the edge's own turn rate — a quantity
both ends compute identically, which keeps ẑ_ij = -ẑ_ji exact after extrapolation.
"""

from __future__ import annotations

import math

from agents.estimator.config import EstimatorConfig
from agents.estimator.distance import ArcLengthFit, EdgeSample, IncrementRLS
from agents.estimator.lowpass import LowPassGain
from agents.estimator.planar import Vec2
from agents.estimator.sign import ComplementarySign, TurnRateSign

_TWO_PI = 2.0 * math.pi


class EdgeEstimator:
    """Agent i's estimator of the edge towards neighbour j."""

    __slots__ = ("_continuous", "_direction_gain", "_last_angle", "_phi", "_phi_hat", "_s",
                 "_speed", "cfg", "d", "distance", "extrapolate", "last_t", "omega", "omega_t",
                 "ready", "samples", "sign", "smooth_direction", "turn_rate", "zdot")

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        if cfg.edge_method == "arc":
            self.distance: ArcLengthFit | IncrementRLS = ArcLengthFit(
                min_samples=cfg.d_min_samples, se_tol=cfg.d_se_tol, d_max=cfg.d_max)
        else:
            self.distance = IncrementRLS(
                steady_tol=cfg.d_steady_tol, steady_samples=cfg.d_steady_samples,
                d_max=cfg.d_max, min_samples=cfg.d_min_samples)
        if cfg.sign_method == "rate":
            self.sign: TurnRateSign | ComplementarySign = TurnRateSign(
                tau_s=cfg.sign_tau_s, rate_min=cfg.sign_rate_min)
        else:
            self.sign = ComplementarySign(kp=cfg.complementary_kp, tau_s=cfg.sign_tau_s)
        self.smooth_direction = cfg.edge_method == "arc"
        self.extrapolate = cfg.rotation_compensation
        self.samples = 0
        self.last_t: float | None = None
        self._last_angle = 0.0
        self._phi = 0.0
        self._s = 0.0
        self._speed = 0.0
        self._phi_hat = 0.0
        self._direction_gain = LowPassGain(cfg.direction_tau_s)
        self._continuous = False
        self.zdot: Vec2 | None = None
        self.omega: float | None = None
        self.omega_t: float | None = None  # the tick (s) whose velocities gave `omega`
        self.d: float | None = None
        self.ready = False
        self.turn_rate = 0.0

    # -- stages 1-3 ---------------------------------------------------------------------------
    def add_sample(self, t: float, zdot: Vec2) -> None:
        """Feed ż_ij at time t (s), from velocities of the same tick."""
        last_t = self.last_t
        dt = t - last_t if last_t is not None else 0.0
        if dt <= 0.0 and last_t is not None:
            return  # duplicate or out-of-order sample: already accounted for
        self.last_t = t
        self.zdot = zdot
        zx, zy = zdot
        speed = math.hypot(zx, zy)
        if speed < self.cfg.zdot_min:
            self._continuous = False  # stage 2: direction undefined, hold ŷ and d
            return
        angle = math.atan2(zx, -zy)  # angle of y = Q ż / ‖ż‖
        continuous = self._continuous and dt <= self.cfg.segment_gap_s
        if continuous:
            dphi = (angle - self._last_angle + math.pi) % _TWO_PI - math.pi
            ds = 0.5 * (speed + self._speed) * dt
            self._phi += dphi
            self._s += ds
        else:
            # A new fit segment: φ restarts at the measured angle (its own intercept).
            dphi = ds = 0.0
            self._phi = angle
            self.distance.restart()
        self._last_angle = angle
        self._speed = speed
        self._continuous = True
        sample = EdgeSample(t, dt, zdot, speed, (-zy / speed, zx / speed), self._phi, self._s,
                            dphi, ds, continuous)
        distance, sign = self.distance, self.sign
        turn = sign.update(sample, distance.abs_d)
        if sign.flipped:
            distance.restart()
            sample.continuous = False
        distance.add(sample)
        self.samples += 1
        abs_d = distance.abs_d
        # Direction smoother: predict the turn ±‖ż‖Δt/|d|, correct towards the measured angle.
        if not sample.continuous or not self.smooth_direction:
            self._phi_hat = sample.phi
        else:
            predicted = self._phi_hat + (turn * ds / abs_d if turn != 0 and abs_d else dphi)
            self._phi_hat = predicted + self._direction_gain(dt) * (sample.phi - predicted)
        if turn != 0 and abs_d is not None:
            # _publish(), inlined on the hot path
            self.d = -turn * abs_d
            self.turn_rate = turn * speed / abs_d
            self.ready = distance.ready
        else:
            self._publish()
        if abs_d is not None and turn != 0:
            # Stage 6 term: ω_ij = (Q ẑ_ij)ᵀ ż_ij / ‖ẑ_ij‖² = (Q ŷ)ᵀ ż / d, d = -turn·|d|.
            c, s = math.cos(self._phi_hat), math.sin(self._phi_hat)
            self.omega = (s * zx - c * zy) / (turn * abs_d)
            self.omega_t = t

    # -- outputs -----------------------------------------------------------------------------
    def _publish(self) -> None:
        """Refresh the outputs after a sample:

        d          signed edge length d_ij = -sign(ω)·|z_ij| (m), None until stage 3 has one
        ready      stage 3 has converged and the sign is known: ẑ_ij may be used downstream
        turn_rate  the edge's turn rate sign(ω)·‖ż‖/|d| (rad/s), to extrapolate ŷ between samples
        """
        abs_d, turn = self.distance.abs_d, self.sign.sign
        if abs_d is None or turn == 0:
            self.d, self.turn_rate = None, 0.0
        else:
            self.d = -turn * abs_d
            self.turn_rate = turn * self._speed / abs_d
        self.ready = self.distance.ready and turn != 0

    def z_at(self, t: float) -> Vec2 | None:
        """ẑ_ij at time t (m): stage 4, extrapolated from the last sample when rotation
        compensation is on; None until the edge is ready."""
        d = self.d
        if d is None or not self.ready:
            return None
        phi = self._phi_hat
        if self.extrapolate:
            phi += self.turn_rate * (t - self.last_t)  # type: ignore[operator]
        return (d * math.cos(phi), d * math.sin(phi))
