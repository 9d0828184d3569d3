"""Accuracy through a faulty network (the README's delay table): offline replay of simulated runs,
worst agent over the last 5 s of 60 s (maximum without noise, RMS with σ_v = 5 mm/s).

    python benchmarks/delay_tolerance.py [--estimator default|thesis] [--batch B]

`--batch B`: messages of B ticks, as `agents up --batch B` sends them (one share per batch: a lost
message loses the batch). Default 1, the README's delay table.

Uses both cores; a few minutes.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

from agents.runtime.accuracy import UNITS, run_case
from transport.faults import FaultPlan, GilbertElliott, LinkFaults, Partition

# (topology, load, σ_v, description, faults, partition)
CASES = [
    ("line4", "rospo", 0.0, "ideal", LinkFaults(), None),
    ("line4", "rospo", 0.0, "50 ms", LinkFaults(delay=0.05), None),
    ("line4", "rospo", 0.0, "100 ± 20 ms, 30 % loss", LinkFaults(delay=0.1, jitter=0.02, drop=0.3),
     None),
    ("line4", "rospo", 0.0, "20 ms, bursts p 0.05 r 0.3",
     LinkFaults(delay=0.02, burst=GilbertElliott(p=0.05, r=0.3)), None),
    ("line4", "rospo", 0.0, "5 s partition 2|3 at 30 s", LinkFaults(), (30.0, 35.0, [(2, 3)])),
    ("ring:5", 2, 0.0, "50 ms", LinkFaults(delay=0.05), None),
    ("ring:5", 2, 0.0, "100 ± 20 ms, 30 % loss", LinkFaults(delay=0.1, jitter=0.02, drop=0.3), None),
    ("line:8", 5, 0.0, "100 ± 20 ms, 30 % loss", LinkFaults(delay=0.1, jitter=0.02, drop=0.3), None),
    ("star:6", 3, 0.0, "50 ± 10 ms, bursts", LinkFaults(delay=0.05, jitter=0.01,
                                                        burst=GilbertElliott(p=0.05, r=0.3)), None),
    ("random:8:0.4:2", 4, 0.0, "100 ms, 30 % loss", LinkFaults(delay=0.1, drop=0.3), None),
    ("line4", "rospo", 0.005, "ideal", LinkFaults(), None),
    ("line4", "rospo", 0.005, "100 ms, 30 % loss", LinkFaults(delay=0.1, drop=0.3), None),
    ("line4", "rospo", 0.005, "200 ± 40 ms, 50 % loss", LinkFaults(delay=0.2, jitter=0.04, drop=0.5),
     None),
    ("random:8:0.4:2", 4, 0.005, "100 ms, 30 % loss", LinkFaults(delay=0.1, drop=0.3), None),
]


def run(case: tuple, estimator: str, batch: int = 1) -> dict[str, float]:
    topology, load, noise, _, faults, partition = case
    parts = ()
    if partition is not None:
        at, until, cut = partition
        parts = (Partition(at=at, until=until, cut=frozenset(frozenset(c) for c in cut)),)
    plan = FaultPlan(default=faults, partitions=parts, seed=3)
    return run_case(topology, load, noise, estimator, plan=plan, batch_ticks=batch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estimator", default="default")
    parser.add_argument("--batch", type=int, default=1, help="ticks per message (default 1)")
    args = parser.parse_args()
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(run, CASES, [args.estimator] * len(CASES),
                                [args.batch] * len(CASES)))
    head = " | ".join(f"{name} {unit}" for name, _, unit in UNITS.values())
    print(f"| case | noise | network | {head} |")
    print("|" + "---|" * (3 + len(UNITS)))
    for case, res in zip(CASES, results):
        topology, load, noise, desc = case[:4]
        cells = " | ".join(f"{res[q] * s:.3g}" for q, (_, s, _) in UNITS.items())
        print(f"| {topology} ({load}) | {noise * 1e3:g} mm/s | {desc} | {cells} |")


if __name__ == "__main__":
    main()
