"""Options shared by several `agents` commands, and their conversion into project objects.

`estimator_config` and `load_params` wrap the runtime's (agents.runtime.estimator_choice,
agents.runtime.load_choice, shared with the sweep's worker processes, which must not load typer):
here their refusals become usage errors, which the CLI reports in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from agents.estimator import EstimatorConfig
from agents.runtime import estimator_choice, load_choice
from hardware.sim.load import LoadParams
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


class UsageError(ValueError):
    """An option value that cannot work: reported in one line, without a traceback."""


def estimator_config(name: str, rate_hz: float, consensus: str | None = None) -> EstimatorConfig:
    """The runtime's choice of estimator (agents.runtime.estimator_choice), its refusals as
    usage errors."""
    try:
        return estimator_choice.estimator_config(name, rate_hz, consensus)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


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


def duration(text: str, what: str = "--duration") -> float:
    seconds = parse_duration(text, what)
    if seconds <= 0:
        raise FaultSpecError(f"{what} must be positive, got {text!r}")
    return seconds
