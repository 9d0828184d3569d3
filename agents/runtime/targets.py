"""The accuracy asked of the estimator, per quantity, defined once: the accuracy tests and
benchmarks assert and print it, the fault sweep measures convergence and tolerated loss and delay
against it, and the reports draw it as the target line.

Errors are those of :mod:`agents.runtime.scoring` (absolute for ω in rad/s, ẑ_i, ẑ_C in m and v_C
in m/s; relative for J and m), of the worst agent over the final window of a run:

- :data:`NOISE_FREE_TARGETS`: its maximum, on an ideal network, without sensor noise;
- :data:`NOISY_TARGETS`: its RMS, on an ideal network, with realistic contact-velocity noise
  (σ = 5 mm/s per axis). The sweep and the reports judge network faults against these: a fault
  that keeps the error within them costs no more accuracy than the sensors already do, whereas
  "2× the ideal-network error" would call a 1 µrad/s ω error a failure on a noise-free run.

:data:`LABELS` are the symbols the tables and plots that show these targets name the quantities by.
"""

from __future__ import annotations

NOISE_FREE_TARGETS: dict[str, float] = {"omega": 1e-3, "z": 2e-3, "z_c": 5e-3, "J": 0.01,
                                        "m": 0.01, "v_c": 5e-3}
NOISY_TARGETS: dict[str, float] = {"omega": 8e-3, "z": 5e-3, "z_c": 0.015, "J": 0.05, "m": 0.05,
                                   "v_c": 0.02}

LABELS: dict[str, str] = {"omega": "ω", "z": "ẑ_i", "z_c": "ẑ_C", "J": "J", "m": "m",
                          "v_c": "v_C"}
