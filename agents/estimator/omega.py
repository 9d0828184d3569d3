"""Stage 6: the angular rate from the edges, and its tracking filter.

Per edge, `ω = (Q z_ij)ᵀ ż_ij / ‖z_ij‖²` (docs/algorithm.md stage 6; the thesis's
`-(z_ijᵀ ż_ij⊥)/(z_ijᵀ z_ij)`), computed in `edge.py`; the agent averages its edges. The average
carries the velocity noise undiminished (σ ≈ √2 σ_v / ‖z_ij‖ per sample), so it is smoothed by an
α-β tracker (a steady-state Kalman filter for a constant-ω̇ model): no lag on ramps of ω, a lag of
about ω̈/ω_n² on curvature, noise reduced by about √(ω_n Ts).

On a late network the newest sample is one one-way delay d old and ω̂ at the tick is a prediction
over d; the α-β tracker's linear extrapolation of the mean is ½ ω̈ d² off, and the mean itself
dates the edges' samples of different ticks at the newest one. `RatePredictor` (the default,
`omega_predictor = "kalman"`) takes every edge's sample at its own tick into constant-ω̈ Kalman
filters (`RateModel`) and reports the one whose predictions the later exact samples bear out
best (docs/delay-tolerance.md, "ω at the present").
"""

from __future__ import annotations

import math

GAP_RESET_S = 0.25
"""Samples further apart than this (s) restart the tracker from the new one."""
EXTRAPOLATE_S = 0.25
"""ω̂ is extrapolated at most this long (s) past the last sample."""
NOISE_SPAN_S = 0.05
"""`RatePredictor` learns the noise from sample triples spanning at most this (s)."""
NOISE_SAMPLES = 4
"""... from the residual of each sample against these newest ones (in time order)."""
OUT_OF_ORDER_S = 0.1
"""`RateModel` uses a sample at most this much (s) older than its state; older ones are dropped
(a newer sample has already told more)."""
PREDICTION_HISTORY = 1024
"""`RatePredictor` remembers its models' predictions of this many past ticks (2 s at 500 Hz), to
score them against the exact samples of those ticks when they arrive."""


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

    def present(self, t: float) -> float | None:
        """ω̂ at the tick t (s), the one reported (as `RatePredictor.present`): `at(t)`."""
        return self.at(t)


RESTART_JERK_VAR = 10.0
"""Prior variance of ω̈ ((rad/s³)²) when a `RateModel` (re)starts from one sample."""
RESTART_ACCEL_VAR = 1.0
"""Prior variance of ω̇ ((rad/s²)²) when a `RateModel` (re)starts from one sample."""


class SampleNoise:
    """The variance r ((rad/s)²) of the per-edge ω samples, learnt from the samples alone, not
    from a filter's innovations: a motion a model follows badly must not read as noise (it would
    smooth more, follow worse, and run away).

    Against its neighbours in time a < b among the `NOISE_SAMPLES` newest samples (all within
    `NOISE_SPAN_S`), a sample's residual from the straight line through them,

        e = y − (w_a y_a + w_b y_b),   var e = r (1 + w_a² + w_b²)   (white noise),

    with w the line's weights at t (interpolation between a and b, or extrapolation past the
    newest two, w_a < 0); the line's own error is under ½ ω̈ NOISE_SPAN_S² (0.4 mrad/s with the
    default excitation, far below the noise of σ_v = 5 mm/s). r ← r + λ (e²/(1 + w_a² + w_b²) − r),
    λ = max(gain, 1/count), floored at floor². A sample of a tick already seen (another edge,
    correlated with it through v_i) is not used.
    """

    __slots__ = ("_count", "_gain", "_recent", "floor_var", "var")

    def __init__(self, floor: float, gain: float) -> None:
        self.floor_var = floor * floor
        self.var = self.floor_var
        self._gain = gain
        self._count = 0
        self._recent: list[tuple[float, float]] = []  # newest samples (t s, ω rad/s), by time

    def add(self, t: float, measured: float) -> None:
        """One sample ω (rad/s) of instant t (s), in any order."""
        recent = self._recent
        pos = len(recent)
        while pos > 0 and recent[pos - 1][0] > t:
            pos -= 1
        if pos > 0 and recent[pos - 1][0] == t:
            return
        line: tuple[tuple[float, float], tuple[float, float]] | None = None
        if 0 < pos < len(recent):
            line = (recent[pos - 1], recent[pos])
        elif pos >= 2:
            line = (recent[pos - 2], recent[pos - 1])
        recent.insert(pos, (t, measured))
        if len(recent) > NOISE_SAMPLES:
            del recent[0]
        if line is None:
            return
        (ta, ya), (tb, yb) = line
        if max(t, tb) - min(t, ta) > NOISE_SPAN_S:
            return
        wb = (t - ta) / (tb - ta)
        wa = 1.0 - wb
        e = measured - (wa * ya + wb * yb)
        self._count += 1
        lam = max(self._gain, 1.0 / self._count)
        r = self.var + lam * (e * e / (1.0 + wa * wa + wb * wb) - self.var)
        self.var = r if r > self.floor_var else self.floor_var


class RateModel:
    """One constant-ω̈ model of ω: a Kalman filter on x = (ω, ω̇, ω̈) at the newest sample's
    instant, driven by white jerk of spectral density q = `jerk_psd` ((rad/s³)²/s):

        x(t+Δ) = F(Δ) x(t),  F = [[1, Δ, Δ²/2], [0, 1, Δ], [0, 0, 1]],
        Q(Δ) = q [[Δ⁵/20, Δ⁴/8, Δ³/6], [Δ⁴/8, Δ³/3, Δ²/2], [Δ³/6, Δ²/2, Δ]],

    each sample y = ω(t_s) + v, var v = r. Covariance form: any sample spacing is stable (loss,
    bursts and a loaded host only widen P). A sample up to `OUT_OF_ORDER_S` older than the state
    (another edge's, delivered later) is a measurement of ω(t − δ) ≈ ω − ω̇ δ + ½ ω̈ δ²,
    H = (1, −δ, δ²/2); older ones are dropped. After a gap of `GAP_RESET_S` it restarts from the
    sample. `at(t)`, the prediction over the age d = t − t_s, is ω̂ + ω̇̂ d + ½ ω̈̂ d², held
    beyond `horizon` s (a quadratic extrapolated for seconds is not an estimate).
    """

    # The covariance is six float attributes, not a list: compiled (mypyc), a list boxes every
    # element, and this runs for every model on every edge sample.
    __slots__ = ("accel", "horizon", "jerk", "p00", "p01", "p02", "p11", "p12", "p22", "q",
                 "rate", "started", "t_s")

    def __init__(self, jerk_psd: float, horizon_s: float) -> None:
        self.q = jerk_psd
        self.horizon = horizon_s
        self.started = False
        self.t_s = 0.0  # the state's instant (s), once started
        self.rate = 0.0
        self.accel = 0.0
        self.jerk = 0.0
        # Covariance of (ω, ω̇, ω̈), upper triangle.
        self.p00 = self.p01 = self.p02 = self.p11 = self.p12 = self.p22 = 0.0

    @property
    def t(self) -> float | None:
        """Instant of the newest sample (s), None before the first."""
        return self.t_s if self.started else None

    def _restart(self, t: float, measured: float, r: float) -> None:
        self.started = True
        self.t_s, self.rate, self.accel, self.jerk = t, measured, 0.0, 0.0
        self.p00, self.p01, self.p02 = r, 0.0, 0.0
        self.p11, self.p12, self.p22 = RESTART_ACCEL_VAR, 0.0, RESTART_JERK_VAR

    def _predict(self, dt: float) -> None:
        """State and covariance dt (s) ahead: x ← F x, P ← F P Fᵀ + Q."""
        h = 0.5 * dt * dt
        self.rate += self.accel * dt + self.jerk * h
        self.accel += self.jerk * dt
        p00, p01, p02 = self.p00, self.p01, self.p02
        p11, p12, p22 = self.p11, self.p12, self.p22
        a02 = p02 + dt * p12 + h * p22  # (F P)[0][2], and below the rest of F P Fᵀ
        a12 = p12 + dt * p22
        a01 = p01 + dt * p11 + h * p12
        a11 = p11 + dt * p12
        q = self.q
        d3 = dt * dt * dt
        self.p00 = p00 + dt * p01 + h * p02 + dt * a01 + h * a02 + q * d3 * dt * dt / 20.0
        self.p01 = a01 + dt * a02 + q * d3 * dt / 8.0
        self.p02 = a02 + q * d3 / 6.0
        self.p11 = a11 + dt * a12 + q * d3 / 3.0
        self.p12 = a12 + q * h
        self.p22 = p22 + q * dt

    def update(self, t: float, measured: float, r: float) -> None:
        """Correct with a sample of ω (rad/s) of instant t (s) and noise variance r
        ((rad/s)²)."""
        if not self.started or t - self.t_s > GAP_RESET_S:
            self._restart(t, measured, r)
            return
        dt = t - self.t_s
        if dt > 0.0:
            self._predict(dt)
            self.t_s = t
            h1 = h2 = 0.0
        else:
            if -dt > OUT_OF_ORDER_S:
                return
            h1, h2 = dt, 0.5 * dt * dt  # H = (1, −δ, δ²/2) with δ = −dt ≥ 0
        p00, p01, p02 = self.p00, self.p01, self.p02
        p11, p12, p22 = self.p11, self.p12, self.p22
        ph0 = p00 + p01 * h1 + p02 * h2  # P Hᵀ
        ph1 = p01 + p11 * h1 + p12 * h2
        ph2 = p02 + p12 * h1 + p22 * h2
        s = ph0 + h1 * ph1 + h2 * ph2 + r  # H P Hᵀ + r
        nu = measured - (self.rate + h1 * self.accel + h2 * self.jerk)
        if not (s > 0.0 and math.isfinite(s) and math.isfinite(nu)):
            self._restart(t, measured, r)  # lost positive definiteness: start again
            return
        k0, k1, k2 = ph0 / s, ph1 / s, ph2 / s
        self.rate += k0 * nu
        self.accel += k1 * nu
        self.jerk += k2 * nu
        self.p00, self.p01, self.p02 = p00 - k0 * ph0, p01 - k0 * ph1, p02 - k0 * ph2
        self.p11, self.p12, self.p22 = p11 - k1 * ph1, p12 - k1 * ph2, p22 - k2 * ph2

    def at(self, t: float) -> float | None:
        """ω̂ (rad/s) predicted to time t (s), None before the first sample."""
        if not self.started:
            return None
        d = t - self.t_s
        if d > self.horizon:
            d = self.horizon
        return self.rate + (self.accel + 0.5 * self.jerk * d) * d


class RatePredictor:
    """Stage 6 on a late network: ω (rad/s) at the present tick from exact but delayed edge
    samples (docs/delay-tolerance.md, "ω at the present").

    Each per-edge sample ω_ij(t_s) (edge.py; exact up to the velocity noise, t_s the tick whose
    velocities it pairs) goes into `models` constant-ω̈ Kalman filters (`RateModel`) whose jerk
    densities are `jerk_psd` × 1, 10, 100, …, with the noise variance r learnt from the samples
    (`SampleNoise`). Each predicts ω at the present over the age d of the newest sample; its error
    is about ω⃛ d³/6 plus its state's error carried over d, instead of the α-β tracker's ½ ω̈ d².
    Which q is best depends on the motion, the noise and the delay, all unknown in advance — and
    measurable: the prediction a model made for tick t is scored, once the exact sample of tick
    t arrives, by the mean squared difference (gain `score_gain`, the same r in every model's
    score); the reported ω̂ is the best-scored model's. (A switch between two models of equal
    score moves ω̂ by about their difference, small because they score alike.)
    Without velocity noise that is a sharp model, with it a smooth one, and no setting depends
    on the delay.
    """

    __slots__ = ("_best", "_count", "_gain", "_history", "models", "noise", "score")

    def __init__(self, jerk_psd: float, noise_floor: float, models: int = 4,
                 score_gain: float = 0.002, horizon_s: float = 0.5) -> None:
        self.models = [RateModel(jerk_psd * 10.0 ** m, horizon_s) for m in range(max(1, models))]
        self.noise = SampleNoise(noise_floor, score_gain)
        self.score = [0.0] * len(self.models)  # mean squared prediction error ((rad/s)²)
        self._gain = score_gain
        self._count = 0
        self._best = 0
        self._history: dict[float, list[float | None]] = {}  # tick t → the models' predictions

    @property
    def t(self) -> float | None:
        """Instant of the newest sample (s), None before the first."""
        return self.models[0].t

    @property
    def noise_var(self) -> float:
        return self.noise.var

    @property
    def best(self) -> RateModel:
        """The model whose ω̂ is reported."""
        return self.models[self._best]

    def update(self, t: float, measured: float) -> None:
        """A sample of ω (rad/s) of tick t (s): score the predictions made at t, then correct."""
        made = self._history.get(t)
        if made is not None:
            self._count += 1
            lam = max(self._gain, 1.0 / self._count)
            score = self.score
            for m, value in enumerate(made):
                if value is not None:
                    e = measured - value
                    score[m] += lam * (e * e - score[m])
            best = 0
            for m in range(1, len(score)):
                if score[m] < score[best]:
                    best = m
            self._best = best
        self.noise.add(t, measured)
        r = self.noise.var
        for model in self.models:
            model.update(t, measured, r)

    def at(self, t: float) -> float | None:
        """ω̂ (rad/s) of the best-scored model predicted to time t (s)."""
        return self.models[self._best].at(t)

    def present(self, t: float) -> float | None:
        """ω̂ at the tick t (s), the one reported: `at(t)`, every model's prediction remembered to
        be scored when the sample of tick t arrives."""
        history = self._history
        if t not in history:
            history[t] = [model.at(t) for model in self.models]
            if len(history) > PREDICTION_HISTORY:
                del history[next(iter(history))]
        return self.at(t)
