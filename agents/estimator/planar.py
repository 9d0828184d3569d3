"""Planar vector helpers shared by the stages: vectors are `(x, y)` tuples of floats.

Plain tuples rather than numpy arrays: the estimator runs thousands of tiny 2-vector operations per
second per agent, where numpy's per-call overhead would dominate.
"""

from __future__ import annotations

import math

Vec2 = tuple[float, float]
ZERO: Vec2 = (0.0, 0.0)


def rotate(v: Vec2, angle: float) -> Vec2:
    """`R(angle) v`, angle in rad."""
    c, s = math.cos(angle), math.sin(angle)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1])
