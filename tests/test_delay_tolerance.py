"""The team ledger (agents/estimator/ledger.py): exact team sums and centroid whatever the network
does to the records, and the estimator's accuracy through delay, jitter, loss and a partition
(issue: estimates that do not depend on the network)."""

from __future__ import annotations

import random
from itertools import pairwise

import pytest

from agents.estimator.ledger import Ledger, centroid_coefficients
from agents.runtime.accuracy import run_case
from agents.runtime.targets import NOISE_FREE_TARGETS
from topologies import load_topology
from transport.faults import FaultPlan, GilbertElliott, LinkFaults, Partition


def _team_records(n: int, ticks: int, rng: random.Random) -> tuple[list, list[tuple[float, ...]]]:
    """Every agent's records over `ticks` ticks of random forces, and the per-tick team sums."""
    own = [Ledger(a, n) for a in range(1, n + 1)]
    records, per_tick = [], []
    for k in range(ticks):
        total = [0.0, 0.0, 0.0]
        for a, led in enumerate(own, start=1):
            f = (rng.uniform(-2, 2), rng.uniform(-2, 2))
            eta = rng.uniform(-1, 1)
            total = [total[0] + f[0], total[1] + f[1], total[2] + eta]
            rec = led.add_own(k, f, eta, True, {(a % n) + 1: (0.1 * a, 0.2)})
            if rec is not None:
                records.append(rec)
        per_tick.append(tuple(total))
    return records, per_tick


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_team_sums_are_exact_under_loss_reordering_and_duplicates(seed: int) -> None:
    rng = random.Random(seed)
    n, ticks = 4, 400
    records, per_tick = _team_records(n, ticks, rng)
    # Deliver a shuffled, lossy, duplicated stream: a block survives if any record carrying it does.
    stream = [r for r in records if rng.random() > 0.4] * 2
    rng.shuffle(stream)
    ledger = Ledger(9, n)
    intervals = []
    for chunk in range(0, len(stream), 7):
        ledger.merge(stream[chunk:chunk + 7])
        intervals += ledger.intervals()
    assert intervals, "no interval completed"
    B = ledger.block_ticks
    for iv in intervals:
        assert iv.valid
        lo, hi = (iv.first + 1) * B, (iv.last + 1) * B
        exact = [sum(row[c] for row in per_tick[lo:hi]) for c in range(3)]
        assert iv.ticks == hi - lo
        assert iv.total == pytest.approx(exact, abs=1e-9)
    # Consecutive intervals tile the ticks: nothing counted twice, nothing skipped.
    for a, b in pairwise(intervals):
        assert b.first == a.last


def test_a_restarted_agent_makes_the_interval_over_its_restart_invalid() -> None:
    n = 2
    a1, a2 = Ledger(1, n), Ledger(2, n)
    seen = Ledger(1, n)
    for k in range(40):
        for led in (a1, a2):
            rec = led.add_own(k, (1.0, 0.0), 0.0, True, {})
            if rec is not None:
                seen.merge([rec])
    assert all(iv.valid for iv in seen.intervals())
    a2 = Ledger(2, n)  # restarts: its running sums begin again
    for k in range(40, 80):
        for led in (a1, a2):
            rec = led.add_own(k, (1.0, 0.0), 0.0, True, {})
            if rec is not None:
                seen.merge([rec])
    later = seen.intervals()
    assert [iv.valid for iv in later].count(False) == 1
    assert all(iv.total[0] == pytest.approx(2.0 * iv.ticks) for iv in later if iv.valid)


def test_records_from_more_agents_than_the_team_has_are_rejected() -> None:
    led = Ledger(1, 2)
    for origin in (1, 2, 3):
        other = Ledger(origin, 2)
        for k in range(10):
            rec = other.add_own(k, (0.0, 0.0), 0.0, False, {})
        led.merge([rec])
    assert sorted(led.latest) == [1, 2] and led.rejected == 1


@pytest.mark.parametrize("topology", ["line:5", "ring:6", "star:5", "grid:2x3", "random:7:0.5:3"])
def test_centroid_coefficients_recover_the_centroid_offsets(topology: str) -> None:
    topo = load_topology(topology)
    rng = random.Random(len(topology))
    p = {a: (rng.uniform(-1, 1), rng.uniform(-1, 1)) for a in topo.agents}
    gx = sum(v[0] for v in p.values()) / topo.n
    gy = sum(v[1] for v in p.values()) / topo.n
    edges = [(min(a, b), max(a, b)) for a, b in topo.edges]
    for me in topo.agents:
        coeffs = centroid_coefficients(me, topo.agents, edges)
        x = sum(c * (p[a][0] - p[b][0]) for (a, b), c in coeffs.items())
        y = sum(c * (p[a][1] - p[b][1]) for (a, b), c in coeffs.items())
        assert (x, y) == pytest.approx((p[me][0] - gx, p[me][1] - gy), abs=1e-9)


def _worst_after(topology: str, load: str | int, plan: FaultPlan, since: float) -> dict[str, float]:
    """Worst agent's maximum error per quantity from `since` to the end of a 60 s noise-free run."""
    return run_case(topology, load, 0.0, plan=plan, window_s=60.0 - since)


# Twice the noise-free targets (the bound under faults), ω at the present included: stage 6
# predicts it over the delay (docs/delay-tolerance.md).
_FAULTY = {q: 2 * v for q, v in NOISE_FREE_TARGETS.items()}


@pytest.mark.slow
@pytest.mark.parametrize(("topology", "load", "faults"), [
    ("line4", "rospo", LinkFaults(delay=0.1, jitter=0.02, drop=0.3)),
    ("ring:5", 2, LinkFaults(delay=0.05, jitter=0.01, burst=GilbertElliott(p=0.05, r=0.3))),
])
def test_noise_free_accuracy_through_delay_and_loss(topology, load, faults) -> None:
    worst = _worst_after(topology, load, FaultPlan(default=faults, seed=3), since=55.0)
    for q, bound in _FAULTY.items():
        assert worst[q] <= bound, (q, worst[q], bound)


@pytest.mark.slow
def test_a_partition_heals_without_a_restart() -> None:
    cut = Partition(at=40.0, until=45.0, cut=frozenset([frozenset([2, 3])]))
    worst = _worst_after("line4", "rospo", FaultPlan(partitions=(cut,), seed=3), since=50.0)
    for q, bound in _FAULTY.items():
        assert worst[q] <= bound, (q, worst[q], bound)
    assert worst["omega"] <= NOISE_FREE_TARGETS["omega"]
