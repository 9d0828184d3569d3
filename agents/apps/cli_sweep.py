"""`agents sweep` and `agents report` (docs/design.md, "CLI (contract)"); registered in agents.apps.cli.

Bad values raise ValueError / FaultSpecError / SweepError / ReportError with one line naming the
option; the main CLI prints it without a traceback.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Annotated

import typer

from agents.apps import cli_options as opt
from agents.apps.console import err_console, progress_bar
from transport.fault_spec import FaultSpecError, parse_burst, parse_duration, parse_probability

log = logging.getLogger(__name__)


def _items(text: str, option: str) -> list[str]:
    items = [part.strip() for part in text.split(",")]
    if not text.strip() or any(not part for part in items):
        raise FaultSpecError(f"{option}: expected a comma-separated list, got {text!r}")
    return items


def _durations(text: str, option: str) -> tuple[float, ...]:
    return tuple(parse_duration(item, option) for item in _items(text, option))


def sweep(
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="Sweep directory: runs.csv, runs/<cell>.json, plots/, README.md. "
        "Re-running into the same directory skips the cells already finished.")],
    topology: opt.TopologyOpt = "line4",
    drop: Annotated[str, typer.Option(
        "--drop", help="Loss rates (Bernoulli, every link), comma-separated: 0,0.1,0.3 or "
        "0,5%,10%.")] = "0",
    delay: Annotated[str, typer.Option(
        "--delay", help="Constant link delays, comma-separated: 0,10ms,50ms.")] = "0",
    jitter: Annotated[str, typer.Option(
        "--jitter", help="Jitters (random delay part), comma-separated: 0,2ms.")] = "0",
    distribution: Annotated[str, typer.Option(
        "--distribution", help="Jitter distributions, comma-separated: uniform,normal,pareto "
        "(cells without jitter are run once).")] = "uniform",
    burst: Annotated[list[str] | None, typer.Option(
        "--burst", help="Gilbert-Elliott burst loss 'p,r[,1-h[,1-k]]' (netem names), or 'off'; "
        "repeat the option for several values.")] = None,
    reorder: Annotated[bool, typer.Option(
        "--reorder", help="Let jittered messages overtake each other.")] = False,
    estimator: Annotated[str, typer.Option(
        "--estimator", help="Estimator variants, comma-separated: a preset (default, thesis) "
        "optionally with parameter overrides, e.g. default,thesis,default:consensus_order=1; "
        "consensus=first-order or =pi is the choice of --consensus (centroid balancing off).")]
    = "default",
    seeds: Annotated[int, typer.Option(
        "--seeds", help="Runs per setting, with seeds 1..N (faults and velocity noise).")] = 3,
    duration: Annotated[str | None, typer.Option(
        "--duration", help="Simulated time per run (default 30s).")] = None,
    noise: Annotated[float | None, typer.Option(
        "--noise", help="Contact-velocity noise σ per axis of the simulated load, m/s "
        "[default: 0].")] = None,
    load: Annotated[str | None, typer.Option(
        "--load", help="Simulated load: 'rospo' or 'random:SEED' (default rospo).")] = None,
    input: Annotated[Path | None, typer.Option(
        "--input", help="Measurement CSV (t,agent,fx,fy,vx,vy[,tau]) to replay instead of the "
        "simulated load; needs --truth.")] = None,
    truth: Annotated[Path | None, typer.Option(
        "--truth", help="Ground-truth CSV of --input (as written by `agents sim --truth`).")]
    = None,
    rate: opt.RateOpt = 500.0,
    window: Annotated[str, typer.Option(
        "--window", help="Final window of the error statistics.")] = "5s",
    plots: Annotated[bool, typer.Option(
        "--plots/--no-plots", help="Draw the PNG plots at the end (or later, with "
        "`agents report DIR`).")] = True,
    workers: Annotated[int, typer.Option(
        "--workers", "-j", help="Worker processes (the machine has "
        f"{os.cpu_count() or '?'} CPUs).")] = 2,
) -> None:
    """Run a grid of network fault settings × seeds offline (one replay per cell, in parallel),
    then plot error against loss rate and delay and write a README with the tolerated values."""
    from agents.apps.sweep import run_sweep
    from agents.runtime.sweep_grid import CsvInput, SimulatedInput, SweepError, SweepSpec

    if seeds < 1:
        raise SweepError(f"--seeds must be at least 1, got {seeds}")
    if workers < 1:
        raise SweepError(f"--workers must be at least 1, got {workers}")
    sim_options = [name for name, v in (("--duration", duration), ("--noise", noise),
                                        ("--load", load)) if v is not None]
    if input is not None:
        if truth is None:
            raise SweepError("--input needs --truth: errors are measured against the truth")
        if sim_options:
            raise SweepError(f"{', '.join(sim_options)} only apply to the simulated load, "
                             "not to --input")
        source: CsvInput | SimulatedInput = CsvInput(input, truth)
    elif truth is not None:
        raise SweepError("--truth only applies with --input")
    else:
        if noise is not None and not noise >= 0:
            raise SweepError(f"--noise must be >= 0, got {noise}")
        source = SimulatedInput(load or "rospo", opt.duration(duration or "30s"), noise or 0.0)
    spec = SweepSpec(
        topology=topology,
        drops=tuple(parse_probability(p, "--drop") for p in _items(drop, "--drop")),
        delays_s=_durations(delay, "--delay"),
        jitters_s=_durations(jitter, "--jitter"),
        distributions=tuple(_items(distribution, "--distribution")),
        bursts=tuple(parse_burst(b, "--burst") for b in burst) if burst else (None,),
        estimators=tuple(_items(estimator, "--estimator")),
        seeds=tuple(range(1, seeds + 1)), input=source, rate_hz=rate,
        window_s=opt.duration(window, "--window"), reorder=reorder)
    spec.check_estimators()
    started = time.perf_counter()
    with progress_bar("sweep", len(spec.cells())) as bar:
        result = run_sweep(spec, out, workers=workers, plots=plots,
                           progress=lambda done, total: bar.update(0, completed=done))
    elapsed = time.perf_counter() - started
    err_console.print(
        f"{result.total} cells ({spec.describe()}): {result.ran} run, {result.skipped} already "
        f"done, {result.failed} failed, in {elapsed:.1f} s; see {out / 'README.md'}")


def report(
    source: Annotated[Path, typer.Argument(
        help="A recording (run.mcap), a run summary (summary.json) or a sweep directory.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for the PNG plots and "
                                      "report.md.")],
) -> None:
    """Plot a run (estimates against truth, errors, consensus signals, phases, links) or a sweep,
    with report.md linking the plots and tabulating final estimates and errors."""
    from agents.apps.report import make_report

    started = time.perf_counter()
    page = make_report(source, out)
    err_console.print(f"wrote {page} and its plots in {time.perf_counter() - started:.1f} s")
