"""One tick of the whole team's measurements: what replay steps and what the readers produce."""

from __future__ import annotations

from dataclasses import dataclass

from agents.estimator.messages import Measurement


@dataclass(slots=True)
class Tick:
    """All agents' measurements of tick k, taken at rig time t (s)."""

    k: int
    t: float
    by_agent: dict[int, Measurement]
