"""Stage 10: the velocity of the centre of mass from one contact point.

`v_C = v_i - ω Q (ẑ_i + ẑ_C)` (rigid body, with `z_C = p_G - p_C`; docs/algorithm.md stage 10 — the
thesis drops the Q).
"""

from __future__ import annotations

from agents.estimator.planar import Vec2


def com_velocity(v_i: Vec2, omega: float, z_i: Vec2, z_c: Vec2) -> Vec2:
    """v_C (m/s) from the contact velocity v_i (m/s), ω (rad/s), ẑ_i and ẑ_C (m)."""
    rx, ry = z_i[0] + z_c[0], z_i[1] + z_c[1]
    return (v_i[0] + omega * ry, v_i[1] - omega * rx)
