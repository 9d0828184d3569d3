"""What a sweep's worker process runs for one cell (:func:`run_task`): load the cell's input, run
it (:mod:`agents.runtime.sweep_cell`), and return its runs.csv row and its run summary.

Workers are started fresh (spawn) and import this module: it and what it imports stay below the
command line — no typer, rich or matplotlib (tests/test_sweep.py checks), so that a worker starts
quickly and holds no terminal state. Inputs are cached per worker: consecutive cells of a grid
share theirs (`SweepSpec.cells` is seed-major).
"""

from __future__ import annotations

import logging
import os
import time
from functools import lru_cache
from typing import Any

from agents.formats.csvfiles import read_measurement_ticks, read_truth
from agents.formats.summary import offline_summary
from agents.runtime.load_choice import load_params
from agents.runtime.simulate import simulate_load
from agents.runtime.sweep_cell import CellOutcome, CellRun, CellTask, error_text, run_cell
from agents.runtime.sweep_grid import SimulatedInput, SweepInput
from agents.runtime.tick import Tick
from hardware.sim.load import Truth

log = logging.getLogger(__name__)


@lru_cache(maxsize=2)
def _input_data(inp: SweepInput, agents: tuple[int, ...], rate_hz: float,
                seed: int) -> tuple[list[Tick], list[Truth]]:
    """Ticks and truths of an input, cached per worker (consecutive cells share them)."""
    if isinstance(inp, SimulatedInput):
        run = simulate_load(load_params(inp.load, len(agents)), agents, duration_s=inp.duration_s,
                            rate_hz=rate_hz, vel_noise_std=inp.noise, seed=seed)
        return run.ticks, run.truths
    return list(read_measurement_ticks(inp.measurements, agents)), read_truth(inp.truth, agents)


def run_task(task: CellTask) -> CellOutcome:
    """Run one cell; never raises for a problem of the cell (its row gets `error` instead)."""
    started = time.perf_counter()
    summary: dict[str, Any] | None = None
    row = task.base_row()
    try:
        run = run_cell(task, _input_data)
        summary = cell_summary(task, run)
        row.update(run.results)
        row["error"] = ""
    except Exception as exc:  # one cell's failure must not stop the sweep
        log.warning("sweep cell %s failed: %s", task.cell_id, error_text(exc))
        row["error"] = error_text(exc)
    row["wall_s"] = round(time.perf_counter() - started, 3)
    row["worker"] = os.getpid()
    return CellOutcome(task.cell_id, row, summary)


def cell_summary(task: CellTask, run: CellRun) -> dict[str, Any]:
    """The cell's run summary (docs/design.md "Run summary"), with each agent's RMS errors and
    convergence times and a ``sweep`` entry naming the cell."""
    cell, result, topo = task.cell, run.replay, run.topology
    windows = result.windows or {}
    summary = offline_summary(result, {
        "topology": topo.name, "graph": topo.to_dict(), "rate_hz": task.rate_hz,
        "seed": cell.seed, "faults": run.plan.to_dict(),
        "rig": "sim" if isinstance(task.input, SimulatedInput) else "replay",
        "estimator": cell.estimator, "input": task.input_text, "window_s": task.window_s,
        "targets": dict(task.targets)}, "sweep",
        extra=lambda i: {"rms": windows[i].rms(), "convergence_s": run.convergence[i]})
    summary["sweep"] = {"cell_id": task.cell_id, "settings": cell.settings()}
    return summary
