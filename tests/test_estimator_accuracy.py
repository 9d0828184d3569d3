"""End-to-end accuracy of the default estimator on simulated loads (the foundation issue's targets).

60 s at 500 Hz on an ideal network, errors of every agent over the last 5 s: the maximum without
noise, the RMS with white contact-velocity noise of σ = 5 mm/s per axis. Several geometries,
masses and agent counts, not one tuned example. The cases run in two worker processes.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import pytest

NOISE_FREE = {"omega": 1e-3, "z": 2e-3, "z_c": 5e-3, "J": 0.01, "m": 0.01, "v_c": 5e-3}
NOISY = {"omega": 8e-3, "z": 5e-3, "z_c": 0.015, "J": 0.05, "m": 0.05, "v_c": 0.02}

# (topology, load: "rospo" or a LoadParams.random seed, noise σ m/s)
CASES = [
    ("line4", "rospo", 0.0),
    ("ring:5", 2, 0.0),       # 4.5 kg
    ("line:8", 5, 0.0),       # 9.2 kg, 8 agents on a path
    ("line:5", 10, 0.0),      # 1.4 kg, |z_C| = 19 cm
    ("line4", "rospo", 0.005),
    ("line:3", 3, 0.005),     # 3 agents, |z_C| = 17 cm
    ("ring:8", 4, 0.005),     # 8 agents
    ("complete4", 6, 0.005),  # 8.2 kg
]


def run_case(topology: str, load: object, noise: float, preset: str = "default") -> dict:
    from agents.estimator import preset as get_preset
    from agents.replay import replay
    from agents.scoring import worst
    from agents.simulate import simulate_load
    from hardware.sim.load import LoadParams
    from topologies import load_topology

    topo = load_topology(topology)
    params = LoadParams.rospo() if load == "rospo" else LoadParams.random(int(load), topo.n)
    run = simulate_load(params, topo.agents, duration_s=60.0, rate_hz=500.0,
                        vel_noise_std=noise, seed=7)
    result = replay(run.ticks, topo, get_preset(preset), truths=run.truths)
    return worst(result.windows.values(), "max" if noise == 0 else "rms")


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
    targets = NOISE_FREE if case[2] == 0 else NOISY
    over = {q: (errors[q], targets[q]) for q in targets if not errors[q] <= targets[q]}
    assert not over, f"{case}: error above target (error, target): {over}"


@pytest.mark.slow
def test_thesis_preset_misses_by_a_wide_margin(results: dict) -> None:
    """The thesis's own choices (differenced mass regression, fixed observer gains, ...) under the
    same noise: J and m far outside the targets that the default meets."""
    thesis = results["thesis"]
    default = results[("line4", "rospo", 0.005)]
    assert thesis["J"] > 2 * NOISY["J"] and thesis["m"] > 2 * NOISY["m"]
    assert thesis["J"] > 20 * default["J"] and thesis["m"] > 20 * default["m"]
