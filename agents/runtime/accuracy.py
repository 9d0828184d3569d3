"""Accuracy of the estimator on simulated loads: the figures the README reports and the tests assert.

A case is a topology, a load ("rospo" or a `LoadParams.random` seed) and a contact-velocity noise;
its result is the worst agent's error per quantity over the final window — the maximum without
noise, the RMS with it (the foundation issue's definition) — to be held against the targets of
agents.runtime.targets.
"""

from __future__ import annotations

from agents.estimator import preset as get_preset
from agents.runtime.replay import replay
from agents.runtime.scoring import worst
from agents.runtime.simulate import simulate_load
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport.faults import FaultPlan

# (topology, load, noise σ m/s): 1.4-9.2 kg, |z_C| up to 19 cm, 3-8 agents.
CASES: list[tuple[str, str | int, float]] = [
    ("line4", "rospo", 0.0),
    ("ring:5", 2, 0.0),
    ("line:8", 5, 0.0),
    ("line:5", 10, 0.0),
    ("line4", "rospo", 0.005),
    ("line:3", 3, 0.005),
    ("ring:8", 4, 0.005),
    ("complete4", 6, 0.005),
]


def case_params(topology: str, load: str | int) -> tuple[object, LoadParams]:
    topo = load_topology(topology)
    params = LoadParams.rospo() if load == "rospo" else LoadParams.random(int(load), topo.n)
    return topo, params


# How the benchmarks print each quantity: symbol, scale from SI, unit.
UNITS = {"omega": ("ω", 1e3, "mrad/s"), "z": ("z_i", 1e3, "mm"), "z_c": ("z_C", 1e3, "mm"),
         "J": ("J", 100, "%"), "m": ("m", 100, "%"), "v_c": ("v_C", 1e3, "mm/s")}


def run_case(topology: str, load: str | int, noise: float, preset: str = "default",
             duration_s: float = 60.0, seed: int = 7, plan: FaultPlan | None = None,
             window_s: float = 5.0, batch_ticks: int = 1) -> dict[str, float]:
    """Worst agent's error per quantity over the last `window_s` s, through the network `plan`
    (ideal by default), with messages of `batch_ticks` ticks (as `agents up --batch`)."""
    topo, params = case_params(topology, load)
    run = simulate_load(params, topo.agents, duration_s=duration_s, rate_hz=500.0,  # type: ignore[attr-defined]
                        vel_noise_std=noise, seed=seed)
    result = replay(run.ticks, topo, get_preset(preset), plan=plan, truths=run.truths,  # type: ignore[arg-type]
                    window_s=window_s, batch_ticks=batch_ticks)
    assert result.windows is not None
    return worst(result.windows.values(), "max" if noise == 0 else "rms")
