"""Accuracy on simulated loads (the README's table): worst agent per case, last 5 s of 60 s.

    python benchmarks/accuracy.py

Uses both cores. Without noise the maximum error is shown, with σ = 5 mm/s the RMS; targets in
brackets. Also the thesis preset on the noisy ROSPO case.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

from agents.runtime.accuracy import CASES, UNITS, case_params, run_case
from agents.runtime.targets import NOISE_FREE_TARGETS, NOISY_TARGETS


def main() -> None:
    with ProcessPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(run_case, *case) for case in CASES]
        thesis = pool.submit(run_case, "line4", "rospo", 0.005, "thesis")
        results = [f.result() for f in futures]
        thesis_result = thesis.result()
    head = " | ".join(f"{name} {unit}" for name, _, unit in UNITS.values())
    print(f"| case | load | noise | {head} |")
    print("|" + "---|" * (3 + len(UNITS)))
    for noise_level in (0.0, 0.005):
        targets = NOISE_FREE_TARGETS if noise_level == 0 else NOISY_TARGETS
        print("| **target** | | " + ("max" if noise_level == 0 else "RMS, σ 5 mm/s") + " | "
              + " | ".join(f"{targets[q] * s:g}" for q, (_, s, _) in UNITS.items()) + " |")
        for (topo_name, load, noise), res in zip(CASES, results):
            if noise != noise_level:
                continue
            _, params = case_params(topo_name, load)
            desc = f"{params.mass:.1f} kg, J {params.inertia:.2f}"
            print(f"| {topo_name} | {load} ({desc}) | {noise * 1e3:g} mm/s | "
                  + " | ".join(f"{res[q] * s:.3g}" for q, (_, s, _) in UNITS.items()) + " |")
    print("\nthesis preset, line4, ROSPO load, σ 5 mm/s (RMS): "
          + ", ".join(f"{name} {thesis_result[q] * s:.3g} {unit}"
                      for q, (name, s, unit) in UNITS.items()))


if __name__ == "__main__":
    main()
