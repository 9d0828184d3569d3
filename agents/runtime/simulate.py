"""Measurements and ground truth from the simulated load, for replay with nothing else.

The load model (`hardware.sim.load`) driven by the excitation (`hardware.sim.excitation`), sampled
at the tick rate: at tick k each agent gets the force it applies over [t_k, t_k+1) and the velocity
of its contact point at t_k, optionally with white Gaussian noise of `vel_noise_std` (m/s) per axis.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agents.estimator.messages import Measurement
from agents.runtime.tick import Tick
from hardware.sim.excitation import Excitation, ExcitationProfile
from hardware.sim.load import LoadParams, RigidLoad, Truth


@dataclass(frozen=True)
class SimulatedRun:
    ticks: list[Tick]
    truths: list[Truth]
    params: LoadParams


def simulate_load(params: LoadParams, agents: Sequence[int], *, duration_s: float,
                  rate_hz: float, profile: ExcitationProfile | None = None,
                  vel_noise_std: float = 0.0, seed: int = 0,
                  progress: Callable[[int, int], None] | None = None) -> SimulatedRun:
    """Simulate `duration_s` seconds; agent `agents[i]` pushes at contact i."""
    if len(agents) != params.n:
        raise ValueError(f"{len(agents)} agents but the load has {params.n} contact points")
    load = RigidLoad(params)
    excitation = Excitation(profile or ExcitationProfile())
    rng = random.Random(seed)
    dt = 1.0 / rate_hz
    n_ticks = round(duration_s * rate_hz)
    ticks: list[Tick] = []
    truths: list[Truth] = []
    for k in range(n_ticks):
        t = k * dt
        load.t = t
        forces = excitation.forces(load, t)
        vels = load.contact_velocities()
        truths.append(load.truth())
        by_agent = {}
        for a, f, v in zip(agents, forces, vels):
            if vel_noise_std:
                v = (v[0] + rng.gauss(0.0, vel_noise_std), v[1] + rng.gauss(0.0, vel_noise_std))
            by_agent[a] = Measurement(k=k, t=t, f=f, vel=v)
        ticks.append(Tick(k, t, by_agent))
        load.step(forces, dt)
        if progress is not None and k % 500 == 0:
            progress(k, n_ticks)
    return SimulatedRun(ticks, truths, params)
