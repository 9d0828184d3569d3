"""A latency histogram: O(1) to add, percentiles on demand, bounded memory.

10 µs bins up to 50 ms (a run that keeps up), then 1 ms bins up to 2 s, so that an overloaded
run's percentiles are still numbers and not "50 ms or more".
"""

from __future__ import annotations

FINE_S = 10e-6
FINE_BINS = 5_000  # 0 - 50 ms
COARSE_S = 1e-3
COARSE_BINS = 1_950  # 50 ms - 2 s; slower ones land in the last bin (the max is kept exactly)
_FINE_TOP_S = FINE_BINS * FINE_S


class LatencyHistogram:
    __slots__ = ("bins", "count", "max_s")

    def __init__(self) -> None:
        self.bins = [0] * (FINE_BINS + COARSE_BINS)
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        i = int(seconds / FINE_S)
        if i < 0:
            i = 0
        elif i >= FINE_BINS:
            i = FINE_BINS + min(int((seconds - _FINE_TOP_S) / COARSE_S), COARSE_BINS - 1)
        self.bins[i] += 1
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def percentile_ms(self, q: float) -> float | None:
        """The q-th percentile (0-100) in ms, at the upper edge of its bin (the maximum itself in
        the last bin, or where that is lower); None when empty."""
        if not self.count:
            return None
        rank = max(1, int(q / 100.0 * self.count + 0.5))
        seen = 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen >= rank:
                if i == FINE_BINS + COARSE_BINS - 1:
                    return self.max_s * 1e3
                edge = (i + 1) * FINE_S if i < FINE_BINS else \
                    _FINE_TOP_S + (i - FINE_BINS + 1) * COARSE_S
                return min(edge, self.max_s) * 1e3
        return self.max_s * 1e3

    def to_dict(self) -> dict[str, float | None]:
        return {"p50": self.percentile_ms(50), "p99": self.percentile_ms(99),
                "max": self.max_s * 1e3 if self.count else None}
