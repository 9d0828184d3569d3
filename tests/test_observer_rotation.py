"""Stage 9's Kalman observer turns ẑ_C/J with the body exactly (agents/estimator/observer.py,
`_transition`): on a long steady turn, where nothing else corrects it, ẑ_C must stay with the
true centre of mass."""

from __future__ import annotations

import math

from agents.estimator.observer import KalmanCoMObserver

TS = 0.002


def _true_step(x: list[float], u: tuple[float, float, float], dt: float) -> list[float]:
    """RK4 of ẋ1 = -x2 x3, ẋ2 = x1 x3, ẋ3 = x4 (x1 u2 - x2 u1) + x4 u3, ẋ4 = 0 (z_C m, ω rad/s,
    1/J 1/(kg·m²); u = (f̃ N, η̃ N·m))."""
    def f(s: list[float]) -> list[float]:
        x1, x2, x3, x4 = s
        return [-x2 * x3, x1 * x3, x4 * (x1 * u[1] - x2 * u[0]) + x4 * u[2], 0.0]

    k1 = f(x)
    k2 = f([a + 0.5 * dt * b for a, b in zip(x, k1)])
    k3 = f([a + 0.5 * dt * b for a, b in zip(x, k2)])
    k4 = f([a + dt * b for a, b in zip(x, k3)])
    return [a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]


def test_z_c_stays_with_the_body_on_a_steady_turn() -> None:
    """20 s of excitation, then 300 s of a free turn at 0.7 rad/s (no force: nothing tells the
    filter where z_C is any more). An observer turning ẑ_C by the second-order expansion drifts
    ahead by (ωΔ)³/6 per step of Δ (here 2.4e-5 rad/s: 1.3 mm of |z_C| 0.18 m in 300 s; it ends
    2.1 mm off); the exact rotation keeps the error it had (52 µm)."""
    J = 0.6156
    state = [-0.17, 0.06, 1.0, 1.0 / J]
    obs = KalmanCoMObserver(omega0=1.0, j_init=1.0, meas_std=0.01, omega_q=1e-5, period_s=0.04,
                            friction=True)
    rate = state[2]
    errors = []
    for phase_s, excite in ((20.0, True), (300.0, False)):
        for k in range(round(phase_s / TS)):
            t = k * TS
            u = (1.5 * math.sin(0.9 * t), math.cos(0.5 * t) + 0.3, 0.1 * math.sin(0.3 * t)) \
                if excite else (0.0, 0.0, 0.0)
            nxt = _true_step(state, u, TS)
            obs.step(state[2], nxt[2], u, TS)  # ω at the tick's start; the rate at its end
            state = nxt
            rate = state[2]
        # the observer's state is of its last block's end: compare at a block boundary
        errors.append(math.dist(obs.z_c, (state[0], state[1])))
    assert abs(rate) > 0.5  # a real turn
    assert math.hypot(state[0], state[1]) > 0.15
    assert errors[0] < 1e-3
    assert errors[1] < errors[0] + 5e-5, errors
