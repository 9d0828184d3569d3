"""Fault sweeps (`agents sweep`): run every unfinished cell of a grid in worker processes, record
each as it finishes, then write the sweep's page and plots.

The parts, lowest floor first: the grid, its cells and their ids (:mod:`agents.runtime.sweep_grid`);
running one cell (:mod:`agents.runtime.sweep_cell`, in a worker: :mod:`agents.apps.sweep_worker`);
the sweep directory (:mod:`agents.formats.sweep_store`); aggregation over seeds
(:mod:`agents.apps.sweep_stats`), plots (:mod:`agents.apps.sweep_plots`) and the page
(:mod:`agents.apps.sweep_page`).

Cells run in worker processes (``ProcessPoolExecutor``, spawn context), at most `workers` in
flight, so a killed sweep loses only the cells in flight. Resuming: a cell's id is a hash of
everything that determines its result (`sweep_grid.cell_id`), so re-running a spec into the same
directory skips every cell with a row and a summary. Failed cells get a row with ``error`` set and
are retried by the next run (a worker may have been killed from outside).
"""

from __future__ import annotations

import logging
import multiprocessing
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from agents.apps.sweep_page import render_sweep
from agents.apps.sweep_worker import run_task
from agents.formats.sweep_store import RunStore, write_sweep_meta
from agents.runtime.load_choice import load_params
from agents.runtime.sweep_cell import CellOutcome, CellTask, error_text
from agents.runtime.sweep_grid import SWEEP_FORMAT, SimulatedInput, SweepError, SweepSpec, cell_id
from topologies import load_topology

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


@dataclass
class SweepResult:
    """What `run_sweep` did: cells in the grid, run now, already finished, failed now; every
    row of the grid's cells (grid order) and the files of the page and plots."""

    out_dir: Path
    total: int
    ran: int
    skipped: int
    failed: int
    rows: list[dict[str, str]]
    files: list[Path]


def run_sweep(spec: SweepSpec, out_dir: Path, workers: int = 2,
              progress: Progress | None = None, plots: bool = True) -> SweepResult:
    """Run every unfinished cell of `spec` in `workers` processes, then write the README, with
    plots unless `plots` is False (`agents report DIR` draws them later).

    `progress(done, total)` is called after each cell (finished now or before). Raises
    SweepError (or TopologyError, ValueError from the input) for a spec that cannot run at all.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"workers: expected a positive integer, got {workers!r}")
    topo = load_topology(spec.topology)
    if isinstance(spec.input, SimulatedInput):
        load_params(spec.input.load, topo.n)  # a bad --load fails here, not in every cell
    identity = spec.input.identity()
    context = {"graph": {"agents": list(topo.agents), "edges": [list(e) for e in topo.edges]},
               "rate_hz": spec.rate_hz, "window_s": spec.window_s, "reorder": spec.reorder,
               "input": identity, "targets": dict(spec.targets)}
    cells = spec.cells()
    ids = [cell_id(c, context) for c in cells]
    graph = (topo.name, topo.agents, topo.edges)
    tasks = [CellTask(i, c, graph, spec.input, spec.input.describe(), spec.rate_hz,
                      spec.window_s, spec.reorder, tuple(spec.targets.items()))
             for i, c in zip(ids, cells)]

    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"format": SWEEP_FORMAT, "spec": spec.to_dict(), "graph": topo.to_dict(),
            "input": identity, "input_text": spec.input.describe(),
            "grid_text": spec.describe(), "cells": ids}
    write_sweep_meta(out_dir, meta)
    store = RunStore(out_dir)
    todo = [t for t in tasks if not store.finished(t.cell_id)]
    skipped = len(tasks) - len(todo)
    done = skipped
    failed = 0
    if skipped:
        log.info("sweep %s: %d of %d cells already finished", out_dir, skipped, len(tasks))
    if progress is not None:
        progress(done, len(tasks))

    def finished(outcome: CellOutcome) -> None:
        nonlocal done, failed
        store.add(outcome)
        done += 1
        failed += bool(outcome.row.get("error"))
        if progress is not None:
            progress(done, len(tasks))

    try:
        _run_in_pool(todo, workers, finished)
    finally:
        store.close()
    rows = [store.rows[i] for i in ids if i in store.rows]
    files = render_sweep(meta, rows, out_dir, plots=plots)
    return SweepResult(out_dir, len(tasks), len(todo), skipped, failed, rows, files)


def _run_in_pool(tasks: Sequence[CellTask], workers: int,
                 on_done: Callable[[CellOutcome], None]) -> None:
    """At most `workers` cells in flight, so a killed sweep loses no more than those. A worker
    that dies (killed, out of memory) fails the cells in flight; the rest go to a new pool."""
    queue = deque(tasks)
    ctx = multiprocessing.get_context("spawn")
    while queue:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(queue)), mp_context=ctx)
        in_flight: dict[Future[CellOutcome], CellTask] = {}
        broken = False
        try:
            while (queue and not broken) or in_flight:
                while queue and not broken and len(in_flight) < workers:
                    task = queue.popleft()
                    try:
                        in_flight[pool.submit(run_task, task)] = task
                    except BrokenProcessPool:
                        queue.appendleft(task)
                        broken = True
                finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    task = in_flight.pop(fut)
                    try:
                        outcome = fut.result()
                    except BrokenProcessPool as exc:
                        broken = True
                        outcome = _failed(task, f"worker process died with this cell or "
                                                f"another in flight ({exc})")
                    except Exception as exc:  # e.g. a result that cannot be pickled
                        outcome = _failed(task, error_text(exc))
                    on_done(outcome)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _failed(task: CellTask, reason: str) -> CellOutcome:
    log.warning("sweep cell %s failed: %s", task.cell_id, reason)
    return CellOutcome.failed(task, reason)
