"""Mass and inertia through wheel friction (issue 14): offline replay of simulated loads with
viscous + Coulomb friction, linear and rotational, worst agent over the last 5 s of 60 s — J, m,
ẑ_C, v_C (RMS with velocity noise σ_v, maximum without) and each friction coefficient's largest
relative error over the window (inf: not reported). "share" is the RMS friction force (torque)
over the RMS applied net force (torque about C).

    python benchmarks/friction.py [--seconds 60]

Uses both cores; about two minutes.
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

from agents.estimator import preset
from agents.runtime.accuracy import case_params
from agents.runtime.replay import replay
from agents.runtime.scoring import worst
from agents.runtime.simulate import simulate_load
from hardware.sim.platform import WheelFriction
from transport.faults import FaultPlan, LinkFaults

ROSPO = WheelFriction(viscous=1.0, coulomb=0.5, rot_viscous=0.2243, rot_coulomb=0.1)
RING = WheelFriction(viscous=2.0, coulomb=0.8, rot_viscous=0.4, rot_coulomb=0.15)
FAULTY = LinkFaults(delay=0.1, drop=0.3)

# (topology, load, friction, σ_v m/s, network, estimator friction model)
CASES: list[tuple[str, str | int, WheelFriction | None, float, LinkFaults | None, str]] = [
    ("line4", "rospo", ROSPO, 0.002, None, "on"),
    ("ring:5", 2, RING, 0.002, None, "on"),
    ("line4", "rospo", ROSPO, 0.005, None, "on"),
    ("ring:5", 2, RING, 0.005, None, "on"),
    ("line4", "rospo", ROSPO, 0.005, FAULTY, "on"),
    ("ring:5", 2, RING, 0.005, FAULTY, "on"),
    ("line4", "rospo", ROSPO, 0.002, None, "off"),
    ("line4", "rospo", None, 0.0, None, "on"),
    ("line4", "rospo", None, 0.0, None, "off"),
    ("ring:5", 2, None, 0.0, None, "on"),
    ("line4", "rospo", None, 0.005, None, "on"),
    ("line4", "rospo", None, 0.005, None, "off"),
]

COEFFS = ("viscous", "coulomb", "rot_viscous", "rot_coulomb")


def friction_share(run, agents, friction: WheelFriction) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """RMS friction force / RMS applied net force, and the same for the torque about C."""
    from hardware.sim.load import LoadState

    ff = fa = tf = ta = 0.0
    for tick, truth in zip(run.ticks, run.truths):
        (ex, ey), et = friction.wrench(LoadState(v_c=truth.v_c, omega=truth.omega))
        fx = sum(m.f[0] for m in tick.by_agent.values())
        fy = sum(m.f[1] for m in tick.by_agent.values())
        tau = 0.0
        for pos, m in zip(truth.contacts, (tick.by_agent[a] for a in agents)):
            rx, ry = pos[0] - truth.p_c[0], pos[1] - truth.p_c[1]
            tau += rx * m.f[1] - ry * m.f[0]
        ff += ex * ex + ey * ey
        fa += fx * fx + fy * fy
        tf += et * et
        ta += tau * tau
    return math.sqrt(ff / fa), math.sqrt(tf / ta)


def run(case: tuple, seconds: float) -> dict[str, object]:  # type: ignore[type-arg]
    topology, load, friction, noise, faults, model = case
    topo, params = case_params(topology, load)
    sim = simulate_load(params, topo.agents, duration_s=seconds, rate_hz=500.0,  # type: ignore[attr-defined]
                        vel_noise_std=noise, seed=7, friction=friction)
    plan = FaultPlan(default=faults, seed=3) if faults is not None else None
    cfg = replace(preset("default"), friction=model)
    start = seconds - 5.0
    coeff_err = dict.fromkeys(COEFFS, 0.0)

    def note(e) -> None:  # type: ignore[no-untyped-def]
        if friction is None or e.t < start:
            return
        for name in COEFFS:
            got, true = getattr(e, name), getattr(friction, name)
            coeff_err[name] = max(coeff_err[name],
                                  math.inf if got is None else abs(got - true) / true)

    result = replay(sim.ticks, topo, cfg, plan=plan, truths=sim.truths,  # type: ignore[arg-type]
                    on_estimate=note)
    assert result.windows is not None
    out: dict[str, object] = dict(worst(result.windows.values(), "max" if noise == 0 else "rms"))
    if friction is not None:
        out["share"] = friction_share(sim, topo.agents, friction)  # type: ignore[attr-defined]
        out.update(coeff_err)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(run, CASES, [args.seconds] * len(CASES)))
    print("| case | friction (share of force, torque) | σ_v | network | model | J % | m % | "
          "z_C mm | v_C mm/s | β % | K_c % | b % | K_ω % |")
    print("|" + "---|" * 13)
    for case, res in zip(CASES, results):
        topology, load, friction, noise, faults, model = case
        if friction is None:
            fdesc = "none"
        else:
            share = res["share"]
            fdesc = (f"{friction.viscous:g}, {friction.coulomb:g}, {friction.rot_viscous:g}, "
                     f"{friction.rot_coulomb:g} ({share[0]:.0%}, {share[1]:.0%})")  # type: ignore[index]
        net = "ideal" if faults is None else "100 ms, 30 % loss"
        cells = [f"{res['J'] * 100:.3g}", f"{res['m'] * 100:.3g}", f"{res['z_c'] * 1e3:.3g}",
                 f"{res['v_c'] * 1e3:.3g}"]
        cells += [f"{res[c] * 100:.3g}" if c in res else "" for c in COEFFS]  # type: ignore[operator]
        print(f"| {topology} ({load}) | {fdesc} | {noise * 1e3:g} mm/s | {net} | {model} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
