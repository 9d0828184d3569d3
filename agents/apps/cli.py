"""The `agents` command line (DESIGN.md, "CLI (contract)")."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from agents.apps import cli_options as opt
from agents.apps.console import err_console, estimates_table, progress_bar
from agents.control.law import ControlGains
from agents.estimator import EstimatorConfig
from agents.runtime.agent_runtime import live_batch_ticks
from agents.runtime.control_link import ControlOptions

log = logging.getLogger(__name__)

app = typer.Typer(
    help="Decentralized estimation of an unknown load by networked agents.\n\n"
         "Start with `agents replay --generate` (offline, simulated load) or `agents up` (live).",
    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    rich_markup_mode=None)
topo_app = typer.Typer(help="Inspect communication topologies.", no_args_is_help=True)
app.add_typer(topo_app, name="topo")


def _register_sweep_commands() -> None:
    from agents.apps.cli_sweep import report, sweep

    app.command()(sweep)
    app.command()(report)


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input or a missing file, reported in one line without a
    traceback. Not ValueError in general: raised anywhere else, it is a bug and keeps its
    traceback."""
    from agents.apps.certs import CertsError
    from agents.apps.report_data import ReportError
    from agents.formats.csvfiles import DataError
    from agents.formats.recording import RecordingError
    from agents.runtime.replay import ReplayError
    from agents.runtime.sweep_grid import SweepError
    from topologies import TopologyError
    from transport.fault_spec import FaultSpecError
    from transport.keys import KeyExprError
    from transport.session import TransportError

    return (opt.UsageError, DataError, ReplayError, SweepError, ReportError, RecordingError,
            CertsError, TopologyError, FaultSpecError, KeyExprError, TransportError, OSError)


BatchOpt = Annotated[int, typer.Option(
    "--batch", min=1, max=64, help="Ticks per message: the rig sends each agent's measurements "
    "B ticks at a time and the agents answer with one share message per batch (fewer wake-ups "
    "and messages; a share is seen from the next batch on).")]
FixedBatchOpt = Annotated[bool, typer.Option(
    "--fixed-batch", help="Keep --batch even when the machine falls behind. By default the rig "
    "doubles its batch (up to 64) when a fifth of a second of an agent's ticks (or of the "
    "simulated rig's own) were late, which costs less CPU per tick.")]


# -- topo ------------------------------------------------------------------------------------------
@topo_app.command("list")
def topo_list() -> None:
    """List the shipped topologies and the generators."""
    from topologies import algebraic_connectivity, load_topology, shipped_names

    table = Table(title="shipped topologies", title_justify="left")
    for col in ("name", "agents", "edges", "λ₂"):
        table.add_column(col)
    for name in shipped_names():
        t = load_topology(name)
        table.add_row(name, str(t.n), " ".join(f"{a}-{b}" for a, b in t.edges),
                      f"{algebraic_connectivity(t):.4f}")
    typer.echo("generators: line:N ring:N star:N complete:N grid:RxC random:N:P:SEED")
    from rich.console import Console

    Console().print(table)


@topo_app.command("show")
def topo_show(name: Annotated[str, typer.Argument(help="Shipped name, generator or .toml file.")]
              ) -> None:
    """Agents, edges, degrees, Metropolis weights and algebraic connectivity λ₂ of a topology."""
    from rich.console import Console

    from topologies import algebraic_connectivity, metropolis_weights
    from topologies.weights import mixing_rate

    t = opt.topology(name)
    W = metropolis_weights(t)
    console = Console()
    console.print(f"topology {t.name}: {t.n} agents, {len(t.edges)} edges")
    console.print("edges: " + " ".join(f"{a}-{b}" for a, b in t.edges))
    table = Table(title="degrees and Metropolis weights W", title_justify="left")
    table.add_column("agent")
    table.add_column("degree")
    for a in t.agents:
        table.add_column(str(a), justify="right")
    for r, a in enumerate(t.agents):
        table.add_row(str(a), str(t.degree(a)), *(f"{W[r, c]:.4f}" if W[r, c] else "."
                                                   for c in range(t.n)))
    console.print(table)
    console.print(f"algebraic connectivity λ₂ (Laplacian) = {algebraic_connectivity(t):.4f}")
    console.print(f"mixing rate of W (2nd largest |eigenvalue|) = {mixing_rate(t):.4f}")


# -- sim and replay -------------------------------------------------------------------------------
@app.command()
def sim(
    out: Annotated[Path, typer.Argument(help="Measurement CSV to write.")],
    truth: Annotated[Path | None, typer.Option("--truth", help="Ground-truth CSV to write.")]
    = None,
    topology: opt.TopologyOpt = "line4",
    load: Annotated[str, typer.Option("--load", help="'rospo' or 'random:SEED'.")] = "rospo",
    duration: Annotated[str, typer.Option("--duration", help="Simulated time, e.g. 60s.")] = "60s",
    noise: Annotated[float, typer.Option("--noise", help="Contact-velocity noise σ per axis, "
                                          "m/s (white).")] = 0.0,
    rate: opt.RateOpt = 500.0,
    seed: opt.SeedOpt = 1,
    load_friction: opt.SimFrictionOpt = None,
) -> None:
    """Simulate the load model and write a measurement CSV (and its ground truth)."""
    from agents.formats.csvfiles import write_measurements, write_truth
    from agents.runtime.simulate import simulate_load

    topo = opt.topology(topology)
    params = opt.load_params(load, topo.n)
    seconds = opt.duration(duration)
    friction = opt.load_friction(load_friction)
    run = _simulate(params, topo, seconds, rate, noise, seed, simulate_load, friction)
    with out.open("w", encoding="utf-8") as fh:
        write_measurements(fh, run.ticks)
    if truth is not None:
        with truth.open("w", encoding="utf-8") as fh:
            write_truth(fh, topo.agents, run.truths)
    err_console.print(f"wrote {len(run.ticks)} ticks × {topo.n} agents to {out}"
                      + (f", truth to {truth}" if truth else ""))


def _simulate(params, topo, seconds, rate, noise, seed, simulate_load, friction=None):
    total = round(seconds * rate)
    with progress_bar("simulating", total) as bar:
        return simulate_load(params, topo.agents, duration_s=seconds, rate_hz=rate,
                             vel_noise_std=noise, seed=seed, friction=friction,
                             progress=lambda k, n: bar.update(0, completed=k))  # type: ignore


@app.command()
def replay(
    input: Annotated[Path | None, typer.Argument(
        help="Measurement CSV (t,agent,fx,fy,vx,vy[,tau]) or an MCAP recording of a live run.")]
    = None,
    topology: opt.TopologyOpt = "line4",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Estimate CSV to write.")] = None,
    truth: Annotated[Path | None, typer.Option("--truth", help="Ground-truth CSV: adds errors "
                                                "to the table and the summary.")] = None,
    generate: Annotated[bool, typer.Option("--generate", help="No input: simulate the load "
                                           "model (see --load, --duration, --noise).")] = False,
    load: Annotated[str, typer.Option("--load", help="With --generate: 'rospo' or "
                                      "'random:SEED'.")] = "rospo",
    duration: Annotated[str, typer.Option("--duration", help="With --generate: simulated "
                                          "time.")] = "60s",
    noise: Annotated[float, typer.Option("--noise", help="With --generate: velocity noise σ, "
                                         "m/s.")] = 0.0,
    load_friction: opt.LoadFrictionOpt = None,
    estimator: opt.EstimatorOpt = "default",
    friction: opt.FrictionModelOpt = None,
    consensus: opt.ConsensusOpt = None,
    rate: opt.RateOpt = 500.0,
    seed: opt.SeedOpt = 1,
    faults: opt.FaultsFileOpt = None,
    delay: opt.DelayOpt = None,
    jitter: opt.JitterOpt = None,
    distribution: opt.DistributionOpt = None,
    drop: opt.DropOpt = None,
    burst: opt.BurstOpt = None,
    duplicate: opt.DuplicateOpt = None,
    reorder: opt.ReorderOpt = False,
    summary: Annotated[Path | None, typer.Option("--summary", help="Run summary JSON to "
                                                 "write.")] = None,
    batch: Annotated[int | None, typer.Option(
        "--batch", min=1, max=64, help="Ticks per message, as the live run had them (default: "
        "the recording's, else 1).")] = None,
    window: Annotated[str, typer.Option("--window", help="Final window for error "
                                        "statistics.")] = "5s",
) -> None:
    """Run one agent runtime per agent offline, on rig time: the live agents' own tick
    discipline, neighbours' messages through fault links with the given faults (ideal: seen one
    tick late, or from the next batch on)."""
    from agents.formats.csvfiles import read_truth
    from agents.formats.csvpipe import BackgroundEstimateWriter, BackgroundTicks
    from agents.formats.summary import offline_summary, write_summary
    from agents.runtime.replay import ReplayError
    from agents.runtime.replay import replay as run_replay
    from agents.runtime.simulate import simulate_load

    topo = opt.topology(topology)
    cfg = opt.estimator_config(estimator, rate, consensus, friction)
    plan = opt.fault_plan(topo, seed, faults, delay=delay, jitter=jitter,
                          distribution=distribution, drop=drop, burst=burst,
                          duplicate=duplicate, reorder=reorder)
    window_s = opt.duration(window, "--window")
    load_fr = opt.load_friction(load_friction)
    truths = None
    if load_friction is not None and not generate:
        raise opt.UsageError("--load-friction needs --generate (it describes the simulated load)")
    if generate:
        if input is not None:
            raise ReplayError("give either an input file or --generate, not both")
        run = _simulate(opt.load_params(load, topo.n), topo, opt.duration(duration), rate, noise,
                        seed, simulate_load, load_fr)
        ticks, truths, total = iter(run.ticks), run.truths, len(run.ticks)
        source = f"simulated load {load}, noise {noise} m/s" + (
            f", friction {load_fr.viscous:g},{load_fr.coulomb:g},{load_fr.rot_viscous:g},"
            f"{load_fr.rot_coulomb:g}" if load_fr is not None else "")
    elif input is None:
        raise ReplayError("give a measurement CSV or MCAP file, or --generate")
    elif input.suffix == ".mcap":
        from agents.formats.recording_input import read_recorded_run

        recorded, recorded_truth = read_recorded_run(input, topo.agents)
        if batch is None:
            batch = _recorded_batch(input)
        ticks, total = iter(recorded), len(recorded)
        truths = recorded_truth if truth is None else None
        source = str(input)
    else:
        ticks, total = iter(BackgroundTicks(input, topo.agents)), _count_ticks(input, topo.n)
        source = str(input)
    if truth is not None:
        truths = read_truth(truth, topo.agents)
    elif truths is not None:
        truths = list(truths)

    writer = BackgroundEstimateWriter(out) if out is not None else None
    started = time.perf_counter()
    try:
        with progress_bar("replaying", total) as bar:
            result = run_replay(
                ticks, topo, cfg, plan=plan, truths=truths, window_s=window_s,
                batch_ticks=batch or 1,
                on_estimate=writer.write if writer is not None else None,
                on_tick=lambda k: bar.update(0, completed=k) if k % 500 == 0 else None)
    finally:
        if writer is not None:
            writer.close()
    elapsed = time.perf_counter() - started
    err_console.print(estimates_table(result.final, result.windows, window_s,
                                      f"replay of {source} on {topo.name}"))
    err_console.print(f"{result.ticks} ticks × {topo.n} agents in {elapsed:.1f} s "
                      f"({result.ticks * topo.n / elapsed:,.0f} agent-steps/s)"
                      + (f"; estimates in {out}" if out else ""))
    if summary is not None:
        write_summary(summary, offline_summary(result, {
            "topology": topo.name, "graph": topo.to_dict(), "rate_hz": rate, "seed": seed,
            "faults": plan.to_dict(), "rig": "replay", "estimator": estimator,
            "consensus": cfg.consensus, "friction": cfg.friction, "input": source,
            "batch_ticks": batch or 1}, "replay"))


def _recorded_batch(path: Path) -> int:
    """The ticks per message of a recorded live run (1 for recordings made before batches)."""
    from agents.formats.recording import read_config
    from agents.runtime.replay import ReplayError

    text = read_config(path).get("batch_ticks", "1")
    try:
        batch = int(text)
    except ValueError:
        batch = 0
    if not 1 <= batch <= 64:
        raise ReplayError(f"{path}: the recorded batch_ticks {text!r} is not 1 to 64")
    return batch


def _count_ticks(path: Path, n_agents: int) -> int | None:
    try:
        with path.open("rb") as fh:
            rows = sum(1 for _ in fh) - 1
    except OSError:
        return None
    return max(rows // n_agents, 0)


# -- the live system -------------------------------------------------------------------------------
NamespaceOpt = Annotated[str, typer.Option("--namespace", help="Zenoh key prefix; keeps "
                                           "concurrent runs apart.")]
ZenohConfigOpt = Annotated[Path | None, typer.Option(
    "--zenoh-config", help="Zenoh JSON5 configuration (multi-host; see deploy/zenoh/).")]
ConnectOpt = Annotated[list[str] | None, typer.Option(
    "--connect", help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.2:7447 (repeatable).")]
SecureOpt = Annotated[Path | None, typer.Option(
    "--secure", help="Certificate directory of `agents certs make`: mutual TLS (tls/ "
    "endpoints) as this process's role, through the router only.")]


def _fault_args(faults: Path | None, **flags: object) -> list[str]:
    """The fault options as given, to pass on to every agent process."""
    out: list[str] = []
    if faults is not None:
        out += ["--faults", str(faults)]
    for name, value in flags.items():
        if value is None or value is False:
            continue
        out += [f"--{name}"] if value is True else [f"--{name}", str(value)]
    return out


DEFAULT_GAINS = ControlGains()


def _control_options(control: bool, trajectory: str, oracle: bool, k_v: float, k_omega: float,
                     cfg: EstimatorConfig, rig: str = "sim") -> ControlOptions | None:
    """The agents' controller, None without --control; the control options refused without it,
    and --control with an estimator that cannot feed the law (Σ‖z_j‖² needs the team ledger)."""
    if not control:
        changed = [name for name, given in (("--trajectory", trajectory != "hold"),
                                            ("--control-oracle", oracle),
                                            ("--k-v", k_v != DEFAULT_GAINS.k_v),
                                            ("--k-omega", k_omega != DEFAULT_GAINS.k_omega))
                   if given]
        if changed:
            raise opt.UsageError(f"{', '.join(changed)} only apply with --control")
        return None
    if oracle and rig != "sim":
        raise opt.UsageError("--control-oracle needs the simulated rig's truth (--rig sim)")
    if cfg.team != "ledger":
        raise opt.UsageError(f"--control needs an estimator with the team ledger (--estimator "
                             f"default), not team {cfg.team!r}: the law's Σ‖z_j‖² comes from it")
    return opt.control_options(trajectory, oracle, k_v, k_omega)


@app.command()
def up(
    topology: opt.TopologyOpt = "line4",
    batch: Annotated[int | None, typer.Option(
        "--batch", min=1, max=64, help="Ticks per message: the rig sends each agent's measurements "
        "B ticks at a time and the agents answer with one share message per batch (fewer wake-ups "
        "and messages, a quarter less CPU at 8 than at 4; a share is seen from the next batch on). "
        "Default: 8, or 2 per agent for teams of more than 4 (ring:16: 32).",
        show_default=False)] = None,
    fixed_batch: FixedBatchOpt = False,
    require_on_time: Annotated[bool, typer.Option(
        "--require-on-time", help="Exit with status 1 when the machine did not keep up (more "
        "than 5 % of a process's ticks late; the summary's 'overloaded' says which).")] = False,
    rig: Annotated[str, typer.Option("--rig", help="'sim' (embedded simulated rig) or 'rospo' "
                                     "(the real platform, see --rig-config).")] = "sim",
    sim: Annotated[str, typer.Option("--sim", help="Simulated rig profile: 'ideal' (no "
                                     "friction or noise) or 'rospo' (thesis-like).")] = "ideal",
    rig_config: Annotated[Path | None, typer.Option(
        "--rig-config", help="Rig TOML for --rig rospo (deploy/rig/rospo.toml, emulated.toml).")]
    = None,
    arm: Annotated[bool, typer.Option("--arm", help="Allow the real rig's motors to spin.")]
    = False,
    duration: Annotated[str, typer.Option("--duration", help="Run time (rig time), e.g. 30s; "
                                          "0 = until Ctrl-C.")] = "30s",
    rate: opt.RateOpt = 500.0,
    seed: opt.SeedOpt = 1,
    restart: Annotated[str, typer.Option("--restart", help="Agent restart policy: never or "
                                         "on-failure (at most 3 restarts per agent).")]
    = "on-failure",
    estimator: opt.EstimatorOpt = "default",
    consensus: opt.ConsensusOpt = None,
    faults: opt.FaultsFileOpt = None,
    delay: opt.DelayOpt = None,
    jitter: opt.JitterOpt = None,
    distribution: opt.DistributionOpt = None,
    drop: opt.DropOpt = None,
    burst: opt.BurstOpt = None,
    duplicate: opt.DuplicateOpt = None,
    reorder: opt.ReorderOpt = False,
    record: Annotated[Path | None, typer.Option("--record", help="Record every key to this "
                                                "MCAP file (Foxglove opens it).")] = None,
    summary: Annotated[Path | None, typer.Option("--summary", help="Run summary JSON to "
                                                 "write.")] = None,
    control: opt.ControlOpt = False,
    trajectory: opt.TrajectoryOpt = "hold",
    control_oracle: opt.ControlOracleOpt = False,
    k_v: opt.GainVOpt = DEFAULT_GAINS.k_v,
    k_omega: opt.GainOmegaOpt = DEFAULT_GAINS.k_omega,
    friction: opt.FrictionModelOpt = None,
    namespace: NamespaceOpt = "rospo",
    zenoh_config: ZenohConfigOpt = None,
    connect: ConnectOpt = None,
    listen: Annotated[str | None, typer.Option(
        "--listen", help="The router's endpoint (default tcp/127.0.0.1:7447, with --secure "
        "tls/localhost:7447); tcp/0.0.0.0:7447 lets other machines join.")] = None,
    logs: Annotated[Path | None, typer.Option("--logs", help="Directory for each process's "
                                              "log.")] = None,
    run: Annotated[str | None, typer.Option(
        "--run", help="Split the run over machines: the processes this machine starts, "
        "'hardware' and/or agent ids, e.g. --run hardware,1,2 --listen tcp/0.0.0.0:7447 on one "
        "machine (it runs the router) and --run 3,4 --connect tcp/<that machine>:7447 on "
        "another. Each waits for the whole team; the run ends with the rig. Default: all of "
        "them, here.")] = None,
    secure: Annotated[Path | None, typer.Option(
        "--secure", help="Certificate directory of `agents certs make`: mutual TLS for every "
        "process and the router (tls/ endpoints), access control by role.")] = None,
) -> None:
    """Run the live system: a Zenoh router, the hardware process (simulated rig by default) and
    one process per agent, with a live table; stop cleanly at --duration or on Ctrl-C. With
    --run, only some of them, the rest on other machines (deploy/README.md, "Split runs")."""
    from agents.apps.supervisor import UpOptions, run_up
    from transport.keys import validate_namespace

    topo = opt.topology(topology)
    cfg = opt.estimator_config(estimator, rate, consensus, friction)
    if restart not in ("never", "on-failure"):
        raise opt.UsageError(f"--restart must be 'never' or 'on-failure', got {restart!r}")
    if rig not in ("sim", "rospo"):
        raise opt.UsageError(f"--rig must be 'sim' or 'rospo', got {rig!r}")
    if sim not in ("ideal", "rospo"):
        raise opt.UsageError(f"--sim must be 'ideal' or 'rospo', got {sim!r}")
    if rig == "rospo" and rig_config is None:
        raise opt.UsageError("--rig rospo needs --rig-config (e.g. deploy/rig/emulated.toml)")
    validate_namespace(namespace)
    flags = {"delay": delay, "jitter": jitter, "distribution": distribution, "drop": drop,
             "burst": burst, "duplicate": duplicate}
    plan = opt.fault_plan(topo, seed, faults, reorder=reorder, **flags)  # type: ignore[arg-type]
    seconds = None if duration.strip() in ("0", "0s") else opt.duration(duration)
    run_here = opt.run_set(run, topo) if run is not None else None
    if run_here is not None and connect and listen is not None:
        raise opt.UsageError("--run: give --listen (this machine runs the router) or --connect "
                             "(join the router of another machine), not both")
    if listen is None:
        listen = "tls/localhost:7447" if secure is not None else "tcp/127.0.0.1:7447"
    control_opts = _control_options(control, trajectory, control_oracle, k_v, k_omega, cfg, rig)
    if batch is None:
        batch = live_batch_ticks(topo.n)
    code = run_up(UpOptions(
        topology_spec=topology, topology=topo, plan=plan,
        fault_args=_fault_args(faults, reorder=reorder, **flags)
        + (["--consensus", consensus] if consensus else [])
        + (["--friction", friction] if friction else []), rig=rig, sim_profile=sim,
        rig_config=rig_config, arm=arm, duration_s=seconds, rate_hz=rate, seed=seed,
        restart=restart, estimator=estimator, record=record, summary=summary, control=control,
        control_options=control_opts,
        namespace=namespace, zenoh_config=zenoh_config, connect=tuple(connect or ()),
        listen=listen, logs=logs, batch_ticks=batch, fixed_batch=fixed_batch,
        require_on_time=require_on_time,
        run=run_here, secure=secure))
    raise typer.Exit(code)


@app.command()
def agent(
    i: Annotated[int, typer.Argument(help="This agent's id in the topology.")],
    topology: opt.TopologyOpt = "line4",
    estimator: opt.EstimatorOpt = "default",
    consensus: opt.ConsensusOpt = None,
    rate: opt.RateOpt = 500.0,
    seed: opt.SeedOpt = 1,
    faults: opt.FaultsFileOpt = None,
    delay: opt.DelayOpt = None,
    jitter: opt.JitterOpt = None,
    distribution: opt.DistributionOpt = None,
    drop: opt.DropOpt = None,
    burst: opt.BurstOpt = None,
    duplicate: opt.DuplicateOpt = None,
    reorder: opt.ReorderOpt = False,
    namespace: NamespaceOpt = "rospo",
    zenoh_config: ZenohConfigOpt = None,
    connect: ConnectOpt = None,
    silence: Annotated[str, typer.Option("--silence", help="Drop a neighbour's edge after this "
                                         "long without its messages.")] = "80ms",
    estimate_every: Annotated[int, typer.Option("--estimate-every", help="Publish the estimate "
                                                "every N ticks (shares go every tick).")] = 5,
    batch: BatchOpt = 1,
    secure: SecureOpt = None,
    control: opt.ControlOpt = False,
    trajectory: opt.TrajectoryOpt = "hold",
    control_oracle: opt.ControlOracleOpt = False,
    k_v: opt.GainVOpt = DEFAULT_GAINS.k_v,
    k_omega: opt.GainOmegaOpt = DEFAULT_GAINS.k_omega,
    friction: opt.FrictionModelOpt = None,
) -> None:
    """One agent process (what `agents up` starts; run it by hand for multi-host set-ups)."""
    from agents.apps.agent_process import AgentOptions
    from agents.apps.agent_process import main as agent_main

    topo = opt.topology(topology)
    if i not in topo.agents:
        raise opt.UsageError(f"agent {i} is not in topology {topo.name} (agents {list(topo.agents)})")
    cfg = opt.estimator_config(estimator, rate, consensus, friction)
    plan = opt.fault_plan(topo, seed, faults, delay=delay, jitter=jitter,
                          distribution=distribution, drop=drop, burst=burst,
                          duplicate=duplicate, reorder=reorder)
    from transport.session import secure_config_file

    with secure_config_file(secure, f"agent-{i}", connect, zenoh_config) as (zcfg, eps):
        code = agent_main(AgentOptions(
            agent=i, topology=topo, estimator=estimator, config=cfg, rate_hz=rate,
            namespace=namespace, connect=eps, zenoh_config=zcfg, plan=plan,
            silence_s=opt.duration(silence, "--silence"), estimate_every=max(1, estimate_every),
            batch_ticks=batch,
            control=_control_options(control, trajectory, control_oracle, k_v, k_omega, cfg)))
    raise typer.Exit(code)


@app.command()
def hardware(
    rig: Annotated[str, typer.Option("--rig", help="'sim' or 'rospo'.")] = "sim",
    sim: Annotated[str, typer.Option("--sim", help="Simulated rig profile: ideal or rospo.")]
    = "ideal",
    rig_config: Annotated[Path | None, typer.Option("--rig-config", help="Rig TOML for "
                                                    "--rig rospo.")] = None,
    arm: Annotated[bool, typer.Option("--arm", help="Allow the motors to spin.")] = False,
    topology: opt.TopologyOpt = "line4",
    rate: opt.RateOpt = 500.0,
    seed: opt.SeedOpt = 1,
    duration: Annotated[str | None, typer.Option("--duration", help="Stop after this rig "
                                                 "time.")] = None,
    control: Annotated[bool, typer.Option("--control", help="Apply the agents' force "
                                          "commands.")] = False,
    namespace: NamespaceOpt = "rospo",
    zenoh_config: ZenohConfigOpt = None,
    connect: ConnectOpt = None,
    no_wait: Annotated[bool, typer.Option("--no-wait", help="Start ticking without waiting "
                                          "for the agents.")] = False,
    batch: BatchOpt = 1,
    fixed_batch: FixedBatchOpt = False,
    secure: SecureOpt = None,
) -> None:
    """The hardware process alone: drives the rig and publishes measurements, truth, status."""
    from hardware.process import HardwareOptions
    from hardware.process import main as hardware_main
    from transport.session import secure_config_file

    topo = opt.topology(topology)
    with secure_config_file(secure, "hardware", connect, zenoh_config) as (zcfg, eps):
        code = hardware_main(HardwareOptions(
            rig=rig, sim_profile=sim, rig_config=rig_config, arm=arm, agents=topo.agents,
            rate_hz=rate, seed=seed,
            duration_s=opt.duration(duration) if duration is not None else None,
            namespace=namespace, connect=eps, zenoh_config=zcfg,
            control=control, wait_for_agents=not no_wait, wait_timeout_s=60.0,
            batch_ticks=batch, grow_batch=not fixed_batch))
    raise typer.Exit(code)


@app.command()
def router(
    listen: Annotated[list[str] | None, typer.Option(
        "--listen", help="Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default: "
        "the --zenoh-config file's, else tcp/127.0.0.1:7447).")] = None,
    zenoh_config: ZenohConfigOpt = None,
    connect: ConnectOpt = None,
    namespace: NamespaceOpt = "rospo",
    secure: Annotated[Path | None, typer.Option(
        "--secure", help="Certificate directory of `agents certs make`: tls/ listeners only "
        "(default tls/localhost:7447), mutual TLS, and access control by role within "
        "--namespace.")] = None,
) -> None:
    """A Zenoh router alone (no zenohd needed), until Ctrl-C or SIGTERM: the fixed point of a
    multi-host run that hosts' agents and hardware connect to."""
    from agents.apps.router import RouterOptions, run_router
    from transport.keys import validate_namespace

    validate_namespace(namespace)
    code = run_router(RouterOptions(listen=tuple(listen or ()), zenoh_config=zenoh_config,
                                    connect=tuple(connect or ()), namespace=namespace,
                                    secure=secure))
    raise typer.Exit(code)


@app.command()
def watch(
    connect: Annotated[list[str], typer.Option(
        "--connect", help="The run's router, e.g. tcp/192.168.1.20:7447 (tls/... with "
        "--secure; repeatable).")],
    topology: opt.TopologyOpt = "line4",
    record: Annotated[Path | None, typer.Option("--record", help="Record every key of the "
                                                "run to this MCAP file.")] = None,
    summary: Annotated[Path | None, typer.Option("--summary", help="Summary JSON of the whole "
                                                 "team to write at the end.")] = None,
    idle: Annotated[str, typer.Option("--idle", help="Stop when the rig has sent no truth "
                                      "this long (once it started).")] = "10s",
    namespace: NamespaceOpt = "rospo",
    zenoh_config: ZenohConfigOpt = None,
    secure: Annotated[Path | None, typer.Option(
        "--secure", help="Certificate directory of `agents certs make`: join over mutual TLS "
        "as the 'observer' role (it may subscribe, never publish).")] = None,
) -> None:
    """Watch a running experiment from any machine: the live table of the whole team (every
    agent, wherever it runs), optionally recorded and summed up; ends when the run does (or on
    Ctrl-C, which leaves the run going and still writes the recording and summary)."""
    from agents.apps.watch import WatchOptions, run_watch

    topo = opt.topology(topology)
    code = run_watch(WatchOptions(
        topology_spec=topology, topology=topo, connect=tuple(connect), namespace=namespace,
        zenoh_config=zenoh_config, secure=secure, record=record, summary=summary,
        idle_s=opt.duration(idle, "--idle")))
    raise typer.Exit(code)


certs_app = typer.Typer(help="Certificates for --secure runs (mutual TLS, access by role).",
                        no_args_is_help=True)
app.add_typer(certs_app, name="certs")


@certs_app.command("make")
def certs_make(
    directory: Annotated[Path, typer.Argument(help="Directory to write ca.pem and "
                                              "<role>.pem/.key into.")],
    agents: Annotated[int, typer.Option("--agents", help="Number of agents (agent-1 … "
                                        "agent-N).")] = 4,
    host: Annotated[list[str] | None, typer.Option(
        "--host", help="Name or IP address the router is reached by, put in its certificate "
        "(repeatable; default: localhost, 127.0.0.1, rospo-odroid.local).")] = None,
    days: Annotated[int, typer.Option("--days", help="Validity in days.")] = 825,
    force: Annotated[bool, typer.Option("--force", help="Replace existing files.")] = False,
) -> None:
    """A private CA (ca.pem) and a key and certificate for each role — router, hardware,
    supervisor, agent-1..N, observer — whose common name is the role."""
    from agents.apps.certs import DEFAULT_ROUTER_HOSTS, make

    written = make(directory, agents, tuple(host) if host else DEFAULT_ROUTER_HOSTS, days, force)
    err_console.print(f"wrote {len(written)} files to {directory} (ca.key: keep it off the "
                      "robots)")


faults_app = typer.Typer(help="Change the network faults of a running experiment.",
                         no_args_is_help=True)
app.add_typer(faults_app, name="faults")


@faults_app.command("set")
def faults_set(
    link: Annotated[str | None, typer.Option("--link", help="'1-2' (both directions) or '1->2'; "
                                             "default: every link.")] = None,
    reset: Annotated[bool, typer.Option("--reset", help="Back to ideal (or to the default, "
                                        "for one link).")] = False,
    delay: opt.DelayOpt = None,
    jitter: opt.JitterOpt = None,
    distribution: opt.DistributionOpt = None,
    drop: opt.DropOpt = None,
    burst: opt.BurstOpt = None,
    duplicate: opt.DuplicateOpt = None,
    reorder: Annotated[bool | None, typer.Option("--reorder/--no-reorder", help="Let messages "
                                                 "overtake.")] = None,
    topology: Annotated[str | None, typer.Option(
        "--topology", help="Check the change against this topology before sending it (the "
        "running agents check it against their own in any case).")] = None,
    timeout: Annotated[str, typer.Option("--timeout", help="How long to wait for the agents' "
                                         "answers.")] = "5s",
    namespace: NamespaceOpt = "rospo",
    zenoh_config: ZenohConfigOpt = None,
    connect: ConnectOpt = None,
    secure: SecureOpt = None,
) -> None:
    """Change the faults of a running experiment: every running agent applies the change at
    once, answers with the rig time it took effect from (printed), or says why it refused it
    (exit status 1). Sent on NS/ctl/faults, so recordings keep it."""
    from agents.apps.fault_change import send_fault_change
    from transport.fault_spec import fault_change_from_cli

    topo = opt.topology(topology) if topology is not None else None
    spec = fault_change_from_cli(link=link, reset=reset, delay=delay, jitter=jitter,
                                 distribution=distribution, drop=drop, burst=burst,
                                 duplicate=duplicate, reorder=reorder,
                                 agents=topo.agents if topo else None,
                                 edges=topo.edges if topo else None)
    from transport.session import secure_config_file

    with secure_config_file(secure, "supervisor", connect, zenoh_config) as (zcfg, eps):
        answers = send_fault_change(spec, namespace=namespace, connect=list(eps) or None,
                                    zenoh_config=zcfg,
                                    timeout_s=opt.duration(timeout, "--timeout"))
    refused = False
    for agent, ack in sorted(answers.items()):
        if ack is None:
            err_console.print(f"agent {agent}: no answer")
            refused = True
        elif ack["ok"]:
            err_console.print(f"agent {agent}: applied from rig time t = {ack['t']:.3f} s")
        else:
            err_console.print(f"agent {agent}: refused: {ack.get('reason', '')}")
            refused = True
    err_console.print(f"fault change {spec}")
    if refused:
        raise typer.Exit(1)


_register_sweep_commands()


# -- entry point -----------------------------------------------------------------------------------
def main() -> None:
    # Child processes of `agents up --logs DIR` log at INFO with timestamps (ROSPO_LOG=INFO).
    logging.basicConfig(level=os.environ.get("ROSPO_LOG", "WARNING").upper(),
                        format="%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        app()
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except _user_errors() as exc:
        msg = str(exc) or exc.__class__.__name__
        print(f"agents: error: {msg}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
