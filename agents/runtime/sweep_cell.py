"""One cell of a fault sweep: replay its input through its faulty network and score it.

What a cell's row says (the worst agent's errors): ``rms_<q>`` the RMS over the final
``window_s`` seconds, ``last_<q>`` the error at the last tick (``inf``: not estimated there),
``conv_<q>_s`` the convergence time — the start of the final stretch of ticks over which every
agent's error, as a running RMS over about half a second (:class:`ConvergenceTracker`), stays
within the sweep's targets (``inf``: not within them at the last tick) — and the link counters
summed over the directed links (:func:`link_totals`).

Pure computation on the input's ticks and truths, which the caller loads (a worker process
caches them across consecutive cells): no file is read or written here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from agents.estimator.messages import Estimate
from agents.runtime.replay import ReplayResult, replay
from agents.runtime.scoring import QUANTITIES, estimate_errors, worst
from agents.runtime.sweep_grid import Cell, SimulatedInput, SweepInput, burst_text, milliseconds
from agents.runtime.tick import Tick
from hardware.sim.load import Truth
from topologies import Topology
from transport.faults import FaultPlan
from transport.link_model import LinkStats

# (input, agents, rate_hz, seed) -> the input's ticks and truths, one truth per tick.
InputLoader = Callable[[SweepInput, tuple[int, ...], float, int], tuple[list[Tick], list[Truth]]]


@dataclass(frozen=True)
class CellTask:
    """Everything a worker needs to run one cell (picklable)."""

    cell_id: str
    cell: Cell
    graph: tuple[str, tuple[int, ...], tuple[tuple[int, int], ...]]
    input: SweepInput
    input_text: str
    rate_hz: float
    window_s: float
    reorder: bool
    targets: tuple[tuple[str, float], ...]

    def base_row(self) -> dict[str, Any]:
        """The row's settings columns, known before the cell runs."""
        c = self.cell
        return {"cell_id": self.cell_id, "topology": self.graph[0], "input": self.input_text,
                "estimator": c.estimator, "seed": c.seed, "drop": c.drop,
                "delay_ms": milliseconds(c.delay), "jitter_ms": milliseconds(c.jitter),
                "distribution": c.distribution, "burst": burst_text(c.burst),
                "reorder": self.reorder}


@dataclass(frozen=True)
class CellOutcome:
    """A finished cell: its row (settings, results or `error`) and its run summary (None if it
    failed)."""

    cell_id: str
    row: dict[str, Any]
    summary: dict[str, Any] | None

    @classmethod
    def failed(cls, task: CellTask, reason: str) -> CellOutcome:
        """The outcome of a cell that did not run to the end, `reason` in one line."""
        return cls(task.cell_id, {**task.base_row(), "error": reason}, None)


def error_text(exc: BaseException) -> str:
    """An exception as one line for a row's `error` column: 'Type: message'."""
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"


@dataclass
class ConvergenceTracker:
    """Convergence time per quantity: the start of the final stretch of ticks over which the
    error's running RMS stays within its threshold (None while it is outside, or the quantity is
    not estimated). The running RMS is the square root of an exponentially weighted mean of
    the squared error with time constant `tau_s`, so that single noisy ticks over the bound do
    not count as divergence while a real departure does; it restarts from the first error after
    a tick without estimate."""

    thresholds: Mapping[str, float]
    tau_s: float = 0.5
    since: dict[str, float | None] = field(default_factory=dict)
    mean_sq: dict[str, float] = field(default_factory=dict)
    last_t: float | None = None

    def add(self, t: float, errors: Mapping[str, float | None]) -> None:
        gain = 0.0 if self.last_t is None else min(1.0, (t - self.last_t) / self.tau_s)
        self.last_t = t
        since, mean_sq = self.since, self.mean_sq
        for q, limit in self.thresholds.items():
            err = errors[q]
            if err is None:
                mean_sq.pop(q, None)
                since[q] = None
                continue
            prev = mean_sq.get(q)
            ms = err * err if prev is None else prev + gain * (err * err - prev)
            mean_sq[q] = ms
            if not ms <= limit * limit:
                since[q] = None
            elif since.get(q) is None:
                since[q] = t

    def time(self, q: str) -> float | None:
        return self.since.get(q)


@dataclass(frozen=True)
class CellRun:
    """What running a cell gave: the row's result columns (`results`), and what its run summary
    is made of — the graph, the fault plan, the replay (final estimates, error windows, link
    statistics) and each agent's convergence time per quantity."""

    results: dict[str, Any]
    topology: Topology
    plan: FaultPlan
    replay: ReplayResult
    convergence: dict[int, dict[str, float | None]]


def run_cell(task: CellTask, load_input: InputLoader) -> CellRun:
    """Replay the cell's input through its faulty network and score every tick against the truth.
    The estimator configuration is built before the input is loaded, so that a variant the
    estimator rejects fails at once. Raises for any problem of the cell."""
    cell = task.cell
    name, agents, edges = task.graph
    topo = Topology.build(name, agents, edges)
    config = cell.config(task.rate_hz)
    input_seed = cell.seed if isinstance(task.input, SimulatedInput) and task.input.noise else 0
    ticks, truths = load_input(task.input, topo.agents, task.rate_hz, input_seed)
    plan = FaultPlan(default=cell.faults(task.reorder), seed=cell.seed)
    trackers = {i: ConvergenceTracker(dict(task.targets)) for i in topo.agents}
    index = {a: pos for pos, a in enumerate(topo.agents)}

    def track(e: Estimate) -> None:
        # replay scores only its final window; convergence needs every tick's errors (~1 µs).
        trackers[e.agent].add(e.t, estimate_errors(e, truths[e.k], index[e.agent]))

    result = replay(ticks, topo, config, plan=plan, truths=truths, window_s=task.window_s,
                    on_estimate=track)
    windows = result.windows or {}
    rms = worst(windows.values(), "rms")
    results: dict[str, Any] = {"ticks": result.ticks}
    for q in QUANTITIES:
        last = [w.last.get(q) for w in windows.values()]
        conv = [trackers[i].time(q) for i in topo.agents]
        results[f"rms_{q}"] = rms[q]
        results[f"last_{q}"] = math.inf if None in last else max(last)  # type: ignore[type-var]
        results[f"conv_{q}_s"] = math.inf if None in conv else max(conv)  # type: ignore[type-var]
    results.update(link_totals(result.links))
    convergence = {i: {q: trackers[i].time(q) for q in QUANTITIES} for i in topo.agents}
    return CellRun(results, topo, plan, result, convergence)


def link_totals(links: Mapping[str, LinkStats]) -> dict[str, Any]:
    """Counters summed over the directed links, realised loss rate, delay percentiles (ms)
    averaged over the links that delivered something."""
    out: dict[str, Any] = {k: sum(getattr(s, k) for s in links.values())
                           for k in ("sent", "delivered", "dropped", "duplicated", "stale")}
    out["loss"] = out["dropped"] / out["sent"] if out["sent"] else math.nan
    for p in ("p50", "p95", "p99"):
        vals = [getattr(s, f"delay_{p}") for s in links.values()]
        vals = [v for v in vals if v is not None]
        out[f"delay_{p}_ms"] = round(sum(vals) / len(vals) * 1e3, 6) if vals else math.nan
    return out
