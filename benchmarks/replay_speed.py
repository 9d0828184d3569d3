"""Replay speed: agent-steps per second of `agents replay` on this machine, and the cost per stage.

    python benchmarks/replay_speed.py            # 60 s, 4 agents (line4), ROSPO load, σ = 5 mm/s

Prints (1) the end-to-end time of the CLI on a 60 s measurement CSV — start-up, CSV parsing and
estimate writing included — (2) the estimator-only rate of the replay engine, and (3) microseconds
per agent-step for each stage, measured by timing the stage functions inside a replay (the timing
overhead of the probes, measured on an empty probe, is subtracted).

(1) and (2) run the installed build: mypyc-compiled after `pip install .` (setup.py), else pure
Python. Compiled code calls the stages directly, past any probe, so (3) always runs the checkout's
.py files (a child process with PYTHONPATH on the checkout), and also gives their engine rate.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agents.estimator import agent as agent_mod
from agents.estimator import centroid, consensus, edge, mass, observer, omega, preset
from agents.runtime.replay import replay
from agents.runtime.simulate import simulate_load
from hardware.sim.load import LoadParams
from topologies import load_topology

STAGES = [
    ("stages 1-3 edge sample (ż, y, d, sign)", edge.EdgeEstimator, "add_sample"),
    ("stage 4 edge vector ẑ_ij", edge.EdgeEstimator, "z_at"),
    ("stage 4 antisymmetrisation", agent_mod.AgentEstimator, "_antisymmetric_edge"),
    ("stage 5 centroid", agent_mod, "centroid_step"),
    ("stage 5 flux balance", centroid.CentroidBalance, "add_flux"),
    ("stage 5 flux repair", centroid.CentroidBalance, "correction"),
    ("stage 6 ω predictor", omega.RatePredictor, "update"),
    ("stages 7-8 consensus (balanced)", consensus.BalancedCascade, "step"),
    ("stage 9 observer", observer.KalmanCoMObserver, "step"),
    ("stage 10 v_C", agent_mod, "com_velocity"),
    ("stage 11 mass", mass.FilteredMassRegression, "update"),
]


def cli_run(seconds: float, noise: float) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as d:
        meas, est = Path(d) / "meas.csv", Path(d) / "est.csv"
        subprocess.run([sys.executable, "-m", "agents", "sim", str(meas), "--duration",
                        f"{seconds}s", "--noise", str(noise)], check=True, capture_output=True)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "agents", "replay", str(meas), "--out",
                        str(est)], check=True, capture_output=True)
        elapsed = time.perf_counter() - t0
        rows = sum(1 for _ in est.open()) - 1
    return elapsed, rows


def probe_costs(ticks: list, topo: object) -> dict[str, float]:
    """µs per agent-step spent in each stage, net of the probes' own cost."""
    totals: dict[str, int] = {}
    calls: dict[str, int] = {}
    pc = time.perf_counter_ns
    originals = []

    def wrap(owner: object, name: str, label: str) -> None:
        f = getattr(owner, name)
        originals.append((owner, name, f))

        def probe(*a: object, **k: object) -> object:
            t0 = pc()
            r = f(*a, **k)
            totals[label] = totals.get(label, 0) + pc() - t0
            calls[label] = calls.get(label, 0) + 1
            return r
        setattr(owner, name, probe)

    def nothing() -> None:
        return None

    holder = type("Holder", (), {"f": staticmethod(nothing)})
    wrap(holder, "f", "empty")
    for _ in range(200_000):
        holder.f()
    probe_ns = totals.pop("empty") / calls.pop("empty")
    for label, owner, name in STAGES:
        wrap(owner, name, label)
    try:
        result = replay(ticks, topo, preset("default"))  # type: ignore[arg-type]
    finally:
        for owner, name, f in reversed(originals):
            setattr(owner, name, f)
    steps = result.ticks * len(result.final)
    return {label: max(totals.get(label, 0) - calls.get(label, 0) * probe_ns, 0) / steps / 1e3
            for label, _, _ in STAGES}


ROOT = Path(__file__).resolve().parents[1]
COMPILED = not agent_mod.__file__.endswith(".py")


def engine_rate(ticks: list, topo: object) -> float:
    """Best of three: seconds for one replay of `ticks`."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        replay(ticks, topo, preset("default"))  # type: ignore[arg-type]
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--noise", type=float, default=0.005)
    ap.add_argument("--stages", action="store_true", help="only the per-stage costs (pure Python)")
    args = ap.parse_args()
    if COMPILED and args.stages:
        raise SystemExit("--stages needs the .py modules (PYTHONPATH=<checkout>)")
    build = "compiled (mypyc)" if COMPILED else "pure Python"

    if not args.stages:
        elapsed, rows = cli_run(args.seconds, args.noise)
        print(f"agents replay ({build}), {args.seconds:g} s x 4 agents ({rows} estimate rows "
              f"written): {elapsed:.2f} s end to end = {rows / elapsed:,.0f} agent-steps/s")

    topo = load_topology("line4")
    run = simulate_load(LoadParams.rospo(), topo.agents, duration_s=args.seconds, rate_hz=500,
                        vel_noise_std=args.noise, seed=1)
    steps = len(run.ticks) * topo.n
    best = engine_rate(run.ticks, topo)
    print(f"replay engine ({build}; estimators in their agent runtimes, no I/O): "
          f"{steps / best:,.0f} agent-steps/s = {best / steps * 1e6:.1f} us per agent-step")
    if COMPILED:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        subprocess.run([sys.executable, __file__, "--stages", "--seconds", str(args.seconds),
                        "--noise", str(args.noise)], env=env, check=True)
        return

    costs = probe_costs(run.ticks, topo)
    print("\ncost per agent-step, by stage (µs; probe overhead subtracted):")
    for label, _, _ in STAGES:
        print(f"  {label:42s} {costs.get(label, 0.0):6.2f} us")
    accounted = sum(costs.values())
    print(f"  {'everything else (step glue, runtime, bookkeeping)':42s} "
          f"{max(best / steps * 1e6 - accounted, 0.0):6.2f} us")
    print(f"  {'total without probes':42s} {best / steps * 1e6:6.2f} us")


if __name__ == "__main__":
    main()
