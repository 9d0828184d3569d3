"""Stages 7-8: dynamic average consensus (Zhu & Martínez 2010), with team "consensus".

First order: `x_i(t+1) = x_i(t) + Σ_{j∈N_i} W_ij (x_j(t) - x_i(t)) + r_i(t+1) - r_i(t)`,
`x_i(0) = r_i(0)`, tracks `mean_i r_i(t)`. The invariant `Σ x_i = Σ r_i` needs doubly stochastic W
and every increment delivered: one-way loss makes it drift (docs/algorithm.md, stage 7).

Tracking error. On a disagreement mode of W with eigenvalue λ, the state follows the input through
`(1 - z⁻¹)/(1 - λ z⁻¹)`: the error is about the per-tick change of the disagreement divided by
(1 - λ). With forces that rotate with the load (the torque-producing part of f_i is ∝ Q z_i), that is
~1 % of f̃ on line4 at 1 rad/s — and it biases J. Cascading the estimator (Zhu & Martínez's
higher-order scheme: stage s takes stage s-1's state as its input) keeps the mean exact (each
stage's disagreement sums to zero) and multiplies the error by that same small factor per stage.

Every variant (`EstimatorConfig.consensus`) is a `DynamicConsensus`: the agent creates it from
r_i(0) (`new_consensus`), steps it once per tick with its neighbours' newest states, shares
`states()` (and `shared_flux`), and reads `value`.
"""

from __future__ import annotations

from collections.abc import Sequence

from agents.estimator.config import EstimatorConfig

NeighbourStates = tuple[int, float, Sequence[Sequence[float]], Sequence[float] | None, int]
"""What agent i knows of neighbour j for one step: (j, W_ij, j's stage states, j's reported
cumulative flux Φ_ji with the stages flattened or None, the tick of that report)."""


class DynamicConsensus:
    """The interface of the stages-7-8 variants: the state `x` (one tuple per stage, of the
    input's dimension: (f_x N, f_y N, η N·m) for the estimator) tracks mean_i r_i."""

    x: list[tuple[float, ...]]

    def step(self, k: int, r: Sequence[float], neighbours: Sequence[NeighbourStates]) -> None:
        """One iteration at tick k: r = r_i(k), and what is known of each neighbour."""
        raise NotImplementedError

    @property
    def value(self) -> tuple[float, ...]:
        """The estimate of mean_i r_i (the last stage's state)."""
        return self.x[-1]

    def states(self) -> tuple[tuple[float, ...], ...]:
        """What the neighbours need of us (Share.consensus): every stage's state."""
        return tuple(self.x)

    def shared_flux(self, neighbours: Sequence[int], k: int) -> dict[int, tuple[float, ...]]:
        """Cumulative flux Φ_ij per neighbour to share at tick k (Share.flux); none by default."""
        return {}

    def reset_edge(self, j: int) -> None:
        """The edge to j was dropped or restored; nothing to forget by default."""


def new_consensus(cfg: EstimatorConfig, r0: Sequence[float]) -> DynamicConsensus:
    """The variant `cfg.consensus` with `cfg.consensus_order` stages, started at r_i(0) = r0."""
    if cfg.consensus == "first-order":
        return CascadedConsensus(cfg.consensus_order, r0)
    if cfg.consensus == "balanced":
        return BalancedCascade(cfg.consensus_order, r0)
    return ProportionalIntegralConsensus(r0, order=cfg.consensus_order)


class CascadedConsensus(DynamicConsensus):
    """"first-order": `order` first-order dynamic consensus stages in cascade (the thesis: 1), for
    a state of any dimension; `value` is the last stage's estimate of mean_i r_i."""

    def __init__(self, order: int, r0: Sequence[float]) -> None:
        self.order = order
        r = tuple(r0)
        self.x = [r] * order
        self._inputs_prev: list[tuple[float, ...]] = [r] * order

    def step(self, k: int, r: Sequence[float], neighbours: Sequence[NeighbourStates]) -> None:
        """r: r_i(t+1); of each neighbour, W_ij and its stage states."""
        inp = tuple(r)
        xs, prevs = self.x, self._inputs_prev
        three = len(inp) == 3  # (f_x, f_y, η): the estimator's case, unrolled for speed
        for s in range(self.order):
            x, p = xs[s], prevs[s]
            if three:
                x0, x1, x2 = x
                o0, o1, o2 = x0 + inp[0] - p[0], x1 + inp[1] - p[1], x2 + inp[2] - p[2]
                for _, w, states, _, _ in neighbours:
                    if len(states) > s:
                        y0, y1, y2 = states[s]
                        o0 += w * (y0 - x0)
                        o1 += w * (y1 - x1)
                        o2 += w * (y2 - x2)
                out: tuple[float, ...] = (o0, o1, o2)
            else:
                acc = [a + b - c for a, b, c in zip(x, inp, p)]
                for _, w, states, _, _ in neighbours:
                    if len(states) > s:
                        acc = [o + w * (a - b) for o, a, b in zip(acc, states[s], x)]
                out = tuple(acc)
            prevs[s] = inp
            inp = xs[s] = out


class ProportionalIntegralConsensus(DynamicConsensus):
    """"pi" (experimental: no preset uses it): a loss-tolerant dynamic average consensus,
    Freeman, Yang & Lynch's proportional-integral estimator (2006; the "PI" estimator of Kia et
    al.'s tutorial, IEEE CSM 2019) with the first-order scheme's input feed-forward, followed by
    `order - 1` anchored first-order stages:

        x_i(t+1) = x_i + Δr_i + ρ (r_i - x_i) - κ_P Σ_j W_ij (x_i - x_j) + κ_I Σ_j W_ij (w_i - w_j)
        w_i(t+1) = w_i - κ_I Σ_j W_ij (x_i - x_j)
        stage s ≥ 2: y_i(t+1) = y_i + Δx_i + ρ (x_i - y_i) - Σ_j W_ij (y_i - y_j), x = stage s-1

    The integral state w enters only through the graph Laplacian, whose column sums vanish, so
    whatever a lost or late message does to w, the mean of x is pulled back to the mean of r by
    the anchor ρ(r_i - x_i) with time constant Ts/ρ: a missed or stale increment leaves a
    transient, not the permanent offset (or random walk under one-way loss and delay) of the
    first-order scheme. With every message delivered the feed-forward keeps the mean exact. The
    integral term cancels the anchor's pull towards each agent's own r_i in steady state; the
    later stages reduce the remaining tracking error of a changing average, as the cascade of
    first-order stages does, and are anchored to their input for the same robustness.

    States shared with neighbours, in order: (x, w, y_2, y_3, ...).
    anchor ρ per tick (0.02: 0.1 s at 500 Hz), gain_p κ_P, gain_i κ_I (no config knobs: this
    variant is kept for comparison under loss, with the gains it was tried with).
    """

    def __init__(self, r0: Sequence[float], *, order: int = 1, anchor: float = 0.02,
                 gain_p: float = 1.0, gain_i: float = 0.3) -> None:
        r = tuple(r0)
        self.x = [r, tuple(0.0 for _ in r)] + [r] * (order - 1)
        self._prev: list[tuple[float, ...]] = [r] * order  # each stage's previous input
        self.anchor = anchor
        self.gain_p = gain_p
        self.gain_i = gain_i

    def step(self, k: int, r: Sequence[float], neighbours: Sequence[NeighbourStates]) -> None:
        xs = self.x
        x, w = xs[0], xs[1]
        inp = tuple(r)
        dim = len(inp)
        rho, kp, ki = self.anchor, self.gain_p, self.gain_i
        prev = self._prev[0]
        nx = [x[c] + inp[c] - prev[c] + rho * (inp[c] - x[c]) for c in range(dim)]
        nw = list(w)
        for _, weight, states, _, _ in neighbours:
            if len(states) < 2:
                continue
            xj, wj = states[0], states[1]
            for c in range(dim):
                dx = x[c] - xj[c]
                nx[c] += weight * (ki * (w[c] - wj[c]) - kp * dx)
                nw[c] -= weight * ki * dx
        self._prev[0] = inp
        xs[0], xs[1] = tuple(nx), tuple(nw)
        inp = xs[0]
        for s in range(2, len(xs)):
            y, p = xs[s], self._prev[s - 1]
            ny = [y[c] + inp[c] - p[c] + rho * (inp[c] - y[c]) for c in range(dim)]
            for _, weight, states, _, _ in neighbours:
                if len(states) > s:
                    yj = states[s]
                    for c in range(dim):
                        ny[c] -= weight * (y[c] - yj[c])
            self._prev[s - 1] = inp
            xs[s] = inp = tuple(ny)

    @property
    def value(self) -> tuple[float, ...]:
        return self.x[-1] if len(self.x) > 2 else self.x[0]


class BalancedCascade(DynamicConsensus):
    """`CascadedConsensus` made conservative under lost, late and reordered messages by
    balancing each edge's cumulative flux (a running-sum correction in the spirit of
    Hadjicostis et al.'s robust average consensus).

    Agent i adds to its state, per neighbour j and tick, the flux φ_ij = W_ij (x_j - x_i) with
    whatever x_j it last heard; Σ_i x_i = Σ_i r_i holds only if φ_ij + φ_ji = 0 on every edge,
    which a late or lost message breaks. Each agent therefore accumulates Φ_ij = Σ φ_ij and,
    every `period` ticks, shares it; when i hears Φ_ji as of such a tick k_j it compares it with
    its own Φ_ij of the same tick and removes half the mismatch μ = Φ_ij(k_j) + Φ_ji(k_j) from
    its state (j removes the other half) — gradually (a fraction per tick equivalent to `gain`),
    since μ is known only a delay late and repairing it at once makes the loop ring. The sum
    returns to Σ r_i once both ends have heard each other's totals: the mismatch never
    accumulates. On an ideal network μ = 0 and this is exactly the cascaded first-order scheme.
    """

    HISTORY = 500  # ticks of own cumulative fluxes kept for matching a neighbour's report

    def __init__(self, order: int, r0: Sequence[float], gain: float = 0.05,
                 period: int = 10) -> None:
        self.order = order
        self.period = period
        self.gain = 1.0 - (1.0 - gain) ** period  # per correction, one every `period` ticks
        r = tuple(r0)
        self.dim = len(r)
        self.x = [r] * order
        self._inputs_prev: list[tuple[float, ...]] = [r] * order
        self._phi: dict[int, list[float]] = {}  # j -> Φ_ij, stages flattened
        self._hist: dict[int, dict[int, tuple[float, ...]]] = {}
        self._applied: dict[int, list[float]] = {}
        self._base: dict[int, tuple[float, ...]] = {}
        self._used: dict[int, int] = {}

    def reset_edge(self, j: int) -> None:
        """Forget the balance of edge (i, j) (the neighbour was dropped or restarted)."""
        for table in (self._phi, self._hist, self._applied, self._base, self._used):
            table.pop(j, None)

    def shared_flux(self, neighbours: Sequence[int], k: int) -> dict[int, tuple[float, ...]]:
        """Φ_ij per neighbour j, stages flattened, to share at tick k (balancing ticks only)."""
        out: dict[int, tuple[float, ...]] = {}
        if k % self.period:
            return out
        for j in neighbours:
            hist = self._hist.get(j)
            phi = None if hist is None else hist.get(k)
            if phi is not None:
                out[j] = phi
        return out

    def step(self, k: int, r: Sequence[float], neighbours: Sequence[NeighbourStates]) -> None:
        """r: r_i at tick k; neighbours: (j, W_ij, j's stage states, j's reported Φ_ji (stages
        flattened) or None, the tick of that report)."""
        dim, order = self.dim, self.order
        corr = None
        for j, _, _, reported, at in neighbours:
            if reported is None or self._used.get(j) == at:
                continue
            mine = self._hist.get(j, {}).get(at)
            if mine is None or len(reported) != order * dim:
                continue
            self._used[j] = at
            mismatch = [a + b for a, b in zip(mine, reported)]
            base = self._base.get(j)
            if base is None:
                # First comparison on this edge (or after a reset): what came before is not
                # this pair's to repair.
                self._base[j] = tuple(mismatch)
                self._applied[j] = [0.0] * (order * dim)
                continue
            applied = self._applied[j]
            g = self.gain
            if corr is None:
                corr = [0.0] * (order * dim)
            for c in range(order * dim):
                step = g * (-0.5 * (mismatch[c] - base[c]) - applied[c])
                corr[c] += step
                applied[c] += step
        inp = tuple(r)
        xs, prevs = self.x, self._inputs_prev
        phis = self._phi
        three = dim == 3  # (f_x, f_y, η): the estimator's case, unrolled for speed
        for s in range(order):
            x, p = xs[s], prevs[s]
            off = s * dim
            if three:
                x0, x1, x2 = x
                o0, o1, o2 = x0 + inp[0] - p[0], x1 + inp[1] - p[1], x2 + inp[2] - p[2]
                if corr is not None:
                    o0, o1, o2 = o0 + corr[off], o1 + corr[off + 1], o2 + corr[off + 2]
                for j, w, states, _, _ in neighbours:
                    if len(states) <= s:
                        continue
                    y0, y1, y2 = states[s]
                    f0, f1, f2 = w * (y0 - x0), w * (y1 - x1), w * (y2 - x2)
                    o0, o1, o2 = o0 + f0, o1 + f1, o2 + f2
                    phi = phis.get(j)
                    if phi is None:
                        phi = phis[j] = [0.0] * (order * dim)
                    phi[off] += f0
                    phi[off + 1] += f1
                    phi[off + 2] += f2
                out: tuple[float, ...] = (o0, o1, o2)
            else:
                acc = [a + b - c for a, b, c in zip(x, inp, p)]
                if corr is not None:
                    for c in range(dim):
                        acc[c] += corr[off + c]
                for j, w, states, _, _ in neighbours:
                    if len(states) <= s:
                        continue
                    xj = states[s]
                    phi = phis.get(j)
                    if phi is None:
                        phi = phis[j] = [0.0] * (order * dim)
                    for c in range(dim):
                        f = w * (xj[c] - x[c])
                        acc[c] += f
                        phi[off + c] += f
                out = tuple(acc)
            prevs[s] = inp
            inp = xs[s] = out
        if k % self.period == 0:
            for j, _, _, _, _ in neighbours:
                phi = phis.get(j)
                if phi is not None:
                    hist = self._hist.setdefault(j, {})
                    hist[k] = tuple(phi)
                    hist.pop(k - self.HISTORY, None)
