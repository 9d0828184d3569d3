"""A fixed-resolution latency histogram: O(1) to add, percentiles on demand, bounded memory."""

from __future__ import annotations

BIN_S = 10e-6  # 10 µs resolution
MAX_BINS = 5_000  # up to 50 ms; slower ones land in the last bin (the max is kept exactly)


class LatencyHistogram:
    __slots__ = ("bins", "count", "max_s")

    def __init__(self) -> None:
        self.bins = [0] * MAX_BINS
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        i = int(seconds / BIN_S)
        self.bins[0 if i < 0 else i if i < MAX_BINS else MAX_BINS - 1] += 1
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def percentile_ms(self, q: float) -> float | None:
        """The q-th percentile (0-100) in ms, at the upper edge of its bin; None when empty."""
        if not self.count:
            return None
        rank = max(1, int(q / 100.0 * self.count + 0.5))
        seen = 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen >= rank:
                return (i + 1) * BIN_S * 1e3
        return self.max_s * 1e3

    def to_dict(self) -> dict[str, float | None]:
        return {"p50": self.percentile_ms(50), "p99": self.percentile_ms(99),
                "max": self.max_s * 1e3 if self.count else None}
