"""Stages 7-8: dynamic average consensus (Zhu & Martínez 2010).

First order: `x_i(t+1) = x_i(t) + Σ_{j∈N_i} W_ij (x_j(t) - x_i(t)) + r_i(t+1) - r_i(t)`,
`x_i(0) = r_i(0)`, tracks `mean_i r_i(t)`. The invariant `Σ x_i = Σ r_i` needs doubly stochastic W
and every increment delivered: one-way loss makes it drift (ALGORITHM.md, stage 7).

Tracking error. On a disagreement mode of W with eigenvalue λ, the state follows the input through
`(1 - z⁻¹)/(1 - λ z⁻¹)`: the error is about the per-tick change of the disagreement divided by
(1 - λ). With forces that rotate with the load (the torque-producing part of f_i is ∝ Q z_i), that is
~1 % of f̃ on line4 at 1 rad/s — and it biases J. Cascading the estimator (Zhu & Martínez's
higher-order scheme: stage s takes stage s-1's state as its input) keeps the mean exact (each
stage's disagreement sums to zero) and multiplies the error by that same small factor per stage.
"""

from __future__ import annotations

from collections.abc import Sequence


def dynamic_consensus_step(x: Sequence[float], r_prev: Sequence[float], r: Sequence[float],
                           neighbours: Sequence[tuple[float, Sequence[float]]]) -> tuple[float, ...]:
    """One step for a state of any dimension (N for forces, N·m for η).

    x: x_i(t); r_prev, r: r_i(t), r_i(t+1); neighbours: (W_ij, x_j(t)).
    """
    out = [xc + rc - pc for xc, rc, pc in zip(x, r, r_prev)]
    for w, xj in neighbours:
        for c in range(len(out)):
            out[c] += w * (xj[c] - x[c])
    return tuple(out)


class CascadedConsensus:
    """`order` first-order dynamic consensus stages in cascade, for a state of dimension `dim`.

    `states()` are what the neighbours need (one tuple per stage); `value` is the last stage's
    estimate of mean_i r_i.
    """

    def __init__(self, order: int, r0: Sequence[float]) -> None:
        self.order = order
        r = tuple(r0)
        self.x: list[tuple[float, ...]] = [r] * order
        self._inputs_prev: list[tuple[float, ...]] = [r] * order

    def step(self, r: Sequence[float],
             neighbours: Sequence[tuple[float, Sequence[Sequence[float]]]]) -> None:
        """r: r_i(t+1); neighbours: (W_ij, that neighbour's stage states)."""
        inp = tuple(r)
        xs, prevs = self.x, self._inputs_prev
        three = len(inp) == 3  # (f_x, f_y, η): the estimator's case, unrolled for speed
        for s in range(self.order):
            x, p = xs[s], prevs[s]
            if three:
                x0, x1, x2 = x
                o0, o1, o2 = x0 + inp[0] - p[0], x1 + inp[1] - p[1], x2 + inp[2] - p[2]
                for w, states in neighbours:
                    if len(states) > s:
                        y0, y1, y2 = states[s]
                        o0 += w * (y0 - x0)
                        o1 += w * (y1 - x1)
                        o2 += w * (y2 - x2)
                out: tuple[float, ...] = (o0, o1, o2)
            else:
                acc = [a + b - c for a, b, c in zip(x, inp, p)]
                for w, states in neighbours:
                    if len(states) > s:
                        acc = [o + w * (a - b) for o, a, b in zip(acc, states[s], x)]
                out = tuple(acc)
            prevs[s] = inp
            inp = xs[s] = out

    @property
    def value(self) -> tuple[float, ...]:
        return self.x[-1]


class ProportionalIntegralConsensus:
    """A loss-tolerant dynamic average consensus (Freeman, Yang & Lynch 2006, the "PI" estimator
    of Kia et al.'s tutorial, IEEE CSM 2019), with the first-order scheme's input feed-forward:

        x_i(t+1) = x_i + Δr_i + ρ (r_i - x_i) - κ_P Σ_j W_ij (x_i - x_j) + κ_I Σ_j W_ij (w_i - w_j)
        w_i(t+1) = w_i - κ_I Σ_j W_ij (x_i - x_j)

    The integral state w enters only through the graph Laplacian, whose column sums vanish, so
    whatever a lost or late message does to w, the mean of x is pulled back to the mean of r by
    the anchor ρ(r_i - x_i) with time constant Ts/ρ: a missed increment leaves a transient, not the
    permanent offset (or random walk under one-way loss) of the first-order scheme. With every
    message delivered the feed-forward keeps the mean exact, as in the first-order scheme. The
    price: the anchor pulls each x_i towards its own r_i, which the integral term must undo, so
    disagreement errors settle more slowly (time constant ~ 1/(κ_I² λ₂)).

    States shared with neighbours: (x, w), the two "stages" of `states()`.
    anchor ρ per tick (default 0.02: 0.1 s at 500 Hz), gain_p κ_P, gain_i κ_I.
    """

    def __init__(self, r0: Sequence[float], *, anchor: float = 0.02, gain_p: float = 1.0,
                 gain_i: float = 0.3) -> None:
        r = tuple(r0)
        self.x: list[tuple[float, ...]] = [r, tuple(0.0 for _ in r)]
        self._r_prev = r
        self.anchor = anchor
        self.gain_p = gain_p
        self.gain_i = gain_i

    def step(self, r: Sequence[float],
             neighbours: Sequence[tuple[float, Sequence[Sequence[float]]]]) -> None:
        x, w = self.x
        inp = tuple(r)
        dim = len(inp)
        rho, kp, ki = self.anchor, self.gain_p, self.gain_i
        nx = [x[c] + inp[c] - self._r_prev[c] + rho * (inp[c] - x[c]) for c in range(dim)]
        nw = list(w)
        for weight, states in neighbours:
            if len(states) < 2:
                continue
            xj, wj = states[0], states[1]
            for c in range(dim):
                dx = x[c] - xj[c]
                nx[c] += weight * (ki * (w[c] - wj[c]) - kp * dx)
                nw[c] -= weight * ki * dx
        self._r_prev = inp
        self.x = [tuple(nx), tuple(nw)]

    @property
    def value(self) -> tuple[float, ...]:
        return self.x[0]
