"""Stage 5: decentralized centroid estimation from relative positions (Aragues et al. 2012).

`ẑ_i(t+1) = W_ii ẑ_i(t) + Σ_{j∈N_i} W_ij (ẑ_j(t) + ẑ_ij(t))`, Metropolis weights, `ẑ_i(0) = 0`.
Its fixed point is `z_i = p_i - p_G`; `Σ_i ẑ_i = 0` is preserved only with symmetric W and
antisymmetric ẑ_ij (docs/algorithm.md, stage 5), which the caller guarantees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from agents.estimator.planar import Vec2


def centroid_step(own: Vec2, terms: Sequence[tuple[float, Vec2, Vec2]]) -> Vec2:
    """One centroid iteration for agent i (m).

    own:   ẑ_i(t), already brought to the current time
    terms: (W_ij, ẑ_j(t), ẑ_ij(t)) per neighbour taking part this tick
    """
    w_self = 1.0
    x = y = 0.0
    for w, zj, zij in terms:
        w_self -= w
        x += w * (zj[0] + zij[0])
        y += w * (zj[1] + zij[1])
    x += w_self * own[0]
    y += w_self * own[1]
    return (x, y)


class CentroidBalance:
    """Keeps stage 5 conservative under lost and late messages (see `BalancedCascade`).

    Agent i's flux on edge (i, j) is φ_ij = W_ij (ẑ_j + ẑ_ij - ẑ_i) with the values it had;
    Σ_i ẑ_i stays 0 only if φ_ij + φ_ji = 0, which stale or lost messages break, and the centroid
    estimates then drift together. Each end accumulates Φ_ij — which turns with the body, like
    the states it sums: it is kept in the agent's body frame (its integrated ω̂) and shared in
    the world frame every `period` ticks — and removes (gradually) half the mismatch
    Φ_ij + Φ_ji measured on the same past tick.
    """

    HISTORY = 500

    def __init__(self, gain: float = 0.05, period: int = 4) -> None:
        self.period = period
        self.gain = 1.0 - (1.0 - gain) ** period
        self.cos, self.sin = 1.0, 0.0  # of the integrated body angle θ̂
        self._angle = 0.0
        self._phi: dict[int, Vec2] = {}  # body frame
        self._hist: dict[int, dict[int, Vec2]] = {}  # world frame at that tick
        self._applied: dict[int, Vec2] = {}  # body frame
        self._base: dict[int, Vec2] = {}  # body frame
        self._used: dict[int, int] = {}

    def reset_edge(self, j: int) -> None:
        for table in (self._phi, self._hist, self._applied, self._base, self._used):
            table.pop(j, None)

    def turn(self, angle: float) -> None:
        """The body turned by `angle` (rad) since the last tick."""
        if angle:
            self._angle += angle
            self.cos, self.sin = math.cos(self._angle), math.sin(self._angle)

    def _to_world(self, v: Vec2) -> Vec2:
        c, s = self.cos, self.sin
        return (c * v[0] - s * v[1], s * v[0] + c * v[1])

    def _to_body(self, v: Vec2) -> Vec2:
        c, s = self.cos, self.sin
        return (c * v[0] + s * v[1], -s * v[0] + c * v[1])

    def flux(self, j: int, k: int) -> Vec2 | None:
        """Φ_ij in the world frame, on balancing ticks."""
        if k % self.period:
            return None
        hist = self._hist.get(j)
        return None if hist is None else hist.get(k)

    def add_flux(self, j: int, flux: Vec2, k: int) -> None:
        fx, fy = self._to_body(flux)
        px, py = self._phi.get(j, (0.0, 0.0))
        phi = self._phi[j] = (px + fx, py + fy)
        if k % self.period == 0:
            hist = self._hist.setdefault(j, {})
            hist[k] = self._to_world(phi)
            hist.pop(k - self.HISTORY, None)

    def correction(self, j: int, reported: Vec2 | None, at_k: int, rate: float,
                   since: float) -> Vec2 | None:
        """The repair (world frame) to add to ẑ_i now for edge (i, j), or None. `rate` (ω̂) and
        `since` (s from the matched tick to now) bring the past mismatch to the present."""
        if reported is None or self._used.get(j) == at_k:
            return None
        mine = self._hist.get(j, {}).get(at_k)
        if mine is None:
            return None
        self._used[j] = at_k
        a = rate * since
        c, s = math.cos(a), math.sin(a)
        ux, uy = mine[0] + reported[0], mine[1] + reported[1]
        mismatch = self._to_body((c * ux - s * uy, s * ux + c * uy))
        base = self._base.get(j)
        if base is None:
            self._base[j] = mismatch
            self._applied[j] = (0.0, 0.0)
            return None
        ax, ay = self._applied[j]
        sx = self.gain * (-0.5 * (mismatch[0] - base[0]) - ax)
        sy = self.gain * (-0.5 * (mismatch[1] - base[1]) - ay)
        self._applied[j] = (ax + sx, ay + sy)
        return self._to_world((sx, sy))
