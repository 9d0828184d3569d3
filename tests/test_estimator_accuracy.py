"""End-to-end accuracy of the default estimator on simulated loads (the foundation issue's targets).

60 s at 500 Hz on an ideal network, errors of every agent over the last 5 s: the maximum without
noise, the RMS with white contact-velocity noise of σ = 5 mm/s per axis. Several geometries,
masses and agent counts, not one tuned example. The cases run in two worker processes.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import pytest

from agents.runtime.accuracy import CASES, run_case
from agents.runtime.targets import NOISE_FREE_TARGETS, NOISY_TARGETS


@pytest.fixture(scope="module")
def results() -> dict:
    with ProcessPoolExecutor(max_workers=2) as pool:
        futures = {case: pool.submit(run_case, *case) for case in CASES}
        futures["thesis"] = pool.submit(run_case, "line4", "rospo", 0.005, "thesis")
        return {case: f.result() for case, f in futures.items()}


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[f"{t}-{ld}-{n}" for t, ld, n in CASES])
def test_accuracy_targets(results: dict, case: tuple) -> None:
    errors = results[case]
    targets = NOISE_FREE_TARGETS if case[2] == 0 else NOISY_TARGETS
    over = {q: (errors[q], targets[q]) for q in targets if not errors[q] <= targets[q]}
    assert not over, f"{case}: error above target (error, target): {over}"


@pytest.mark.slow
def test_thesis_preset_misses_by_a_wide_margin(results: dict) -> None:
    """The thesis's own choices (differenced mass regression, fixed observer gains, ...) under the
    same noise: J and m far outside the targets that the default meets."""
    thesis = results["thesis"]
    default = results[("line4", "rospo", 0.005)]
    assert thesis["J"] > 2 * NOISY_TARGETS["J"] and thesis["m"] > 2 * NOISY_TARGETS["m"]
    assert thesis["J"] > 20 * default["J"] and thesis["m"] > 20 * default["m"]
