"""How well the load followed the desired motion: the summary's ``tracking`` (docs/control.md).

Fed, at the rig's ticks, the true v_C and ω, the desired ones and whether every agent was under
control then; reports RMS |v_C − v_C^d| (m/s) and |ω − ω^d| (rad/s) over the controlled part of
the run and over its last `window_s` seconds, with the saturation counts the rig reported. Pure:
the live supervisor and the offline closed loop score the same way.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from agents.estimator.planar import Vec2


@dataclass
class TrackingScore:
    """Running squared errors; `window_s` is the "last part" of the summary (s)."""

    window_s: float = 20.0
    controlled_from: float | None = None
    _sum_v: float = 0.0
    _sum_w: float = 0.0
    _count: int = 0
    _recent: deque[tuple[float, float, float]] = field(default_factory=deque)
    _recent_v: float = 0.0  # the sums over _recent, kept as it moves
    _recent_w: float = 0.0
    saturated: dict[str, int] = field(default_factory=dict)

    def add(self, t: float, v_c: Vec2, omega: float, v_d: Vec2, omega_d: float,
            controlled: bool) -> None:
        """One sample at rig time t (s); only samples under control count."""
        if not controlled:
            return
        ev = math.hypot(v_c[0] - v_d[0], v_c[1] - v_d[1])
        ew = omega - omega_d
        if not (math.isfinite(ev) and math.isfinite(ew)):
            return
        if self.controlled_from is None:
            self.controlled_from = t
        self._sum_v += ev * ev
        self._sum_w += ew * ew
        self._count += 1
        recent = self._recent
        recent.append((t, ev * ev, ew * ew))
        self._recent_v += ev * ev
        self._recent_w += ew * ew
        while recent and recent[0][0] < t - self.window_s:
            _, old_v, old_w = recent.popleft()
            self._recent_v -= old_v
            self._recent_w -= old_w

    def to_dict(self) -> dict[str, Any]:
        """The summary's ``tracking`` block (m/s, rad/s, s)."""
        out: dict[str, Any] = {"controlled_from_s": self.controlled_from,
                               "window_s": self.window_s, "samples": self._count,
                               "saturated": dict(self.saturated)}
        if self._count:
            out["rms_v_all"] = math.sqrt(self._sum_v / self._count)
            out["rms_omega_all"] = math.sqrt(self._sum_w / self._count)
            n = len(self._recent)
            out["rms_v_last"] = math.sqrt(max(self._recent_v, 0.0) / n)
            out["rms_omega_last"] = math.sqrt(max(self._recent_w, 0.0) / n)
        else:
            out.update(rms_v_all=None, rms_omega_all=None, rms_v_last=None, rms_omega_last=None)
        return out
