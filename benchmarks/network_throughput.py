"""Messages per second through the receivers' delivery queues on line4, as replay drives them.

Each tick: due() for every agent, then every agent's share arrive()s at each neighbour's queue.
Prints, for an ideal plan and for delay+jitter+loss: broadcasts/s, link messages/s (a broadcast
on line4 crosses 1.5 links on average) and microseconds per link message; then the cost of one
scalar uniform draw from random.Random and from numpy's Generator (why LinkModel uses
random.Random).

    python benchmarks/network_throughput.py [--ticks 50000]
"""

from __future__ import annotations

import argparse
import random
import time
import timeit

import numpy as np

from transport.delivery import DeliveryQueue
from transport.faults import FaultPlan, LinkFaults

NEIGHBOURS = {1: (2,), 2: (1, 3), 3: (2, 4), 4: (3,)}
TS = 0.002


def run(plan: FaultPlan, ticks: int) -> tuple[float, int, int]:
    """Seconds spent, broadcasts sent and link messages judged for ``ticks`` replay ticks."""
    queues = {a: DeliveryQueue(a, sources, plan) for a, sources in NEIGHBOURS.items()}
    fan_out = {a: [queues[j] for j in sources] for a, sources in NEIGHBOURS.items()}
    share = {"v": 1, "k": 0, "t": 0.0, "omega": 0.0}
    start = time.perf_counter()
    for k in range(ticks):
        t = k * TS
        for queue in queues.values():
            queue.due(t, k)
        for a, receivers in fan_out.items():
            for queue in receivers:
                queue.arrive(a, t, k, share)
    elapsed = time.perf_counter() - start
    links = sum(s.sent for q in queues.values() for s in q.stats().values())
    return elapsed, ticks * len(queues), links


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=50_000)
    args = parser.parse_args()

    plans = {
        "ideal": FaultPlan(seed=1),
        "delay 10ms jitter 2ms uniform drop 0.1": FaultPlan(
            default=LinkFaults(delay=0.010, jitter=0.002, drop=0.1), seed=1
        ),
        "delay 10ms jitter 2ms normal drop 0.1 reorder": FaultPlan(
            default=LinkFaults(delay=0.010, jitter=0.002, distribution="normal", drop=0.1,
                               reorder=True),
            seed=1,
        ),
    }
    print(f"delivery queues on line4, {args.ticks} ticks (due + arrive for 4 agents per tick)")
    for name, plan in plans.items():
        elapsed, broadcasts, links = run(plan, args.ticks)
        print(
            f"  {name:48s} {broadcasts / elapsed:10.0f} broadcasts/s "
            f"{links / elapsed:10.0f} link msgs/s {elapsed / links * 1e6:6.2f} µs/link msg "
            "(incl. deliver)"
        )

    n = 200_000
    rng = random.Random(1)
    gen = np.random.default_rng(np.random.SeedSequence([1, 1, 2]))
    t_py = timeit.timeit(rng.random, number=n) / n
    t_np = timeit.timeit(gen.random, number=n) / n
    print(f"scalar uniform draw: random.Random {t_py * 1e9:.0f} ns, numpy Generator "
          f"{t_np * 1e9:.0f} ns ({t_np / t_py:.1f}x)")


if __name__ == "__main__":
    main()
