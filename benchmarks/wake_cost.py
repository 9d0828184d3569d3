"""What a wake-up costs the estimator: CPU per agent-step, run straight through or in bursts.

    python benchmarks/wake_cost.py [--topology line4] [--sleep-ms 16] [--bursts 8,32,128,512]

Offline replay of a simulated run (`agents.runtime.replay`, this interpreter's install: the
compiled build if installed so), once straight through and once per burst size: after every B
ticks of all agents the replay sleeps `--sleep-ms`, as a live agent sleeps between the rig's
batches (B = 8 at `agents up`'s default, 16 ms apart at 500 Hz). The CPU time of the steps is the
same work each time; what changes is only that the CPU went idle in between. On the 2-core
virtual machines of CI a 16 ms idle made the next half millisecond of work about 2.5 times as
costly (README, "Live"): the live system's CPU is mostly this, not its messages.
"""

from __future__ import annotations

import argparse
import statistics
import time

from agents.estimator import preset
from agents.runtime.replay import replay
from agents.runtime.simulate import simulate_load
from agents.runtime.tick import Tick
from hardware.sim.load import LoadParams
from topologies import Topology, load_topology

RATE_HZ = 500.0


def cpu_per_step_us(topo: Topology, ticks: list[Tick], burst: int | None, sleep_s: float) -> float:
    """CPU µs per agent-step of replaying `ticks`, sleeping `sleep_s` after every `burst` ticks
    (None: straight through)."""

    def pause(done: int) -> None:
        if burst is not None and done % burst == 0:
            time.sleep(sleep_s)

    config = preset("default").with_rate(RATE_HZ)
    started = time.process_time()
    replay(ticks, topo, config, batch_ticks=8, on_tick=pause)
    return (time.process_time() - started) / (len(ticks) * topo.n) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--topology", default="line4")
    ap.add_argument("--duration", type=float, default=8.0, help="simulated seconds per replay")
    ap.add_argument("--sleep-ms", type=float, default=16.0)
    ap.add_argument("--bursts", default="8,32,128,512", help="ticks between sleeps")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    topo = load_topology(args.topology)
    run = simulate_load(LoadParams.random(3, topo.n), topo.agents, duration_s=args.duration,
                        rate_hz=RATE_HZ, seed=5)
    ticks = list(run.ticks)
    bursts = [int(b) for b in args.bursts.split(",")]
    sleep_s = args.sleep_ms / 1e3
    print(f"{topo.name}, {len(ticks)} ticks x {topo.n} agents, replay at --batch 8; CPU per "
          f"agent-step (median of {args.repeats}):", flush=True)
    straight = statistics.median(cpu_per_step_us(topo, ticks, None, 0.0)
                                 for _ in range(args.repeats))
    print(f"  straight through: {straight:.1f} us", flush=True)
    for burst in bursts:
        cost = statistics.median(cpu_per_step_us(topo, ticks, burst, sleep_s)
                                 for _ in range(args.repeats))
        print(f"  {burst} ticks ({burst * topo.n} agent-steps) then {args.sleep_ms:g} ms idle: "
              f"{cost:.1f} us, {cost / straight:.2f}x", flush=True)


if __name__ == "__main__":
    main()
