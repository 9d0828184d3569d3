"""Network fault settings: what each directed link does to messages — delay, jitter, loss,
bursts, duplication, reordering — and the partitions and live changes of a run's plan.

Pure data with validation; judging messages is `transport.link_model`'s, parsing user input is
`transport.fault_spec`'s (docs/design.md, "Faults (contract)").
"""

from __future__ import annotations

import logging
import math
from bisect import bisect_right
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Any

log = logging.getLogger(__name__)

DISTRIBUTIONS = ("uniform", "normal", "pareto")
DROP_CAUSES = ("bernoulli", "burst", "cut")

Link = tuple[int, int]


def _fmt_duration(seconds: float) -> str:
    """Human form of a duration in seconds: '300 µs', '5 ms', '2.5 s'."""
    if seconds == 0:
        return "0"
    if math.isinf(seconds):
        return "∞"
    if seconds < 1e-3:
        return f"{seconds * 1e6:g} µs"
    if seconds < 1:
        return f"{seconds * 1e3:g} ms"
    return f"{seconds:g} s"


def _fmt_probability(p: float) -> str:
    return f"{p * 100:g}%"


@dataclass(frozen=True)
class GilbertElliott:
    """Gilbert–Elliott burst-loss chain with netem's parameter names (``loss gemodel``).

    ``p``: good->bad transition probability per message; ``r``: bad->good; ``loss_bad``: netem's
    ``1-h``, loss probability in the bad state; ``loss_good``: netem's ``1-k``, loss in the good
    state.
    """

    p: float
    r: float
    loss_bad: float = 1.0
    loss_good: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"burst {f.name} must be a probability in [0, 1], got {v!r}")

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of messages seen in the bad state, p / (p + r)."""
        return self.p / (self.p + self.r) if self.p + self.r > 0 else 0.0

    @property
    def stationary_loss(self) -> float:
        """Long-run loss probability: pi_bad * (1-h) + pi_good * (1-k)."""
        bad = self.stationary_bad
        return bad * self.loss_bad + (1.0 - bad) * self.loss_good

    def to_dict(self) -> dict[str, float]:
        """JSON form with netem's key names."""
        return {"p": self.p, "r": self.r, "1-h": self.loss_bad, "1-k": self.loss_good}

    def describe(self) -> str:
        text = f"burst p={self.p:g} r={self.r:g}"
        if self.loss_bad != 1.0:
            text += f" 1-h={self.loss_bad:g}"
        if self.loss_good != 0.0:
            text += f" 1-k={self.loss_good:g}"
        return text


@dataclass(frozen=True)
class LinkFaults:
    """Fault settings of one directed link (docs/design.md, "Faults (contract)"); times in seconds."""

    delay: float = 0.0
    jitter: float = 0.0
    distribution: str = "uniform"
    drop: float = 0.0
    burst: GilbertElliott | None = None
    duplicate: float = 0.0
    reorder: bool = False

    def __post_init__(self) -> None:
        # User input is validated (with a located message) by fault_spec; this guards code paths.
        for name in ("delay", "jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite duration >= 0 s, got {v!r}")
        for name in ("drop", "duplicate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"unknown distribution {self.distribution!r}")
        if self.burst is not None and not isinstance(self.burst, GilbertElliott):
            raise ValueError(f"burst must be a GilbertElliott or None, got {self.burst!r}")
        if not isinstance(self.reorder, bool):
            raise ValueError(f"reorder must be a bool, got {self.reorder!r}")

    @property
    def is_ideal(self) -> bool:
        """True when the link delivers every message once, at once (instantaneous, lossless)."""
        return (
            self.delay == 0
            and self.jitter == 0
            and self.drop == 0
            and self.duplicate == 0
            and (self.burst is None or (self.burst.p == 0 and self.burst.loss_good == 0))
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form; durations in seconds (a bare number is seconds in the TOML too)."""
        return {
            "delay": self.delay,
            "jitter": self.jitter,
            "distribution": self.distribution,
            "drop": self.drop,
            "burst": _json_value(self.burst),
            "duplicate": self.duplicate,
            "reorder": self.reorder,
        }

    def describe(self) -> str:
        """One human phrase: 'delay 5 ms ± 2 ms uniform, drop 5%, in order'."""
        if self.is_ideal:
            return "ideal"
        parts = []
        if self.delay or self.jitter:
            text = f"delay {_fmt_duration(self.delay)}"
            if self.jitter:
                text += f" ± {_fmt_duration(self.jitter)} {self.distribution}"
            parts.append(text)
        if self.drop:
            parts.append(f"drop {_fmt_probability(self.drop)}")
        if self.burst is not None:
            parts.append(self.burst.describe())
        if self.duplicate:
            parts.append(f"duplicate {_fmt_probability(self.duplicate)}")
        if self.jitter:
            parts.append("may reorder" if self.reorder else "in order")
        return ", ".join(parts)


IDEAL = LinkFaults()
FAULT_FIELDS = tuple(f.name for f in fields(LinkFaults))


def _fields_of(faults: LinkFaults) -> dict[str, Any]:
    return {name: getattr(faults, name) for name in FAULT_FIELDS}


def _json_value(value: Any) -> Any:
    return value.to_dict() if isinstance(value, GilbertElliott) else value


@dataclass(frozen=True)
class Partition:
    """Links cut in both directions for send times in ``[at, until)`` (seconds)."""

    at: float
    until: float
    cut: frozenset[frozenset[int]]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at) and self.until > self.at):
            raise ValueError(f"partition needs a finite at < until, got [{self.at}, {self.until})")

    def cuts(self, src: int, dst: int, t: float) -> bool:
        return self.at <= t < self.until and frozenset((src, dst)) in self.cut

    def to_dict(self) -> dict[str, Any]:
        return {
            "at": self.at,
            "until": None if math.isinf(self.until) else self.until,
            "cut": sorted(sorted(pair) for pair in self.cut),
        }

    def describe(self) -> str:
        pairs = ", ".join(f"{a}-{b}" for a, b in sorted(map(sorted, self.cut)))
        return f"partition [{_fmt_duration(self.at)}, {_fmt_duration(self.until)}): cut {pairs}"


@dataclass(frozen=True)
class FaultChange:
    """A partial change of fault settings: a ``[[link]]`` override, or a live ``faults set``.

    ``links`` are the directed links it applies to; empty means every link (the default). A change
    of every link sets those values on every link, replacing per-link overrides of the same keys:
    ``agents faults set --drop 0.3`` makes every link drop 30%. ``reset`` first returns the scope
    to its base: for every link, all links become ideal; for some links, their overrides are
    forgotten and they follow the default again. ``values`` are validated ``LinkFaults`` fields.
    """

    links: tuple[Link, ...] = ()
    values: tuple[tuple[str, Any], ...] = ()
    reset: bool = False

    def __post_init__(self) -> None:
        unknown = [k for k, _ in self.values if k not in FAULT_FIELDS]
        if unknown:
            raise ValueError(f"unknown fault field {unknown[0]!r}")
        n = len(self.links)
        if n > 2 or (n == 2 and self.links[0] != self.links[1][::-1]):
            raise ValueError("a change applies to every link, one link, or both directions of one")

    @classmethod
    def of(
        cls, values: Mapping[str, Any], links: Iterable[Link] = (), reset: bool = False
    ) -> FaultChange:
        return cls(tuple(links), tuple(sorted(values.items())), reset)

    @property
    def value_dict(self) -> dict[str, Any]:
        return dict(self.values)

    def to_dict(self) -> dict[str, Any]:
        """The live-change / ``[[link]]`` form: scope keys, then fields, as fault_spec parses it."""
        out: dict[str, Any] = {}
        if len(self.links) == 1:
            out["from"], out["to"] = self.links[0]
        elif self.links:
            out["between"] = list(self.links[0])
        out.update((key, _json_value(value)) for key, value in self.values)
        if self.reset:
            out["reset"] = True
        return out

    def describe(self) -> str:
        scope = ", ".join(f"{a}->{b}" for a, b in self.links) or "every link"
        parts = ["reset"] if self.reset else []
        parts += [_describe_value(k, v) for k, v in self.values]
        return f"{scope}: {', '.join(parts) or 'no change'}"


def _describe_value(key: str, value: Any) -> str:
    if isinstance(value, GilbertElliott):
        return value.describe()
    if key in ("delay", "jitter"):
        return f"{key} {_fmt_duration(value)}"
    if key in ("drop", "duplicate"):
        return f"{key} {_fmt_probability(value)}"
    return f"{key} {value}"


@dataclass(frozen=True)
class LinkSegment:
    """The settings of one link on the time interval ``[start, end)`` where they are constant."""

    start: float
    end: float
    faults: LinkFaults
    cut: bool


@dataclass(frozen=True)
class FaultPlan:
    """Fault settings of every directed link over time, and the seed of their random processes.

    Resolution of link (src, dst) at time t: start from ``default``; apply the ``links`` overrides
    in order; then every change of ``changes`` with ``at <= t``, in time order (ties in the order
    they were added). ``partitions`` cut links independently of these settings.
    """

    default: LinkFaults = IDEAL
    links: tuple[FaultChange, ...] = ()
    partitions: tuple[Partition, ...] = ()
    changes: tuple[tuple[float, FaultChange], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        # link() stops at the first change after t: keep them in time order (stable for ties).
        ordered = tuple(sorted(self.changes, key=lambda c: c[0]))
        if ordered != self.changes:
            object.__setattr__(self, "changes", ordered)
        for ch in self.links:
            if not ch.links or ch.reset:
                raise ValueError("a static link override needs links and cannot reset")

    # -- queries -------------------------------------------------------------------------------

    def link(self, src: int, dst: int, t: float | None = None) -> LinkFaults:
        """Settings of directed link src->dst at time t (s); ``None``: after every change."""
        base = _fields_of(self.default)
        own: dict[str, Any] = {}
        for ch in self.links:
            if (src, dst) in ch.links:
                own.update(ch.values)
        for at, ch in self.changes:
            if t is not None and at > t:
                break
            if not ch.links:
                if ch.reset:
                    base = _fields_of(IDEAL)
                    own.clear()
                base.update(ch.values)
                for key, _ in ch.values:
                    own.pop(key, None)
            elif (src, dst) in ch.links:
                if ch.reset:
                    own.clear()
                own.update(ch.values)
        return LinkFaults(**{**base, **own})

    def is_cut(self, src: int, dst: int, t: float) -> bool:
        """True when a partition cuts src->dst at send time t (s), i.e. at <= t < until."""
        return any(p.cuts(src, dst, t) for p in self.partitions)

    @cached_property
    def _boundaries(self) -> dict[Link | None, list[float]]:
        # Times at which some link's settings may change; key None: times affecting every link.
        out: dict[Link | None, set[float]] = {None: set()}
        for at, ch in self.changes:
            for key in ch.links or (None,):
                out.setdefault(key, set()).add(at)
        for p in self.partitions:
            for pair in p.cut:
                a, b = sorted(pair)
                for key in ((a, b), (b, a)):
                    out.setdefault(key, set()).update((p.at, p.until))
        return {k: sorted(v) for k, v in out.items()}

    def segment(self, src: int, dst: int, t: float) -> LinkSegment:
        """The interval around t (s) on which src->dst's settings and cut state are constant."""
        times = sorted({*self._boundaries[None], *self._boundaries.get((src, dst), ())})
        i = bisect_right(times, t)
        start = times[i - 1] if i > 0 else -math.inf
        end = times[i] if i < len(times) else math.inf
        return LinkSegment(start, end, self.link(src, dst, t), self.is_cut(src, dst, t))

    @property
    def is_ideal(self) -> bool:
        """True when no link is ever faulty (no override, change or partition is faulty)."""
        # Each field's ideality is independent, so partial values that are ideal on their own
        # combine into ideal settings whatever the order.
        every = (*self.links, *(ch for _, ch in self.changes))
        return (
            self.default.is_ideal
            and not self.partitions
            and all(replace(IDEAL, **ch.value_dict).is_ideal for ch in every)
        )

    # -- updates -------------------------------------------------------------------------------

    def with_update(self, spec: FaultChange, at: float) -> FaultPlan:
        """A copy with ``spec`` applied from time ``at`` (s) on, recorded in ``changes``.

        User input becomes a :class:`FaultChange` in ``fault_spec.parse_fault_change`` (which
        raises ``FaultSpecError`` for bad input). Messages sent before ``at`` keep their fate.
        """
        if not math.isfinite(at):
            raise ValueError(f"change time must be finite, got {at!r}")
        log.info("fault change at %.6f s: %s", at, spec.describe())
        return replace(self, changes=(*self.changes, (float(at), spec)))

    # -- presentation --------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON form in the TOML file's shape; ``fault_spec.plan_from_dict`` reads it back."""
        out: dict[str, Any] = {"seed": self.seed, "default": self.default.to_dict()}
        if self.links:
            out["link"] = [ch.to_dict() for ch in self.links]
        if self.partitions:
            out["partition"] = [p.to_dict() for p in self.partitions]
        if self.changes:
            out["change"] = [{"at": at, **ch.to_dict()} for at, ch in self.changes]
        return out

    def describe(self, links: Iterable[Link] | None = None) -> str:
        """One human line per directed link (``links``, or the default plus every override),
        then one per partition and scheduled change."""
        if links is None:
            named = sorted({lk for ch in self.links for lk in ch.links})
            lines = [f"default: {self.default.describe()}"]
        else:
            named = sorted(set(links))
            lines = []
        lines += [f"{a}->{b}: {self.link(a, b, -math.inf).describe()}" for a, b in named]
        lines += [p.describe() for p in self.partitions]
        lines += [f"at {_fmt_duration(at)}: {ch.describe()}" for at, ch in self.changes]
        return "\n".join(lines)
