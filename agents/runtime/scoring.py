"""Estimation errors against ground truth: per tick, and summarised over the end of a run.

Errors are absolute for ω (rad/s), z_i, z_C (m) and v_C (m/s) — vector errors are Euclidean norms
— and relative for J and m, as in the run summary of docs/design.md. A quantity the agent has not
estimated yet counts as missing (inf over a window, None at a tick).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from agents.estimator.messages import Estimate
from hardware.sim.load import Truth

QUANTITIES = ("omega", "z", "z_c", "J", "m", "v_c")


def estimate_errors(e: Estimate, truth: Truth, index: int) -> dict[str, float | None]:
    """Errors of agent e.agent's estimate; `index` is its contact's position in truth.z."""

    def vec(a: tuple[float, float] | None, b: tuple[float, float]) -> float | None:
        return None if a is None else math.hypot(a[0] - b[0], a[1] - b[1])

    return {
        "omega": None if e.omega is None else abs(e.omega - truth.omega),
        "z": vec(e.z, truth.z[index]),
        "z_c": vec(e.z_c, truth.z_c),
        "J": None if e.J is None else abs(e.J - truth.J) / truth.J,
        "m": None if e.m is None else abs(e.m - truth.m) / truth.m,
        "v_c": vec(e.v_c, truth.v_c),
    }


@dataclass
class ErrorWindow:
    """Accumulates one agent's errors over the final `window_s` seconds of a run."""

    start_t: float
    sq: dict[str, float] = field(default_factory=lambda: dict.fromkeys(QUANTITIES, 0.0))
    peak: dict[str, float] = field(default_factory=lambda: dict.fromkeys(QUANTITIES, 0.0))
    count: int = 0
    last: dict[str, float | None] = field(default_factory=dict)

    def add(self, t: float, errors: dict[str, float | None]) -> None:
        self.last = errors
        if t < self.start_t:
            return
        self.count += 1
        for q in QUANTITIES:
            err = errors[q]
            if err is None:
                err = math.inf
            self.sq[q] += err * err
            self.peak[q] = max(self.peak[q], err)

    def rms(self) -> dict[str, float]:
        return {q: math.sqrt(self.sq[q] / self.count) if self.count else math.inf
                for q in QUANTITIES}

    def max(self) -> dict[str, float]:
        return dict(self.peak) if self.count else dict.fromkeys(QUANTITIES, math.inf)


def worst(windows: Iterable[ErrorWindow], kind: str = "max") -> dict[str, float]:
    """Worst agent per quantity (kind "max" or "rms")."""
    out = dict.fromkeys(QUANTITIES, 0.0)
    for w in windows:
        vals = w.max() if kind == "max" else w.rms()
        for q in QUANTITIES:
            out[q] = max(out[q], vals[q])
    return out
