"""Wall time of a fault sweep: 5 loss rates × 4 delays × 3 seeds of 30 s line4 runs (60 cells) on
the simulated ROSPO load, with the default 2 worker processes (target: under 10 minutes on a
2-core machine). Prints the total, the per-cell worker time, the cells per minute and the time
of the plots; `--quick` runs 2 × 2 × 1 cells of 5 s instead, to check the script itself.

    python benchmarks/sweep_time.py [--quick] [--workers 2] [--out DIR]

Without --out the sweep goes to a temporary directory (deleted afterwards), so every run starts
from scratch; with --out an existing sweep is resumed (finished cells are not timed again).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from agents.apps.sweep import run_sweep
from agents.apps.sweep_page import render_sweep
from agents.formats.sweep_store import as_float, load_sweep
from agents.runtime.sweep_grid import SimulatedInput, SweepSpec

FULL = SweepSpec(drops=(0.0, 0.05, 0.1, 0.2, 0.3), delays_s=(0.0, 0.005, 0.01, 0.05),
                 seeds=(1, 2, 3), input=SimulatedInput(duration_s=30.0, noise=0.005))
QUICK = SweepSpec(drops=(0.0, 0.1), delays_s=(0.0, 0.01), seeds=(1,),
                  input=SimulatedInput(duration_s=5.0, noise=0.005))
TARGET_S = 600.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 × 2 × 1 cells of 5 s")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="sweep directory (default: a temporary one)")
    args = parser.parse_args()
    spec = QUICK if args.quick else FULL
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        n = len(spec.cells())
        print(f"{n} cells ({spec.describe()}), {spec.input.describe()}, topology {spec.topology}, "
              f"{args.workers} workers on {os.cpu_count()} CPUs")
        started = time.perf_counter()
        result = run_sweep(spec, out, workers=args.workers, plots=False,
                           progress=lambda done, total: print(f"\r{done}/{total}", end="",
                                                              flush=True))
        cells_s = time.perf_counter() - started
        print()
        started = time.perf_counter()
        render_sweep(*load_sweep(out), out)
        plots_s = time.perf_counter() - started
        walls = [as_float(r["wall_s"]) for r in result.rows if not r["error"]]
        total = cells_s + plots_s
        print(f"cells run: {result.ran}, already done: {result.skipped}, failed: {result.failed}")
        print(f"cells: {cells_s:.1f} s wall ({60 * result.ran / cells_s:.1f} cells/min); "
              f"plots and README: {plots_s:.1f} s; total {total:.1f} s")
        if walls:
            print(f"worker time per cell: median {statistics.median(walls):.2f} s, "
                  f"min {min(walls):.2f} s, max {max(walls):.2f} s, sum {sum(walls):.1f} s")
        if not args.quick:
            verdict = "within" if total < TARGET_S else "OVER"
            print(f"target {TARGET_S:.0f} s: {verdict} ({total / TARGET_S:.0%} of it)")


if __name__ == "__main__":
    main()
