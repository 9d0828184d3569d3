"""A fault sweep's rows aggregated over seeds: the median and range of a metric per (loss rate,
delay), the largest tolerated loss or delay, and the rows grouped by the settings that vary
besides those (estimator, jitter, distribution, burst). Rows are runs.csv's, as text
(:func:`agents.formats.sweep_store.read_rows`)."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from agents.formats.sweep_store import as_float

# Settings that make separate plots and sections (drop and delay are the plots' axes; the seed
# their spread).
VARIANT_COLUMNS = ("jitter_ms", "distribution", "burst", "estimator")


@dataclass(frozen=True)
class Spread:
    """Median and range over seeds (nan values, i.e. failed runs, left out)."""

    median: float
    low: float
    high: float
    n: int


def spread(values: Iterable[float]) -> Spread:
    """The Spread of `values` (n = 0 and nan statistics if none is a number)."""
    vals = sorted(v for v in values if not math.isnan(v))
    if not vals:
        return Spread(math.nan, math.nan, math.nan, 0)
    return Spread(statistics.median(vals), vals[0], vals[-1], len(vals))


def grid_spread(rows: Iterable[Mapping[str, str]], metric: str
                ) -> dict[tuple[float, float], Spread]:
    """(drop, delay_ms) -> spread over seeds of `metric`, for successful rows."""
    groups: dict[tuple[float, float], list[float]] = {}
    for r in rows:
        if not r["error"]:
            groups.setdefault((as_float(r["drop"]), as_float(r["delay_ms"])), []).append(
                as_float(r[metric]))
    return {k: spread(v) for k, v in sorted(groups.items())}


def tolerated(medians: Sequence[tuple[float, float]], target: float) -> float | None:
    """The largest x of ascending (x, median) pairs up to which every median is within
    `target`; None if the first already is not."""
    best = None
    for x, med in medians:
        if not med <= target:  # nan (no successful run) counts as not within
            break
        best = x
    return best


def variants(rows: Sequence[Mapping[str, str]]) -> list[tuple[str, list[Mapping[str, str]]]]:
    """Rows grouped by the settings other than drop, delay and seed: (label, rows) in first-seen
    order; the label names only the settings that vary ('' when there is one group)."""
    varying = [c for c in VARIANT_COLUMNS if len({r[c] for r in rows}) > 1]
    groups: dict[tuple[str, ...], list[Mapping[str, str]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[c] for c in varying), []).append(r)
    return [(", ".join(f"{c} {v or 'off'}" for c, v in zip(varying, key)), members)
            for key, members in groups.items()]

