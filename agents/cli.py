"""The `agents` command line (DESIGN.md, "CLI (contract)")."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from agents import cli_options as opt
from agents.console import err_console, estimates_table, progress_bar

log = logging.getLogger(__name__)

app = typer.Typer(
    help="Decentralized estimation of an unknown load by networked agents.\n\n"
         "Start with `agents replay --generate` (offline, simulated load) or `agents up` (live).",
    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    rich_markup_mode=None)
topo_app = typer.Typer(help="Inspect communication topologies.", no_args_is_help=True)
app.add_typer(topo_app, name="topo")


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input, reported in one line without a traceback."""
    from agents.csvfiles import DataError
    from agents.replay import ReplayError
    from topologies import TopologyError
    from transport.fault_spec import FaultSpecError

    return (DataError, ReplayError, TopologyError, FaultSpecError, ValueError, OSError)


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
) -> None:
    """Simulate the load model and write a measurement CSV (and its ground truth)."""
    from agents.csvfiles import write_measurements, write_truth
    from agents.simulate import simulate_load

    topo = opt.topology(topology)
    params = opt.load_params(load, topo.n)
    seconds = opt.duration(duration)
    run = _simulate(params, topo, seconds, rate, noise, seed, simulate_load)
    with out.open("w", encoding="utf-8") as fh:
        write_measurements(fh, run.ticks)
    if truth is not None:
        with truth.open("w", encoding="utf-8") as fh:
            write_truth(fh, topo.agents, run.truths)
    err_console.print(f"wrote {len(run.ticks)} ticks × {topo.n} agents to {out}"
                      + (f", truth to {truth}" if truth else ""))


def _simulate(params, topo, seconds, rate, noise, seed, simulate_load):
    total = round(seconds * rate)
    with progress_bar("simulating", total) as bar:
        return simulate_load(params, topo.agents, duration_s=seconds, rate_hz=rate,
                             vel_noise_std=noise, seed=seed,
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
    estimator: opt.EstimatorOpt = "default",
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
    window: Annotated[str, typer.Option("--window", help="Final window for error "
                                        "statistics.")] = "5s",
) -> None:
    """Run one estimator per agent offline, on a virtual clock, neighbours' messages through an
    in-process network with the given faults (ideal: one tick late)."""
    from agents.csvfiles import read_truth
    from agents.csvpipe import BackgroundEstimateWriter, BackgroundTicks
    from agents.replay import ReplayError
    from agents.replay import replay as run_replay
    from agents.simulate import simulate_load
    from agents.summary import agent_entry, write_summary

    topo = opt.topology(topology)
    cfg = opt.estimator_config(estimator, rate)
    plan = opt.fault_plan(topo, seed, faults, delay=delay, jitter=jitter,
                          distribution=distribution, drop=drop, burst=burst,
                          duplicate=duplicate, reorder=reorder)
    window_s = opt.duration(window, "--window")
    truths = None
    if generate:
        if input is not None:
            raise ReplayError("give either an input file or --generate, not both")
        run = _simulate(opt.load_params(load, topo.n), topo, opt.duration(duration), rate, noise,
                        seed, simulate_load)
        ticks, truths, total = iter(run.ticks), run.truths, len(run.ticks)
        source = f"simulated load {load}, noise {noise} m/s"
    elif input is None:
        raise ReplayError("give a measurement CSV or MCAP file, or --generate")
    elif input.suffix == ".mcap":
        from agents.recording_input import read_recorded_ticks

        ticks, total = read_recorded_ticks(input, topo.agents), None
        source = str(input)
    else:
        ticks, total = iter(BackgroundTicks(input, topo.agents)), _count_ticks(input, topo.n)
        source = str(input)
    if truth is not None:
        truths = read_truth(truth, topo.agents)

    writer = BackgroundEstimateWriter(out) if out is not None else None
    started = time.perf_counter()
    try:
        with progress_bar("replaying", total) as bar:
            result = run_replay(
                ticks, topo, cfg, plan=plan, truths=truths, window_s=window_s,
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
        agents_out = {
            str(i): agent_entry(e, result.windows[i].last if result.windows else None)
            for i, e in result.final.items()}
        write_summary(summary, {
            "config": {"topology": topo.name, "graph": topo.to_dict(), "rate_hz": rate,
                       "seed": seed, "faults": plan.to_dict(), "rig": "replay",
                       "estimator": estimator, "input": source},
            "ticks": result.ticks, "agents": agents_out,
            "links": {name: s.to_dict() for name, s in result.links.items()},
            "stops": [{"t": result.duration_s, "process": "replay", "reason": "end of input"}]})


def _count_ticks(path: Path, n_agents: int) -> int | None:
    try:
        with path.open("rb") as fh:
            rows = sum(1 for _ in fh) - 1
    except OSError:
        return None
    return max(rows // n_agents, 0)


# -- entry point -----------------------------------------------------------------------------------
def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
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
