"""Messages per second through InProcessNetwork on line4, as the replay loop drives it.

Each tick: deliver() for every agent, then send() a share from every agent. Prints, for an ideal
plan and for delay+jitter+loss: broadcasts/s, link messages/s (a broadcast on line4 crosses 1.5
links on average) and microseconds per link message; then the cost of one scalar uniform draw
from random.Random and from numpy's Generator (why LinkModel uses random.Random).

    python benchmarks/network_throughput.py [--ticks 50000]
"""

from __future__ import annotations

import argparse
import random
import time
import timeit

import numpy as np

from transport.faults import FaultPlan, LinkFaults
from transport.network import InProcessNetwork

LINE4 = [(1, 2), (2, 3), (3, 4)]
TS = 0.002


def run(plan: FaultPlan, ticks: int) -> tuple[float, int, int]:
    """Seconds spent, broadcasts sent and link messages judged for ``ticks`` replay ticks."""
    net = InProcessNetwork(LINE4, plan)
    agents = net.agents
    share = {"v": 1, "k": 0, "t": 0.0, "omega": 0.0}
    start = time.perf_counter()
    for k in range(ticks):
        t = k * TS
        for a in agents:
            net.deliver(a, t)
        for a in agents:
            net.send(a, t, share)
    elapsed = time.perf_counter() - start
    links = sum(s.sent for s in net.stats().values())
    return elapsed, ticks * len(agents), links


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
    print(f"InProcessNetwork on line4, {args.ticks} ticks (deliver + send for 4 agents per tick)")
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
