"""Stage 6 on a late network: ω at the present from exact but delayed edge samples (issue 11,
docs/delay-tolerance.md "ω at the present").

The predictor (`RatePredictor`) is checked against the analytic ω(t) of the default excitation
(ω = 1 + 0.4 sin(2πt/7): ω̈ up to 0.32 rad/s³) and, end to end, against the simulated load's
ground truth through a delaying, lossy network.
"""

from __future__ import annotations

import math
import random
from dataclasses import replace

import pytest

from agents.estimator import config as estimator_config
from agents.estimator.omega import GAP_RESET_S, OUT_OF_ORDER_S, RatePredictor, RateTracker
from agents.runtime.accuracy import run_case
from transport.faults import FaultPlan, LinkFaults

TS = 0.002
W_PERIOD = 7.0


def omega_true(t: float) -> float:
    """ω (rad/s) of the default excitation after its spin-up."""
    return 1.0 + 0.4 * math.sin(2.0 * math.pi * t / W_PERIOD)


def predicted_errors(tracker: RateTracker | RatePredictor, delay: float, *, noise: float = 0.0,
                     drop: float = 0.0, jitter: float = 0.0, seconds: float = 30.0,
                     seed: int = 1) -> list[float]:
    """ω̂(t) − ω(t) (rad/s) at every tick after the first 10 s, the tracker fed the samples of
    instants t_s = t − delay ± jitter (some lost) that have arrived by t, oldest arrival first."""
    rng = random.Random(seed)
    arrivals: list[tuple[float, float, float]] = []  # (arrival, sample instant, ω sample)
    for k in range(round(seconds / TS)):
        t_s = k * TS
        if rng.random() < drop:
            continue
        late = delay + (rng.uniform(-jitter, jitter) if jitter else 0.0)
        arrivals.append((t_s + late, t_s, omega_true(t_s) + rng.gauss(0.0, noise)))
    arrivals.sort()
    errors: list[float] = []
    i = 0
    for k in range(round(seconds / TS)):
        t = k * TS
        while i < len(arrivals) and arrivals[i][0] <= t:
            tracker.update(arrivals[i][1], arrivals[i][2])
            i += 1
        estimate = tracker.present(t)
        if t > 10.0 and estimate is not None:
            errors.append(estimate - omega_true(t))
    return errors


def rms(xs: list[float]) -> float:
    return math.sqrt(sum(x * x for x in xs) / len(xs))


def new_predictor() -> RatePredictor:
    cfg = estimator_config.DEFAULT
    return RatePredictor(cfg.omega_jerk_psd, cfg.omega_noise_floor, cfg.omega_models)


@pytest.mark.parametrize("delay", [0.05, 0.1, 0.2])
def test_exact_samples_are_predicted_over_the_delay_within_the_target(delay: float) -> None:
    """Noise-free, the α-β tracker's extrapolation is ½ ω̈ d² off (1.6 mrad/s at 100 ms); the
    constant-ω̈ prediction leaves ω⃛ d³/6 and the state's error carried over d (measured: 0.1,
    0.3 and 1.0 mrad/s at 50, 100 and 200 ms)."""
    errors = predicted_errors(new_predictor(), delay, drop=0.3, jitter=0.2 * delay)
    assert max(map(abs, errors)) < 2e-3
    if delay >= 0.1:
        old = predicted_errors(RateTracker(5.0, 0.8), delay, drop=0.3, jitter=0.2 * delay)
        assert max(map(abs, old)) > 1.5e-3  # what issue 11 was about


def test_noisy_samples_are_smoothed_and_the_noise_level_is_learnt() -> None:
    """σ = 14 mrad/s per sample (σ_v = 5 mm/s on a 0.5 m edge), 100 ms late, 30 % lost: the
    prediction's RMS error stays far below the samples' and below the issue's 8 mrad/s; the
    estimated noise std finds the true one."""
    predictor = new_predictor()
    errors = predicted_errors(predictor, 0.1, noise=0.014, drop=0.3, seconds=40.0)
    assert rms(errors) < 6e-3
    assert math.sqrt(predictor.noise_var) == pytest.approx(0.014, rel=0.25)


@pytest.mark.parametrize("dt", [0.002, 0.02, 0.05, 0.2])
def test_the_predictor_stays_stable_however_far_apart_its_samples_are(dt: float) -> None:
    """ω(t) = sin t (ω⃛ three times the excitation's) sampled every dt, predicted one spacing
    ahead: bounded, never diverging."""
    predictor = new_predictor()
    worst = 0.0
    t = 0.0
    while t < 20.0:
        predictor.update(t, math.sin(t))
        estimate = predictor.present(t + dt)
        assert estimate is not None
        if t > 5.0:
            worst = max(worst, abs(estimate - math.sin(t + dt)))
        t += dt
    assert worst < 1e-3 + 0.15 * dt


def test_out_of_order_samples_are_used_and_too_old_ones_dropped() -> None:
    """A sample older than the state (another edge, later delivered) corrects it through
    H = (1, −δ, δ²/2); one older than OUT_OF_ORDER_S changes nothing."""
    predictor = new_predictor()
    for k in range(5000):
        predictor.present(k * TS)
        predictor.update(k * TS, omega_true(k * TS))
    t = 4999 * TS
    before = predictor.at(t)
    predictor.update(t - 2 * OUT_OF_ORDER_S, 5.0)
    assert predictor.at(t) == before
    predictor.update(t - 0.5 * OUT_OF_ORDER_S, omega_true(t - 0.5 * OUT_OF_ORDER_S) + 0.01)
    moved = predictor.at(t)
    assert moved is not None and before is not None and moved > before


def test_the_prediction_is_held_beyond_its_horizon_and_restarts_after_a_gap() -> None:
    predictor = new_predictor()
    for k in range(2000):
        predictor.update(k * TS, 0.5 * k * TS)  # ω ramping at 0.5 rad/s²
    last = 1999 * TS
    horizon = predictor.best.horizon
    held = predictor.at(last + horizon)
    assert predictor.at(last + 100.0) == held
    assert held == pytest.approx(0.5 * (last + horizon), abs=1e-3)
    predictor.update(last + GAP_RESET_S + 1.0, 3.0)
    assert predictor.at(last + GAP_RESET_S + 1.0) == 3.0 and predictor.best.accel == 0.0


def _worst_omega(noise: float, faults: LinkFaults, predictor: str) -> float:
    name = f"omega-{predictor}"
    estimator_config.PRESETS[name] = replace(estimator_config.DEFAULT, omega_predictor=predictor)
    try:
        return run_case("line4", "rospo", noise, name, duration_s=25.0,
                        plan=FaultPlan(default=faults, seed=3))["omega"]
    finally:
        del estimator_config.PRESETS[name]


@pytest.mark.slow
def test_omega_at_the_present_meets_issue_11_through_delay_jitter_and_loss() -> None:
    """End to end on the simulated load, 100 ± 20 ms and 30 % loss, no noise: ω̂ at the tick is
    within 2 mrad/s of the truth (the mean of the edges and the α-β tracker: 10 mrad/s)."""
    faults = LinkFaults(delay=0.1, jitter=0.02, drop=0.3)
    assert _worst_omega(0.0, faults, "kalman") < 1e-3
    assert _worst_omega(0.0, faults, "alpha-beta") > 2e-3
