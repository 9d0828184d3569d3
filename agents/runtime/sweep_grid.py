"""What a fault sweep (`agents sweep`) runs: the grid, its inputs, its cells and their ids.

Grid: loss rate (Bernoulli ``drop``) × constant ``delay``, optionally × ``jitter`` × jitter
``distribution`` × Gilbert–Elliott ``burst`` × estimator variant, × seeds (:class:`SweepSpec`).
Every cell (:class:`Cell`) applies the same :class:`~transport.faults.LinkFaults` to every
directed link (docs/design.md, "Faults"), seeded with the cell's seed, and replays either the simulated
load (:class:`SimulatedInput`; the seed also draws the velocity noise) or a given measurement CSV
and its ground truth (:class:`CsvInput`); :mod:`agents.runtime.sweep_cell` runs it.

A cell's id (:func:`cell_id`) is a hash of everything that determines its result — graph, rate,
fault settings, estimator preset and the fields its variant sets, seed, input (CSV inputs by
content), error window, targets, row format — so that a re-run of a spec can skip every cell
already finished.

Estimator variants are ``PRESET[:FIELD=VALUE...]`` (:func:`parse_estimator_variant`); a
``consensus=...`` field is the command line's ``--consensus`` choice, with the same meaning
(:func:`agents.runtime.estimator_choice.estimator_config`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from itertools import product
from pathlib import Path
from typing import Any

from agents.estimator import PRESETS, EstimatorConfig
from agents.runtime.estimator_choice import CONSENSUS_CHOICES, config_fields, estimator_config
from agents.runtime.scoring import QUANTITIES
from agents.runtime.targets import NOISY_TARGETS
from transport.faults import DISTRIBUTIONS, GilbertElliott, LinkFaults

SWEEP_FORMAT = 1


class SweepError(ValueError):
    """A sweep specification or directory that cannot be used (one line naming the problem)."""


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

    E.g. ``default``, ``thesis``, ``default:consensus_order=1``. Names, value types and the
    consensus choice are checked here; whether a value is in range is the estimator's call
    (EstimatorConfig).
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
    consensus = overrides.get("consensus")
    if consensus is not None and consensus not in CONSENSUS_CHOICES:
        raise SweepError(f"estimator {text!r}: consensus must be "
                         f"{', '.join(CONSENSUS_CHOICES)}, got {consensus!r}")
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


def variant_config(variant: str, rate_hz: float) -> EstimatorConfig:
    """The EstimatorConfig of an estimator variant at `rate_hz`, built as the command line builds
    it (its ``consensus`` field is the ``--consensus`` choice); ValueError if out of range."""
    name, overrides = parse_estimator_variant(variant)
    consensus = overrides.pop("consensus", None)
    return estimator_config(name, rate_hz, consensus, overrides)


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
            text = burst_text(v) if isinstance(v, GilbertElliott) else repr(v)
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
    `targets`: per quantity, the error bound used for convergence times and tolerated values
    (by default the noisy-sensor targets of :mod:`agents.runtime.targets`).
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
    targets: Mapping[str, float] = field(default_factory=lambda: dict(NOISY_TARGETS))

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
                variant_config(variant, self.rate_hz)
            except ValueError as exc:
                raise SweepError(f"estimator {variant!r}: {exc}") from None

    def describe(self) -> str:
        """The grid in one line: 'loss 0, 0.1 × delay 0, 10 ms × seeds 1, 2'."""
        parts = [f"loss {', '.join(f'{p:g}' for p in self.drops)}",
                 f"delay {', '.join(f'{milliseconds(d):g}' for d in self.delays_s)} ms"]
        if self.jitters_s != (0.0,):
            parts.append(f"jitter {', '.join(f'{milliseconds(j):g}' for j in self.jitters_s)} ms "
                         f"({', '.join(self.distributions)})")
        if self.bursts != (None,):
            parts.append("burst " + ", ".join(burst_text(b) or "off" for b in self.bursts))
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

    def config(self, rate_hz: float) -> EstimatorConfig:
        """The estimator configuration this cell runs (variant_config)."""
        return variant_config(self.estimator, rate_hz)

    def settings(self) -> dict[str, Any]:
        return {"drop": self.drop, "delay_s": self.delay, "jitter_s": self.jitter,
                "distribution": self.distribution,
                "burst": None if self.burst is None else self.burst.to_dict(),
                "estimator": self.estimator, "seed": self.seed}


def burst_text(b: GilbertElliott | None) -> str:
    """A burst setting as the command line spells it ('p,r[,1-h,1-k]'; '' for none)."""
    if b is None:
        return ""
    text = f"{b.p:g},{b.r:g}"
    if (b.loss_bad, b.loss_good) != (1.0, 0.0):
        text += f",{b.loss_bad:g},{b.loss_good:g}"
    return text


def milliseconds(seconds: float) -> float:
    """Seconds as milliseconds, rounded off the float noise of the product (rows, grid text)."""
    return round(seconds * 1e3, 9)


def cell_id(cell: Cell, context: Mapping[str, Any]) -> str:
    """Stable hash of a cell and the sweep-wide settings that decide its result; the estimator
    by its preset and every field its variant sets, those a consensus choice implies included."""
    name, overrides = parse_estimator_variant(cell.estimator)
    consensus = overrides.pop("consensus", None)
    key = {"format": SWEEP_FORMAT, **context, **cell.settings(),
           "estimator": {"preset": name, "overrides": config_fields(consensus, overrides)}}
    text = json.dumps(key, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]

