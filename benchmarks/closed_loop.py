"""Closed-loop tracking (the README's control table): every agent learns the load, takes over and
steers it along a trajectory, offline on the simulated rig (agents.runtime.closed_loop, what
`agents up --control` runs live), on its own estimates and, for comparison, with the oracle
(the same law on the truth). RMS |v_C − v_C^d| and |ω − ω^d| over the last 30 s of 100 s.

    python benchmarks/closed_loop.py [--duration 100] [--only line4] [--seeds 5] [--batch B]

`--seeds N` runs the ROSPO case (mocap noise, network faults) over rig seeds 1..N, the network's
fault seed 2 + the rig's (seed 1 is the README's run), to show how much of a result is the noise
draw. Uses both cores; about ten minutes with the compiled build.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

from agents.estimator import preset
from agents.runtime.closed_loop import run_closed_loop
from agents.runtime.control_link import ControlOptions
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport.faults import FaultPlan, LinkFaults

CIRCLE = "circle:0.4:31.4:0.4"  # |v^d| 8 cm/s, turning at 0.4 rad/s
DELAYED = LinkFaults(delay=0.03, jitter=0.005, drop=0.1)

# (topology, rig profile, network description, faults, load seed or None for the ROSPO platform)
CASES = [
    ("line4", "ideal", "ideal", LinkFaults(), None),
    ("line4", "ideal", "30 ± 5 ms, 10 % loss", DELAYED, None),
    ("line4", "rospo", "30 ± 5 ms, 10 % loss", DELAYED, None),
    ("ring:5", "ideal", "ideal", LinkFaults(), 2),
    ("line:8", "ideal", "ideal", LinkFaults(), 5),
]


def run(case: tuple, oracle: bool, duration: float, rig_seed: int = 1,
        batch: int | None = None) -> tuple[dict, float]:
    topology, profile, _, faults, seed = case
    topo = load_topology(topology)
    params = LoadParams.random(seed, topo.n) if seed is not None else None
    start = time.perf_counter()
    result = run_closed_loop(topo, preset("default").with_rate(500.0),
                             ControlOptions(trajectory=CIRCLE, oracle=oracle),
                             duration_s=duration, profile=profile, params=params, seed=rig_seed,
                             plan=FaultPlan(default=faults, seed=rig_seed + 2), window_s=30.0,
                             **({} if batch is None else {"batch_ticks": batch}))
    return result.tracking, time.perf_counter() - start


def _mm(x: float | None) -> str:
    return "never" if x is None else f"{1e3 * x:.3g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=100.0, help="rig time per run, s")
    parser.add_argument("--only", help="run the cases of this topology only")
    parser.add_argument("--seeds", type=int, default=1,
                        help="run the ROSPO case over rig seeds 1..N (mocap noise, faults)")
    parser.add_argument("--batch", type=int, help="ticks per message (default: agents up's)")
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    cases = [c for c in CASES if args.only is None or c[0] == args.only]
    jobs = [(c, oracle, s) for c in cases for s in range(1, (args.seeds if c[1] == "rospo" else 1) + 1)
            for oracle in (False, True)]
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(run, [j[0] for j in jobs], [j[1] for j in jobs],
                                [args.duration] * len(jobs), [j[2] for j in jobs],
                                [args.batch] * len(jobs)))
    batch = "agents up's default" if args.batch is None else args.batch
    print(f"trajectory {CIRCLE}, {args.duration:g} s, --batch {batch}, RMS over the last 30 s")
    print("| topology | rig (seed) | network | law on | switched at s | v mm/s | ω mrad/s | "
          "saturated | wall s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (case, oracle, rig_seed), (tr, wall) in zip(jobs, results):
        topology, profile, desc = case[:3]
        sat = ", ".join(f"{k} {v}" for k, v in tr["saturated"].items()) or "-"
        start = tr["controlled_from_s"]
        print(f"| {topology} | {profile} ({rig_seed}) | {desc} | "
              f"{'truth (oracle)' if oracle else 'estimates'} "
              f"| {'never' if start is None else f'{start:.1f}'} | {_mm(tr['rms_v_last'])} | "
              f"{_mm(tr['rms_omega_last'])} | {sat} | {wall:.0f} |")


if __name__ == "__main__":
    main()
