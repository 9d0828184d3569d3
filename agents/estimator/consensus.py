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
