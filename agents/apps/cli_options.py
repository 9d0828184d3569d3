"""Options shared by several `agents` commands, and their conversion into project objects.

`estimator_config` and `load_params` wrap the runtime's (agents.runtime.estimator_choice,
agents.runtime.load_choice, shared with the sweep's worker processes, which must not load typer):
here their refusals become usage errors, which the CLI reports in one line.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from agents.control.controller import ControllerOptions
from agents.control.law import ControlGains
from agents.control.trajectory import parse_trajectory
from agents.estimator import EstimatorConfig
from agents.runtime import estimator_choice, load_choice
from agents.runtime.control_link import ControlOptions
from hardware.sim.load import LoadParams
from hardware.sim.platform import PlatformProfile, WheelFriction
from topologies import Topology, load_topology
from transport.fault_spec import FaultSpecError, faults_from_cli, load_fault_plan, parse_duration
from transport.faults import FaultPlan

TopologyOpt = Annotated[str, typer.Option(
    "--topology", "-t", help="line4, ring4, star4, complete4; a generator such as ring:5, "
    "line:N, star:N, complete:N, grid:2x3, random:N:P:SEED; or a topology .toml file.")]
EstimatorOpt = Annotated[str, typer.Option(
    "--estimator", help="Estimator preset: 'default' (accurate) or 'thesis' (the thesis's own "
    "choices, for comparison).")]
ConsensusOpt = Annotated[str | None, typer.Option(
    "--consensus", help="Stages 5, 7-8 under network faults: 'balanced' (the default preset: "
    "edge fluxes balanced, robust to loss), 'first-order' (Zhu & Martínez as in the thesis, "
    "no balancing) or 'pi' (Freeman et al.'s proportional-integral estimator).")]
FrictionModelOpt = Annotated[str | None, typer.Option(
    "--friction", help="The estimator's friction model (docs/friction.md): 'on' (the default "
    "preset: viscous and Coulomb friction, linear and rotational, estimated with m and J) or "
    "'off' (a frictionless load, as the thesis).")]
LoadFrictionOpt = Annotated[str | None, typer.Option(
    "--load-friction", help="Friction of the simulated load: 'VISCOUS,COULOMB,ROT_VISCOUS,"
    "ROT_COULOMB' (N·s/m, N, N·m·s/rad, N·m; e.g. 1,0.5,0.22,0.1), 'rospo' (the --sim rospo "
    "platform's) or 'none' (default).")]
SimFrictionOpt = Annotated[str | None, typer.Option(
    "--load-friction", "--friction", help="Friction of the simulated load: 'VISCOUS,COULOMB,"
    "ROT_VISCOUS,ROT_COULOMB' (N·s/m, N, N·m·s/rad, N·m; e.g. 1,0.5,0.22,0.1), 'rospo' (the "
    "--sim rospo platform's) or 'none' (default).")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seed of every random process (faults, "
                                      "simulated noise): same seed, same run.")]
RateOpt = Annotated[float, typer.Option("--rate", help="Tick rate in Hz (500 = Ts of 2 ms).")]
FaultsFileOpt = Annotated[Path | None, typer.Option(
    "--faults", help="TOML file of per-link faults and scheduled partitions (see README).")]
DelayOpt = Annotated[str | None, typer.Option("--delay", help="Delay on every link, e.g. 10ms.")]
JitterOpt = Annotated[str | None, typer.Option("--jitter", help="Jitter on every link, e.g. 2ms.")]
DistributionOpt = Annotated[str | None, typer.Option(
    "--distribution", help="Jitter distribution: uniform, normal or pareto.")]
DropOpt = Annotated[str | None, typer.Option("--drop", help="Bernoulli loss probability, e.g. 0.1.")]
BurstOpt = Annotated[str | None, typer.Option(
    "--burst", help="Gilbert-Elliott burst loss 'p,r' (netem names: p good→bad, r bad→good).")]
DuplicateOpt = Annotated[str | None, typer.Option("--duplicate", help="Duplication probability.")]
ReorderOpt = Annotated[bool, typer.Option("--reorder", help="Let jittered messages overtake.")]
ControlOpt = Annotated[bool, typer.Option(
    "--control", help="Closed loop: every agent runs the controller (learning, then the control "
    "law on its own estimates; docs/control.md) and the rig applies their force commands.")]
TrajectoryOpt = Annotated[str, typer.Option(
    "--trajectory", help="With --control, what the load should do once the team has learnt it: "
    "hold, spin:RATE (rad/s), circle:RADIUS:PERIOD[:RATE] (m, s, rad/s) or a CSV file with "
    "columns t,vcx,vcy,omega on rig time.")]
ControlOracleOpt = Annotated[bool, typer.Option(
    "--control-oracle", help="With --control on a simulated rig: run the same law on the true "
    "parameters and state (the best the law can do, for comparison).")]
GainVOpt = Annotated[float, typer.Option("--k-v", help="Control gain on the CoM velocity "
                                         "error, 1/s.")]
GainOmegaOpt = Annotated[float, typer.Option("--k-omega", help="Control gain on the rate "
                                             "error, 1/s.")]


class UsageError(ValueError):
    """An option value that cannot work: reported in one line, without a traceback."""


def estimator_config(name: str, rate_hz: float, consensus: str | None = None,
                     friction: str | None = None) -> EstimatorConfig:
    """The runtime's choice of estimator (agents.runtime.estimator_choice) with `--friction`
    (None: the preset's), its refusals as usage errors."""
    overrides = None
    if friction is not None:
        if friction not in ("on", "off"):
            raise UsageError(f"--friction must be 'on' or 'off' (the estimator's friction model; "
                             f"a simulated load's friction is --load-friction), got {friction!r}")
        overrides = {"friction": friction}
    try:
        return estimator_choice.estimator_config(name, rate_hz, consensus, overrides)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


FRICTION_FIELDS = ("viscous", "coulomb", "rot_viscous", "rot_coulomb")


def load_friction(spec: str | None) -> WheelFriction | None:
    """`--load-friction`: 'none' or None (frictionless), 'rospo' (PlatformProfile.rospo's), or
    'VISCOUS,COULOMB,ROT_VISCOUS,ROT_COULOMB' — β N·s/m, K_c N, b N·m·s/rad, K_ω N·m, each
    finite and ≥ 0. Usage errors in one line."""
    if spec is None or spec.strip() == "none":
        return None
    if spec.strip() == "rospo":
        return PlatformProfile.rospo().friction
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) != 4:
        raise UsageError(f"--load-friction must be 'none', 'rospo' or four numbers VISCOUS,"
                         f"COULOMB,ROT_VISCOUS,ROT_COULOMB, got {spec!r}")
    values = []
    for name, text in zip(FRICTION_FIELDS, parts):
        try:
            x = float(text)
        except ValueError:
            raise UsageError(f"--load-friction: {name} {text!r} is not a number") from None
        if not math.isfinite(x) or x < 0:
            raise UsageError(f"--load-friction: {name} must be a finite number >= 0, got {text!r}")
        values.append(x)
    if not any(values):
        return None
    return WheelFriction(*values)


def load_params(spec: str, n: int) -> LoadParams:
    """The runtime's load choice (agents.runtime.load_choice), its refusals as usage errors."""
    try:
        return load_choice.load_params(spec, n)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def topology(spec: str) -> Topology:
    return load_topology(spec)


def fault_plan(topo: Topology, seed: int, faults_file: Path | None, *, delay: str | None,
               jitter: str | None, distribution: str | None, drop: str | None,
               burst: str | None, duplicate: str | None, reorder: bool) -> FaultPlan:
    """The run's fault plan: the file, or the flags applied to every link (not both)."""
    flags = {"delay": delay, "jitter": jitter, "distribution": distribution, "drop": drop,
             "burst": burst, "duplicate": duplicate}
    given = [f"--{k}" for k, v in flags.items() if v is not None] + (["--reorder"] if reorder
                                                                     else [])
    if faults_file is not None:
        if given:
            raise FaultSpecError(f"--faults cannot be combined with {', '.join(given)}: put the "
                                 "default into the file's [default] table")
        return load_fault_plan(faults_file, seed=seed, agents=topo.agents, edges=topo.edges)
    return FaultPlan(default=faults_from_cli(reorder=reorder, **flags), seed=seed)


def control_options(trajectory: str, oracle: bool, k_v: float,
                    k_omega: float) -> ControlOptions:
    """The agents' controller from the command line (the trajectory file is read here, so that a
    bad one stops the command before anything starts)."""
    try:
        parse_trajectory(trajectory)
        gains = ControlGains(k_v=k_v, k_omega=k_omega)
    except ValueError as exc:  # TrajectoryError included
        raise UsageError(str(exc)) from None
    return ControlOptions(trajectory=trajectory, controller=ControllerOptions(gains=gains),
                          oracle=oracle)


def duration(text: str, what: str = "--duration") -> float:
    seconds = parse_duration(text, what)
    if seconds <= 0:
        raise FaultSpecError(f"{what} must be positive, got {text!r}")
    return seconds


def run_set(text: str, topo: Topology) -> tuple[str, ...]:
    """`agents up --run`: which processes this machine starts, as "hardware" and agent ids
    (normalized: "01" is agent "1"), in the order given."""
    example = "e.g. --run hardware,1,2 here and --run 3,4 on the other machine"
    items = [x.strip() for x in text.split(",")]
    if not text.strip() or any(not x for x in items):
        raise UsageError(f"--run needs a comma-separated list of 'hardware' and agent ids "
                         f"({example}), got {text!r}")
    out: list[str] = []
    for x in items:
        if x.lower() == "hardware":
            name = "hardware"
        elif x.isascii() and x.isdigit() and int(x) in topo.agents:
            name = str(int(x))
        else:
            raise UsageError(f"--run: {x!r} is neither 'hardware' nor an agent of topology "
                             f"{topo.name} (agents {', '.join(map(str, topo.agents))})")
        if name in out:
            raise UsageError(f"--run names {name!r} twice")
        out.append(name)
    return tuple(out)
