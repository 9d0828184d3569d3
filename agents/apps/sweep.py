"""Fault sweeps (`agents sweep`): a grid of network fault settings × seeds, one offline run per cell.

Grid: loss rate (Bernoulli ``drop``) × constant ``delay``, optionally × ``jitter`` × jitter
``distribution`` × Gilbert–Elliott ``burst`` × estimator variant, × seeds. Every cell applies the
same :class:`~transport.faults.LinkFaults` to every directed link (DESIGN.md, "Faults"), seeded
with the cell's seed, and replays (:func:`agents.runtime.replay.replay`) either the simulated load
(:class:`SimulatedInput`; the seed also draws the velocity noise) or a given measurement CSV and
its ground truth (:class:`CsvInput`).

Cells run in worker processes (``ProcessPoolExecutor``, spawn context). The sweep directory:

- ``sweep.json``: the spec, the resolved graph, the input's identity and the list of cell ids;
- ``runs.csv``: one row per finished cell (:data:`COLUMNS`), appended, flushed and fsynced as
  each cell finishes; ``runs/<cell-id>.json``: that run's summary (DESIGN.md "Run summary", plus
  ``rms``/``convergence_s`` per agent and a ``sweep`` entry), written before its row;
- ``plots/*.png`` and ``README.md``: written when the grid is done (:func:`render_sweep`).

Resuming: a cell's id is a hash of everything that determines its result (graph, rate, fault
settings, estimator preset and overrides, seed, input — CSV inputs by content — error window,
targets, row format), so re-running a spec skips every cell with a row and a summary; a killed
sweep loses only the cells in flight. Failed cells get a row with ``error`` set and are retried by
the next run (a worker may have been killed from outside).

Errors in a row are the worst agent's: ``rms_<q>`` RMS over the final ``window_s`` seconds,
``last_<q>`` at the last tick (``inf``: not estimated there). ``conv_<q>_s`` is the convergence
time: the start of the final stretch of ticks over which every agent's error, as a running RMS
over about half a second (:class:`ConvergenceTracker`), stays within :data:`TARGETS` (``inf``:
not within it at the last tick).

Targets (:data:`TARGETS`, used for convergence and for the tolerated loss/delay of the README):
ω 8 mrad/s, ẑ_i 5 mm, ẑ_C 1.5 cm, J 5 %, m 5 %, v_C 2 cm/s — the accuracy the estimator is asked
to reach with realistic contact-velocity noise (5 mm/s) on an ideal network. A fault setting that
keeps the median error within them costs no more accuracy than the sensors already do; "2× the
ideal-network error" would instead call a 1 µrad/s ω error a failure on a noise-free simulation.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import multiprocessing
import os
import re
import statistics
import tempfile
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from itertools import product
from pathlib import Path
from typing import Any

from agents.apps.cli_options import load_params
from agents.apps.console import UNITS
from agents.estimator import PRESETS, EstimatorConfig
from agents.formats.csvfiles import Tick, read_measurement_ticks, read_truth
from agents.formats.summary import agent_entry, write_summary
from agents.runtime.replay import replay
from agents.runtime.scoring import QUANTITIES, estimate_errors, worst
from agents.runtime.simulate import simulate_load
from hardware.sim.load import Truth
from topologies import Topology, load_topology
from transport.faults import DISTRIBUTIONS, FaultPlan, GilbertElliott, LinkFaults, LinkStats

log = logging.getLogger(__name__)

SWEEP_FORMAT = 1

TARGETS: dict[str, float] = {"omega": 8e-3, "z": 5e-3, "z_c": 1.5e-2, "J": 0.05, "m": 0.05,
                             "v_c": 0.02}
LABELS = {"omega": "ω", "z": "ẑ_i", "z_c": "ẑ_C", "J": "J", "m": "m", "v_c": "v_C"}

SETTING_COLUMNS = ("cell_id", "topology", "input", "estimator", "seed", "drop", "delay_ms",
                   "jitter_ms", "distribution", "burst", "reorder")
# Settings that make separate plots (drop and delay are the plots' axes; the seed their spread).
VARIANT_COLUMNS = ("jitter_ms", "distribution", "burst", "estimator")
RESULT_COLUMNS = (*(f"rms_{q}" for q in QUANTITIES), *(f"last_{q}" for q in QUANTITIES),
                  *(f"conv_{q}_s" for q in QUANTITIES))
LINK_COLUMNS = ("sent", "delivered", "dropped", "duplicated", "stale", "loss", "delay_p50_ms",
                "delay_p95_ms", "delay_p99_ms")
RUN_COLUMNS = ("ticks", "wall_s", "worker", "error")
COLUMNS = (*SETTING_COLUMNS, *RESULT_COLUMNS, *LINK_COLUMNS, *RUN_COLUMNS)

Progress = Callable[[int, int], None]


class SweepError(ValueError):
    """A sweep specification or directory that cannot be used (one line naming the problem)."""


# --- the specification ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SimulatedInput:
    """The simulated load (`agents.runtime.simulate`): `load` 'rospo' or 'random:SEED', `duration_s`
    seconds, white contact-velocity noise of std `noise` m/s per axis (drawn with the cell's seed)."""

    load: str = "rospo"
    duration_s: float = 30.0
    noise: float = 0.0

    def identity(self) -> dict[str, Any]:
        return {"kind": "simulated", "load": self.load, "duration_s": self.duration_s,
                "noise": self.noise}

    def describe(self) -> str:
        return f"simulated {self.load}, {self.duration_s:g} s, noise {self.noise:g} m/s"


@dataclass(frozen=True)
class CsvInput:
    """A measurement CSV (`t,agent,fx,fy,vx,vy[,tau]`) and its ground-truth CSV (`write_truth`)."""

    measurements: Path
    truth: Path

    def identity(self) -> dict[str, Any]:
        """Keyed by content, so a moved or copied file keeps its finished cells."""
        return {"kind": "csv", "measurements_sha256": _file_digest(self.measurements),
                "truth_sha256": _file_digest(self.truth)}

    def describe(self) -> str:
        return f"{self.measurements.name} + {self.truth.name}"


SweepInput = SimulatedInput | CsvInput


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with path.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise SweepError(f"cannot read {path}: {exc.strerror or exc}") from None
    return h.hexdigest()


def parse_estimator_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``PRESET[:FIELD=VALUE[:FIELD=VALUE...]]`` -> (preset name, field overrides).

    E.g. ``default``, ``thesis``, ``default:consensus_order=1``. Names and value types are
    checked here; whether a value is in range is the estimator's call (EstimatorConfig).
    """
    name, *items = (part.strip() for part in text.split(":"))
    if name not in PRESETS:
        raise SweepError(f"estimator {text!r}: unknown preset {name!r} "
                         f"(use {' or '.join(sorted(PRESETS))}, optionally :FIELD=VALUE)")
    base = PRESETS[name]
    kinds = {f.name: type(getattr(base, f.name)) for f in fields(base)}
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, value = (s.strip() for s in item.partition("="))
        if not sep or not key:
            raise SweepError(f"estimator {text!r}: expected FIELD=VALUE, got {item!r}")
        if key not in kinds:
            raise SweepError(f"estimator {text!r}: the estimator has no parameter {key!r}")
        overrides[key] = _typed(value, kinds[key], f"estimator {text!r}: {key}")
    return name, overrides


def _typed(text: str, kind: type, what: str) -> Any:
    if kind is bool:
        if text.lower() in ("true", "yes", "on", "1"):
            return True
        if text.lower() in ("false", "no", "off", "0"):
            return False
        raise SweepError(f"{what}: expected true or false, got {text!r}")
    try:
        return kind(text)
    except ValueError:
        raise SweepError(f"{what}: expected {kind.__name__}, got {text!r}") from None


def estimator_config(variant: str, rate_hz: float) -> EstimatorConfig:
    """The EstimatorConfig of an estimator variant at `rate_hz`; ValueError if out of range."""
    name, overrides = parse_estimator_variant(variant)
    return replace(PRESETS[name], **overrides).with_rate(rate_hz)


def _canonical_variant(text: str) -> str:
    name, overrides = parse_estimator_variant(text)
    return ":".join([name, *(f"{k}={v}" for k, v in overrides.items())])


def _axis(value: Iterable[Any], name: str) -> tuple[Any, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        value = (value,)
    items = tuple(value)
    if not items:
        raise SweepError(f"{name}: give at least one value")
    seen: set[Any] = set()
    for v in items:
        key = json.dumps(v.to_dict() if isinstance(v, GilbertElliott) else v, default=str)
        if key in seen:
            text = _burst_text(v) if isinstance(v, GilbertElliott) else repr(v)
            raise SweepError(f"{name}: {text} is given twice")
        seen.add(key)
    return items


def _number(x: object, name: str, low: float = 0.0, high: float = math.inf) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not low <= x <= high:
        span = f"in [{low:g}, {high:g}]" if math.isfinite(high) else f">= {low:g}"
        raise SweepError(f"{name}: expected a number {span}, got {x!r}")
    return float(x)


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep. Durations in seconds, probabilities in [0, 1].

    Axes (tuples; every combination is a cell, for every seed): `drops`, `delays_s`, `jitters_s`,
    `distributions` (of the jitter; irrelevant, hence folded, where jitter is 0), `bursts`
    (GilbertElliott or None), `estimators` (variants, see :func:`parse_estimator_variant`).
    `targets`: per quantity, the error bound used for convergence times and tolerated values.
    """

    topology: str = "line4"
    drops: tuple[float, ...] = (0.0,)
    delays_s: tuple[float, ...] = (0.0,)
    jitters_s: tuple[float, ...] = (0.0,)
    distributions: tuple[str, ...] = ("uniform",)
    bursts: tuple[GilbertElliott | None, ...] = (None,)
    estimators: tuple[str, ...] = ("default",)
    seeds: tuple[int, ...] = (1,)
    input: SweepInput = field(default_factory=SimulatedInput)
    rate_hz: float = 500.0
    window_s: float = 5.0
    reorder: bool = False
    targets: Mapping[str, float] = field(default_factory=lambda: dict(TARGETS))

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("drops", tuple(_number(p, "drop", 0.0, 1.0) for p in _axis(self.drops, "drop")))
        for name, what in (("delays_s", "delay"), ("jitters_s", "jitter")):
            put(name, tuple(_number(d, what) for d in _axis(getattr(self, name), what)))
            if any(math.isinf(d) for d in getattr(self, name)):
                raise SweepError(f"{what}: durations must be finite")
        put("distributions", _axis(self.distributions, "distribution"))
        for d in self.distributions:
            if d not in DISTRIBUTIONS:
                raise SweepError(f"distribution: unknown {d!r} (use {', '.join(DISTRIBUTIONS)})")
        put("bursts", _axis(self.bursts, "burst"))
        for b in self.bursts:
            if b is not None and not isinstance(b, GilbertElliott):
                raise SweepError(f"burst: expected Gilbert-Elliott parameters or None, got {b!r}")
        # Duplicates are checked again once spelling differences are normalised away.
        put("estimators", _axis((_canonical_variant(e) for e in
                                 _axis(self.estimators, "estimator")), "estimator"))
        put("seeds", _axis(self.seeds, "seed"))
        for seed in self.seeds:
            if isinstance(seed, bool) or not isinstance(seed, int):
                raise SweepError(f"seed: expected an integer, got {seed!r}")
        if not isinstance(self.topology, str) or not self.topology:
            raise SweepError("topology: expected a name, generator or file path")
        if isinstance(self.input, SimulatedInput):
            if not (_number(self.input.duration_s, "duration") > 0
                    and math.isfinite(self.input.duration_s)):
                raise SweepError(f"duration: must be positive, got {self.input.duration_s!r}")
            _number(self.input.noise, "noise")
        elif not isinstance(self.input, CsvInput):
            raise SweepError(f"input: expected SimulatedInput or CsvInput, got {self.input!r}")
        if not (_number(self.rate_hz, "rate") > 0 and math.isfinite(self.rate_hz)):
            raise SweepError(f"rate: must be positive, got {self.rate_hz!r}")
        if not _number(self.window_s, "window") > 0:
            raise SweepError(f"window: must be positive, got {self.window_s!r}")
        if not isinstance(self.reorder, bool):
            raise SweepError(f"reorder: expected true or false, got {self.reorder!r}")
        if set(self.targets) != set(QUANTITIES):
            raise SweepError(f"targets: expected one per quantity {', '.join(QUANTITIES)}")
        put("targets", {q: _number(self.targets[q], f"target {q}") for q in QUANTITIES})
        if not all(v > 0 for v in self.targets.values()):
            raise SweepError("targets: every target must be positive")

    def cells(self) -> list[Cell]:
        """Every cell, seed-major (consecutive cells share their input, which workers cache)."""
        out: dict[Cell, None] = {}
        for seed, est, dist, jitter, burst, delay, drop in product(
                self.seeds, self.estimators, self.distributions, self.jitters_s, self.bursts,
                self.delays_s, self.drops):
            out[Cell(drop, delay, jitter, dist if jitter > 0 else "uniform", burst, est,
                     seed)] = None
        return list(out)

    def check_estimators(self) -> None:
        """Build every estimator variant once: ValueError for a value the estimator rejects
        (the CLI calls this before a sweep; `run_sweep` records such cells as failed)."""
        for variant in self.estimators:
            try:
                estimator_config(variant, self.rate_hz)
            except ValueError as exc:
                raise SweepError(f"estimator {variant!r}: {exc}") from None

    def describe(self) -> str:
        """The grid in one line: 'loss 0, 0.1 × delay 0, 10 ms × seeds 1, 2'."""
        parts = [f"loss {', '.join(f'{p:g}' for p in self.drops)}",
                 f"delay {', '.join(f'{_ms(d):g}' for d in self.delays_s)} ms"]
        if self.jitters_s != (0.0,):
            parts.append(f"jitter {', '.join(f'{_ms(j):g}' for j in self.jitters_s)} ms "
                         f"({', '.join(self.distributions)})")
        if self.bursts != (None,):
            parts.append("burst " + ", ".join(_burst_text(b) or "off" for b in self.bursts))
        if self.estimators != ("default",):
            parts.append("estimator " + ", ".join(self.estimators))
        parts.append(f"seeds {', '.join(map(str, self.seeds))}")
        return " × ".join(parts) + (", reordering allowed" if self.reorder else "")

    def to_dict(self) -> dict[str, Any]:
        inp = self.input
        return {
            "topology": self.topology, "drops": list(self.drops), "delays_s": list(self.delays_s),
            "jitters_s": list(self.jitters_s), "distributions": list(self.distributions),
            "bursts": [None if b is None else b.to_dict() for b in self.bursts],
            "estimators": list(self.estimators), "seeds": list(self.seeds),
            "input": (inp.identity() if isinstance(inp, SimulatedInput) else
                      {"kind": "csv", "measurements": str(inp.measurements),
                       "truth": str(inp.truth)}),
            "rate_hz": self.rate_hz, "window_s": self.window_s, "reorder": self.reorder,
            "targets": dict(self.targets)}


@dataclass(frozen=True)
class Cell:
    """One run of the grid: the fault settings of every link, the estimator variant, the seed."""

    drop: float
    delay: float
    jitter: float
    distribution: str
    burst: GilbertElliott | None
    estimator: str
    seed: int

    def faults(self, reorder: bool) -> LinkFaults:
        return LinkFaults(delay=self.delay, jitter=self.jitter, distribution=self.distribution,
                          drop=self.drop, burst=self.burst, reorder=reorder)

    def settings(self) -> dict[str, Any]:
        return {"drop": self.drop, "delay_s": self.delay, "jitter_s": self.jitter,
                "distribution": self.distribution,
                "burst": None if self.burst is None else self.burst.to_dict(),
                "estimator": self.estimator, "seed": self.seed}


def _burst_text(b: GilbertElliott | None) -> str:
    if b is None:
        return ""
    text = f"{b.p:g},{b.r:g}"
    if (b.loss_bad, b.loss_good) != (1.0, 0.0):
        text += f",{b.loss_bad:g},{b.loss_good:g}"
    return text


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
        c = self.cell
        return {"cell_id": self.cell_id, "topology": self.graph[0], "input": self.input_text,
                "estimator": c.estimator, "seed": c.seed, "drop": c.drop,
                "delay_ms": _ms(c.delay), "jitter_ms": _ms(c.jitter),
                "distribution": c.distribution, "burst": _burst_text(c.burst),
                "reorder": self.reorder}


def _ms(seconds: float) -> float:
    return round(seconds * 1e3, 9)


def cell_id(cell: Cell, context: Mapping[str, Any]) -> str:
    """Stable hash of a cell and the sweep-wide settings that decide its result."""
    name, overrides = parse_estimator_variant(cell.estimator)
    key = {"format": SWEEP_FORMAT, **context, **cell.settings(),
           "estimator": {"preset": name, "overrides": overrides}}
    text = json.dumps(key, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- one cell (runs in a worker process) ---------------------------------------------------------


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


@lru_cache(maxsize=2)
def _input_data(inp: SweepInput, agents: tuple[int, ...], rate_hz: float,
                seed: int) -> tuple[list[Tick], list[Truth]]:
    """Ticks and truths of an input, cached per worker (consecutive cells share them)."""
    if isinstance(inp, SimulatedInput):
        run = simulate_load(load_params(inp.load, len(agents)), agents, duration_s=inp.duration_s,
                            rate_hz=rate_hz, vel_noise_std=inp.noise, seed=seed)
        return run.ticks, run.truths
    return list(read_measurement_ticks(inp.measurements, agents)), read_truth(inp.truth, agents)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"


@dataclass(frozen=True)
class CellOutcome:
    cell_id: str
    row: dict[str, Any]
    summary: dict[str, Any] | None


def run_cell(task: CellTask) -> CellOutcome:
    """Run one cell; never raises for a problem of the cell (its row gets `error` instead)."""
    started = time.perf_counter()
    summary: dict[str, Any] | None = None
    row = task.base_row()
    try:
        summary, results = _run(task)
        row.update(results)
        row["error"] = ""
    except Exception as exc:  # one cell's failure must not stop the sweep
        log.warning("sweep cell %s failed: %s", task.cell_id, _one_line(exc))
        row["error"] = _one_line(exc)
    row["wall_s"] = round(time.perf_counter() - started, 3)
    row["worker"] = os.getpid()
    return CellOutcome(task.cell_id, row, summary)


def _run(task: CellTask) -> tuple[dict[str, Any], dict[str, Any]]:
    cell = task.cell
    name, agents, edges = task.graph
    topo = Topology.build(name, agents, edges)
    config = estimator_config(cell.estimator, task.rate_hz)
    input_seed = cell.seed if isinstance(task.input, SimulatedInput) and task.input.noise else 0
    ticks, truths = _input_data(task.input, topo.agents, task.rate_hz, input_seed)
    plan = FaultPlan(default=cell.faults(task.reorder), seed=cell.seed)
    targets = dict(task.targets)
    trackers = {i: ConvergenceTracker(targets) for i in topo.agents}
    index = {a: pos for pos, a in enumerate(topo.agents)}

    def track(e: Any) -> None:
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
    agents_out = {
        str(i): agent_entry(e, windows[i].last, rms=windows[i].rms(),
                            convergence_s={q: trackers[i].time(q) for q in QUANTITIES})
        for i, e in result.final.items()}
    summary = {
        "config": {"topology": topo.name, "graph": topo.to_dict(), "rate_hz": task.rate_hz,
                   "seed": cell.seed, "faults": plan.to_dict(),
                   "rig": "sim" if isinstance(task.input, SimulatedInput) else "replay",
                   "estimator": cell.estimator, "input": task.input_text,
                   "window_s": task.window_s, "targets": targets},
        "ticks": result.ticks, "agents": agents_out,
        "links": {k: s.to_dict() for k, s in result.links.items()},
        "stops": [{"t": result.duration_s, "process": "sweep", "reason": "end of input"}],
        "sweep": {"cell_id": task.cell_id, "settings": cell.settings()}}
    return summary, results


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


# --- the sweep directory -------------------------------------------------------------------------


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def as_float(text: str | None) -> float:
    """A numeric runs.csv cell as float: empty or malformed -> nan, 'inf' -> inf."""
    try:
        return float(text) if text else math.nan
    except ValueError:
        return math.nan


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_rows(path: Path, rejected: Counter[str] | None = None) -> dict[str, dict[str, str]]:
    """Rows of a runs.csv by cell id (a later row of a cell wins); torn or malformed rows — a
    killed sweep's last line — are skipped and counted in `rejected` by reason."""
    rows: dict[str, dict[str, str]] = {}
    rejected = Counter() if rejected is None else rejected
    try:
        fh = path.open(encoding="utf-8", newline="")
    except FileNotFoundError:
        return rows
    except OSError as exc:
        raise SweepError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        try:
            for row in csv.DictReader(fh):
                if None in row or None in row.values():
                    rejected["wrong number of fields"] += 1
                elif not re.fullmatch(r"[0-9a-f]{16}", row.get("cell_id") or ""):
                    rejected["no cell id"] += 1
                else:
                    rows[row["cell_id"]] = {c: row.get(c, "") for c in COLUMNS}
        except (csv.Error, UnicodeDecodeError) as exc:
            rejected["unreadable"] += 1
            log.warning("%s: stopped reading at a malformed line (%s)", path, exc)
    for reason, n in rejected.items():
        log.warning("%s: skipped %d row(s): %s", path, n, reason)
    return rows


def _csv_text(rows: Iterable[Mapping[str, str]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


class RunStore:
    """runs.csv and runs/<id>.json of a sweep directory; one writer (the sweep's main process)."""

    def __init__(self, out_dir: Path) -> None:
        self.csv_path = out_dir / "runs.csv"
        self.json_dir = out_dir / "runs"
        self.json_dir.mkdir(parents=True, exist_ok=True)
        self.rejected: Counter[str] = Counter()
        self.rows = read_rows(self.csv_path, self.rejected)
        # Rewrite without torn or superseded rows, so that appends start on a fresh line.
        _atomic_write(self.csv_path, _csv_text(self.rows.values()))
        self._fh = self.csv_path.open("a", encoding="utf-8", newline="")
        self._writer = csv.DictWriter(self._fh, COLUMNS, lineterminator="\n")

    def summary_path(self, cell: str) -> Path:
        return self.json_dir / f"{cell}.json"

    def finished(self, cell: str) -> bool:
        row = self.rows.get(cell)
        return row is not None and not row["error"] and self.summary_path(cell).is_file()

    def add(self, outcome: CellOutcome) -> None:
        """The summary first, then the row that marks the cell finished, flushed to disk."""
        if outcome.summary is not None:
            write_summary(self.summary_path(outcome.cell_id), outcome.summary)
        row = {c: _text(outcome.row.get(c)) for c in COLUMNS}
        self._writer.writerow(row)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.rows[outcome.cell_id] = row

    def close(self) -> None:
        self._fh.close()
        _atomic_write(self.csv_path, _csv_text(self.rows.values()))


@dataclass
class SweepResult:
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
    _atomic_write(out_dir / "sweep.json", json.dumps(meta, indent=1) + "\n")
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
                        in_flight[pool.submit(run_cell, task)] = task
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
                        outcome = _failed(task, _one_line(exc))
                    on_done(outcome)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _failed(task: CellTask, reason: str) -> CellOutcome:
    log.warning("sweep cell %s failed: %s", task.cell_id, reason)
    return CellOutcome(task.cell_id, {**task.base_row(), "error": reason}, None)


def load_sweep(sweep_dir: Path) -> tuple[dict[str, Any], list[dict[str, str]]]:
    """sweep.json and the runs.csv rows of its cells (in grid order)."""
    try:
        meta = json.loads((sweep_dir / "sweep.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepError(f"{sweep_dir} is not a sweep directory (no sweep.json)") from None
    except (OSError, ValueError) as exc:
        raise SweepError(f"{sweep_dir / 'sweep.json'}: unreadable ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != SWEEP_FORMAT \
            or not isinstance(meta.get("cells"), list) or not isinstance(meta.get("spec"), dict):
        raise SweepError(f"{sweep_dir / 'sweep.json'}: not a format-{SWEEP_FORMAT} sweep file")
    rows = read_rows(sweep_dir / "runs.csv")
    return meta, [rows[i] for i in meta["cells"] if i in rows]


# --- aggregation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Spread:
    """Median and range over seeds (nan values, i.e. failed runs, left out)."""

    median: float
    low: float
    high: float
    n: int


def spread(values: Iterable[float]) -> Spread:
    vals = sorted(v for v in values if not math.isnan(v))
    if not vals:
        return Spread(math.nan, math.nan, math.nan, 0)
    return Spread(statistics.median(vals), vals[0], vals[-1], len(vals))


def grid_spread(rows: Iterable[Mapping[str, str]], metric: str
                ) -> dict[tuple[float, float], Spread]:
    """(drop, delay_ms) -> spread over seeds of `metric`, for successful rows."""
    groups: dict[tuple[float, float], list[float]] = {}
    for r in rows:
        if not r["error"]:
            groups.setdefault((as_float(r["drop"]), as_float(r["delay_ms"])), []).append(
                as_float(r[metric]))
    return {k: spread(v) for k, v in sorted(groups.items())}


def tolerated(medians: Sequence[tuple[float, float]], target: float) -> float | None:
    """The largest x of ascending (x, median) pairs up to which every median is within
    `target`; None if the first already is not."""
    best = None
    for x, med in medians:
        if not med <= target:  # nan (no successful run) counts as not within
            break
        best = x
    return best


def variants(rows: Sequence[Mapping[str, str]]) -> list[tuple[str, list[Mapping[str, str]]]]:
    """Rows grouped by the settings other than drop, delay and seed: (label, rows) in first-seen
    order; the label names only the settings that vary ('' when there is one group)."""
    varying = [c for c in VARIANT_COLUMNS if len({r[c] for r in rows}) > 1]
    groups: dict[tuple[str, ...], list[Mapping[str, str]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[c] for c in varying), []).append(r)
    return [(", ".join(f"{c} {v or 'off'}" for c, v in zip(varying, key)), members)
            for key, members in groups.items()]


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=-]+", "_", label).strip("_")


# --- plots and README ----------------------------------------------------------------------------


def _fmt(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "—"
    if math.isinf(x):
        return "∞"
    return f"{x:.{digits}g}"


def _plot_lines(ax: Any, data: Mapping[tuple[float, float], Spread], *, against_delay: bool,
                log_y: bool, target: float | None) -> bool:
    """Metric against loss rate with one line per delay (or against delay, one line per loss
    rate): median over seeds with min–max error bars; inf/nan medians are gaps. Returns whether
    anything was drawn."""
    drops = sorted({k[0] for k in data})
    delays = sorted({k[1] for k in data})
    xs, lines = (delays, drops) if against_delay else (drops, delays)
    drawn = False
    for line in lines:
        pts = [(x, data[k]) for x in xs
               if (k := (line, x) if against_delay else (x, line)) in data]
        pts = [(x, s) for x, s in pts if math.isfinite(s.median) and (s.median > 0 or not log_y)]
        if not pts:
            continue
        drawn = True
        med = [s.median for _, s in pts]
        lo = [m - (s.low if math.isfinite(s.low) else m) for m, (_, s) in zip(med, pts)]
        hi = [(s.high if math.isfinite(s.high) else m) - m for m, (_, s) in zip(med, pts)]
        ax.errorbar([x for x, _ in pts], med, yerr=[lo, hi], marker="o", capsize=3,
                    label=f"loss {line:g}" if against_delay else f"delay {line:g} ms")
    if target is not None:
        ax.axhline(target, color="grey", linestyle="--", linewidth=1, label="target")
    ax.set_xlabel("delay (ms)" if against_delay else "loss rate")
    if len(xs) > 1:  # every panel spans the whole grid, whatever its gaps
        pad = 0.05 * (xs[-1] - xs[0])
        ax.set_xlim(xs[0] - pad, xs[-1] + pad)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    if log_y and (drawn or target is not None):
        ax.set_yscale("log")
    if not drawn:
        ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center")
    return drawn


def plot_sweep(rows: Sequence[Mapping[str, str]], targets: Mapping[str, float], window_s: float,
               plot_dir: Path) -> list[tuple[str, str, Path]]:
    """PNGs per variant: for each quantity, the error (RMS over the final window, worst agent)
    vs loss rate and vs delay; and the convergence times. Returns (variant, title, path)."""
    # matplotlib only here: worker processes import this module and never plot.
    from matplotlib.figure import Figure

    plot_dir.mkdir(parents=True, exist_ok=True)
    out: list[tuple[str, str, Path]] = []
    # Fixed margins: constrained layout would double the time of every figure.
    for label, members in variants(rows):
        suffix = f"__{_slug(label)}" if label else ""
        for q in QUANTITIES:
            fig = Figure(figsize=(11, 4.2))
            fig.subplots_adjust(left=0.08, right=0.98, bottom=0.12, top=0.88, wspace=0.06)
            axes = fig.subplots(1, 2, sharey=True)
            data = grid_spread(members, f"rms_{q}")
            for ax, against_delay in zip(axes, (False, True)):
                _plot_lines(ax, data, against_delay=against_delay, log_y=True,
                            target=targets[q])
            axes[0].set_ylabel(f"{LABELS[q]} error ({UNITS[q]})")
            title = (f"{LABELS[q]} error, RMS over the last {window_s:g} s (worst agent; "
                     "gaps: not estimated)")
            fig.suptitle(title + (f"\n{label}" if label else ""))
            path = plot_dir / f"error_{q}{suffix}.png"
            fig.savefig(path, dpi=90)
            out.append((label, title, path))
        fig = Figure(figsize=(11, 9))
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.07, top=0.9, hspace=0.35,
                            wspace=0.2)
        for ax, q in zip(fig.subplots(3, 2).ravel(), QUANTITIES):
            _plot_lines(ax, grid_spread(members, f"conv_{q}_s"), against_delay=False,
                        log_y=False, target=None)
            ax.set_ylabel(f"{LABELS[q]}: convergence (s)")
        title = ("convergence time vs loss rate (running RMS error within target until the "
                 "end, all agents; gaps: not converged)")
        fig.suptitle(title + (f"\n{label}" if label else ""))
        path = plot_dir / f"convergence{suffix}.png"
        fig.savefig(path, dpi=80)
        out.append((label, title, path))
    return out


def _tolerance_tables(members: Sequence[Mapping[str, str]], targets: Mapping[str, float]
                      ) -> list[str]:
    """Tolerated loss rate per delay, and tolerated delay per loss rate, per quantity."""
    drops = sorted({as_float(r["drop"]) for r in members})
    delays = sorted({as_float(r["delay_ms"]) for r in members})
    spreads = {q: grid_spread(members, f"rms_{q}") for q in QUANTITIES}
    missing = spread(())

    def table(what: str, per: str, xs: Sequence[float], columns: Sequence[float],
              key: Callable[[float, float], tuple[float, float]], fmt: str,
              column_fmt: str) -> list[str]:
        lines = [f"Tolerated {what} (the largest {what} whose median error, and that of every "
                 f"smaller one, is within the target), per {per}:", "",
                 "| quantity | target | " + " | ".join(column_fmt.format(c) for c in columns)
                 + " |", "|---|---|" + "---|" * len(columns)]
        for q in QUANTITIES:
            cells = []
            for c in columns:
                best = tolerated([(x, spreads[q].get(key(x, c), missing).median) for x in xs],
                                 targets[q])
                cells.append(f"none (fails at {fmt.format(xs[0])})" if best is None else
                             f"≥ {fmt.format(best)}" if best == xs[-1] and len(xs) > 1 else
                             fmt.format(best))
            lines.append(f"| {LABELS[q]} | {targets[q]:g} {UNITS[q]} | " + " | ".join(cells)
                         + " |")
        return lines

    return [*table("loss rate", "delay", drops, delays, lambda x, c: (x, c), "{:g}",
                   "delay {:g} ms"), "",
            *table("delay", "loss rate", delays, drops, lambda x, c: (c, x), "{:g} ms",
                   "loss {:g}")]


def _median_table(members: Sequence[Mapping[str, str]]) -> list[str]:
    lines = ["| loss | delay ms | runs | realised loss | " +
             " | ".join(f"{LABELS[q]} ({UNITS[q]})" for q in QUANTITIES) + " |",
             "|---|---|---|---|" + "---|" * len(QUANTITIES)]
    spreads = {q: grid_spread(members, f"rms_{q}") for q in QUANTITIES}
    loss = grid_spread(members, "loss")
    for key, s in loss.items():
        meds = " | ".join(_fmt(spreads[q][key].median) for q in QUANTITIES)
        lines.append(f"| {key[0]:g} | {key[1]:g} | {s.n} | {_fmt(s.median, 3)} | {meds} |")
    return lines


def render_sweep(meta: Mapping[str, Any], rows: Sequence[Mapping[str, str]], out_dir: Path,
                 page: str = "README.md", plots: bool = True) -> list[Path]:
    """Plots into out_dir/plots (unless `plots` is False) and the Markdown page `page`
    summarising the sweep; returns the files written."""
    spec = meta["spec"]
    targets = {q: float(spec.get("targets", TARGETS).get(q, TARGETS[q])) for q in QUANTITIES}
    window_s = float(spec.get("window_s", 5.0))
    ok = [r for r in rows if not r["error"]]
    failed = [r for r in rows if r["error"]]
    figures = plot_sweep(ok, targets, window_s, out_dir / "plots") if plots else []
    wall = sum(as_float(r["wall_s"]) for r in rows if math.isfinite(as_float(r["wall_s"])))
    n_cells = len(meta["cells"])
    lines = [
        "# Fault sweep", "",
        f"- topology: {spec.get('topology')} (agents {meta['graph']['agents']}, edges "
        f"{' '.join(f'{a}-{b}' for a, b in meta['graph']['edges'])})",
        f"- input: {meta.get('input_text', '')}; rate {spec.get('rate_hz'):g} Hz",
        f"- grid: {meta.get('grid_text', '')}",
        f"- cells: {n_cells}; with results: {len(ok)}; failed: {len(failed)}; "
        f"not run yet: {n_cells - len(rows)}; worker time {wall:.0f} s",
        "", "Files: `runs.csv` (one row per run), `runs/<cell-id>.json` (each run's summary), "
        "`sweep.json` (the spec).", "",
        "## Targets", "",
        "Errors are the worst agent's RMS over the last "
        f"{window_s:g} s; J and m relative. The targets are the accuracy asked of the "
        "estimator with realistic contact-velocity noise (5 mm/s) on an ideal network: within "
        "them, a network fault costs no more than the sensors already do. Convergence time: "
        "the start of the final stretch over which every agent's error, as a running RMS over "
        "about 0.5 s, stays within target.", "",
        "| quantity | target |", "|---|---|",
        *(f"| {LABELS[q]} | {targets[q]:g} {UNITS[q]} |" for q in QUANTITIES), ""]
    for label, members in variants(ok) or [("", [])]:
        lines += [f"## {label or 'Results'}", ""]
        if not members:
            lines += ["No successful run.", ""]
            continue
        lines += _tolerance_tables(members, targets)
        lines += ["", f"Median over seeds of the RMS error over the last {window_s:g} s "
                  "(worst agent; ∞: not estimated in that window):", ""]
        lines += _median_table(members)
        if figures:
            lines += ["", "Plots (median over seeds, bars from the best to the worst seed):", ""]
        for plot_label, title, path in figures:
            if plot_label == label:
                lines += [f"![{title}]({path.relative_to(out_dir).as_posix()})", ""]
    if failed:
        lines += ["## Failed runs", "", "| cell | seed | loss | delay ms | error |",
                  "|---|---|---|---|---|"]
        lines += [f"| {r['cell_id']} | {r['seed']} | {r['drop']} | {r['delay_ms']} | "
                  f"{r['error'].replace('|', '/')} |" for r in failed]
        lines.append("")
    page_path = out_dir / page
    _atomic_write(page_path, "\n".join(lines) + "\n")
    return [path for _, _, path in figures] + [page_path]
