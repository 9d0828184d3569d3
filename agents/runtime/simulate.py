"""Measurements and ground truth from the simulated load, for replay with nothing else.

The load model (`hardware.sim.load`) driven by the excitation (`hardware.sim.excitation`), sampled
at the tick rate: at tick k each agent gets the force it applies over [t_k, t_k+1) and the velocity
of its contact point at t_k, optionally with white Gaussian noise of `vel_noise_std` (m/s) per axis.

With `friction` (hardware.sim.platform.WheelFriction: viscous β N·s/m, Coulomb K_c N, rotational
b N·m·s/rad and K_ω N·m, tanh-smoothed) the load feels `m v̇_C = Σf_i - β v_C - K_c s(v_C)`,
`J ω̇ = τ_C - b ω - K_ω s(ω)`, and the excitation adds the true friction wrench as a feed-forward
(shared by the contacts like the rest of the wrench), so the motion — and what it makes
identifiable — is the same with or without friction (docs/friction.md).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agents.estimator.messages import Measurement
from agents.runtime.tick import Tick
from hardware.sim.excitation import Excitation, ExcitationProfile, allocate_forces
from hardware.sim.load import LoadParams, RigidLoad, Truth
from hardware.sim.platform import WheelFriction


@dataclass(frozen=True)
class SimulatedRun:
    ticks: list[Tick]
    truths: list[Truth]
    params: LoadParams


def simulate_load(params: LoadParams, agents: Sequence[int], *, duration_s: float,
                  rate_hz: float, profile: ExcitationProfile | None = None,
                  vel_noise_std: float = 0.0, seed: int = 0,
                  progress: Callable[[int, int], None] | None = None,
                  friction: WheelFriction | None = None) -> SimulatedRun:
    """Simulate `duration_s` seconds; agent `agents[i]` pushes at contact i; `friction` on the
    load (None: frictionless), compensated by the excitation."""
    if len(agents) != params.n:
        raise ValueError(f"{len(agents)} agents but the load has {params.n} contact points")
    load = RigidLoad(params, external=friction.wrench if friction is not None else None)
    excitation = Excitation(profile or ExcitationProfile())
    rng = random.Random(seed)
    dt = 1.0 / rate_hz
    n_ticks = round(duration_s * rate_hz)
    ticks: list[Tick] = []
    truths: list[Truth] = []
    for k in range(n_ticks):
        t = k * dt
        load.t = t
        truth = load.truth()
        forces = excitation.forces(load, t, truth)
        if friction is not None:  # feed-forward of the friction wrench at the tick's state
            (ex, ey), et = friction.wrench(load.state)
            extra = allocate_forces(load, (-ex, -ey), -et, truth)
            forces = [(f[0] + e[0], f[1] + e[1]) for f, e in zip(forces, extra)]
        vels = load.contact_velocities()
        truths.append(truth)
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
