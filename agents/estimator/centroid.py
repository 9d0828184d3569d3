"""Stage 5: decentralized centroid estimation from relative positions (Aragues et al. 2012).

`ẑ_i(t+1) = W_ii ẑ_i(t) + Σ_{j∈N_i} W_ij (ẑ_j(t) + ẑ_ij(t))`, Metropolis weights, `ẑ_i(0) = 0`.
Its fixed point is `z_i = p_i - p_G`; `Σ_i ẑ_i = 0` is preserved only with symmetric W and
antisymmetric ẑ_ij (ALGORITHM.md, stage 5), which the caller guarantees.
"""

from __future__ import annotations

from collections.abc import Sequence

from agents.estimator.planar import Vec2


def centroid_step(own: Vec2, terms: Sequence[tuple[float, Vec2, Vec2]],
                  leak: float = 0.0) -> Vec2:
    """One centroid iteration for agent i (m).

    own:   ẑ_i(t), already brought to the current time
    terms: (W_ij, ẑ_j(t), ẑ_ij(t)) per neighbour taking part this tick
    leak:  shrink factor applied to the result (bounds a drifting Σ ẑ_i; 0 = exact Aragues)
    """
    w_self = 1.0
    x = y = 0.0
    for w, zj, zij in terms:
        w_self -= w
        x += w * (zj[0] + zij[0])
        y += w * (zj[1] + zij[1])
    x += w_self * own[0]
    y += w_self * own[1]
    if leak:
        x *= 1.0 - leak
        y *= 1.0 - leak
    return (x, y)
