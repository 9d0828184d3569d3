"""The latency histogram (agents/runtime/latency.py): fine percentiles for a run that keeps up,
numbers (not "50 ms or more") for one that does not."""

from __future__ import annotations

import random

import pytest

from agents.runtime.latency import LatencyHistogram


def filled(values: list[float]) -> LatencyHistogram:
    h = LatencyHistogram()
    for v in values:
        h.add(v)
    return h


def exact_percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[max(1, int(q / 100.0 * len(ordered) + 0.5)) - 1]


@pytest.mark.parametrize("scale_s", [0.004, 0.03, 0.2])
def test_percentiles_are_within_one_bin_of_the_exact_ones(scale_s: float) -> None:
    rng = random.Random(7)
    values = [rng.expovariate(1.0 / scale_s) for _ in range(20_000)]
    h = filled(values)
    for q in (50, 90, 99):
        want = exact_percentile(values, q)
        got = h.percentile_ms(q)
        assert got is not None
        step = 10e-6 if want < 0.05 else 1e-3  # the bin the exact value falls in
        assert want * 1e3 <= got <= (want + step) * 1e3 + 1e-9, (q, want, got)
    assert h.to_dict()["max"] == pytest.approx(max(values) * 1e3)


def test_an_overloaded_runs_p99_is_a_number_past_50_ms() -> None:
    h = filled([0.002] * 90 + [0.094] * 10)
    assert h.percentile_ms(50) == pytest.approx(2.0, abs=0.011)  # a bin's upper edge
    assert h.percentile_ms(99) == pytest.approx(94.0, abs=1.0)


def test_beyond_two_seconds_the_maximum_itself() -> None:
    h = filled([0.001] * 10 + [3.5, 7.25])
    assert h.percentile_ms(100) == pytest.approx(7250.0)
    assert h.percentile_ms(0) == pytest.approx(1.0, abs=0.011)
    h.add(-1e-6)  # a clock step: counted in the first bin, never an error
    assert h.count == 13 and LatencyHistogram().percentile_ms(50) is None
