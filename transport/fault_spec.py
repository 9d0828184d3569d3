"""Parsing and validation of fault specifications (docs/design.md, "Faults (contract)").

Three sources, one vocabulary:

* the TOML file of ``--faults FILE``: ``[default]``, ``[[link]]`` (``from``/``to`` or ``between``),
  ``[[partition]]`` (``at``, ``until``, ``cut``), and our extension ``[[change]]`` (a change
  scheduled at ``at``, same keys as a live change), plus an optional top-level ``seed``;
* the CLI flags (``--delay 10ms --jitter 2ms --distribution normal --drop 0.1 --burst 0.01,0.3
  --duplicate 0.01 --reorder``), as keyword arguments of :func:`faults_from_cli`;
* the live change of ``agents faults set [--link 1-2] --drop 0.3``: a plain dict that travels in a
  message (:func:`fault_change_from_cli` builds it, :func:`parse_fault_change` reads it).

Durations: ``"5ms"``, ``"2.5s"``, ``"300us"`` (or ``µs``), ``"1m"`` (minute), also ``ns`` and
``h``; a bare number is seconds. Probabilities: a number in [0, 1] or a percentage ``"5%"``.
Every user error raises :class:`FaultSpecError` with one line naming the problem and where it is
(file, table and index); the CLI prints it without a traceback.
"""

from __future__ import annotations

import logging
import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

from transport.faults import (
    DISTRIBUTIONS,
    FAULT_FIELDS,
    IDEAL,
    FaultChange,
    FaultPlan,
    GilbertElliott,
    Link,
    LinkFaults,
    Partition,
)

log = logging.getLogger(__name__)


class FaultSpecError(ValueError):
    """A fault specification is invalid; the message is one line naming the problem and where."""


_UNITS = {
    "ns": 1e-9,
    "us": 1e-6,
    "µs": 1e-6,
    "μs": 1e-6,
    "ms": 1e-3,
    "s": 1.0,
    "m": 60.0,
    "min": 60.0,
    "h": 3600.0,
}
_DURATION = re.compile(r"\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(\S*)\s*")
_SCOPE_KEYS = ("from", "to", "between")


def _topology(
    agents: Iterable[int] | None, edges: Iterable[Iterable[int]] | None
) -> tuple[set[int] | None, set[frozenset[int]] | None]:
    """Agents and undirected edges as sets, whatever iterables the caller holds (e.g. a
    ``Topology``'s tuples of pairs)."""
    return (
        None if agents is None else set(agents),
        None if edges is None else {frozenset(e) for e in edges},
    )


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def parse_duration(value: object, what: str = "duration") -> float:
    """Seconds from ``"5ms"``, ``"2.5s"``, ``"300us"``, ``"1m"`` or a bare number of seconds.

    Rejects negative, NaN and infinite values and unknown units.
    """
    if _is_number(value):
        seconds = float(value)  # type: ignore[arg-type]
        text = repr(value)
    elif isinstance(value, str):
        match = _DURATION.fullmatch(value)
        if match is None:
            raise FaultSpecError(
                f"{what}: malformed duration {value!r} (expected e.g. '5ms', '2.5s', '300us')"
            )
        number, unit = match.groups()
        if unit not in ("", *_UNITS):
            raise FaultSpecError(
                f"{what}: unknown unit {unit!r} in {value!r} (use ns, us, ms, s, m or h)"
            )
        seconds = float(number) * _UNITS.get(unit, 1.0)
        text = repr(value)
    else:
        raise FaultSpecError(f"{what}: expected a duration such as '5ms', got {value!r}")
    if math.isnan(seconds):
        raise FaultSpecError(f"{what}: duration is not a number ({text})")
    if seconds < 0:
        raise FaultSpecError(f"{what}: negative duration {text}")
    if math.isinf(seconds):
        raise FaultSpecError(f"{what}: infinite duration {text}")
    return seconds


def parse_probability(value: object, what: str = "probability") -> float:
    """A probability in [0, 1] from a number, a numeric string or a percentage ``"5%"``."""
    p: float | None = None
    if _is_number(value):
        p = float(value)  # type: ignore[arg-type]
    elif isinstance(value, str):
        text = value.strip()
        scale = 1.0
        if text.endswith("%"):
            text, scale = text[:-1], 0.01
        try:
            p = float(text) * scale
        except ValueError:
            p = None
    if p is None or math.isnan(p):
        raise FaultSpecError(f"{what}: expected a probability in [0, 1], got {value!r}")
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"{what}: probability {value!r} is outside [0, 1]")
    return p


def parse_burst(value: object, what: str = "burst") -> GilbertElliott | None:
    """Gilbert–Elliott parameters with netem's names and defaults.

    Accepts a table ``{p, r, "1-h", "1-k"}``, a list or a CLI string ``"p,r[,1-h[,1-k]]"``;
    ``false``/``"off"``/``None`` turn bursts off. As netem, ``r`` defaults to ``1 - p``, ``1-h``
    (loss in the bad state) to 1 and ``1-k`` (loss in the good state) to 0.
    """
    if value is None or value is False or (isinstance(value, str) and value.strip() == "off"):
        return None
    if isinstance(value, str):
        value = [part for part in value.split(",") if part.strip()]
    names = ("p", "r", "1-h", "1-k")
    if isinstance(value, Mapping):
        for key in value:
            if key in ("h", "k"):
                raise FaultSpecError(
                    f"{what}: use netem's '1-{key}' (loss probability in the "
                    f"{'bad' if key == 'h' else 'good'} state) instead of {key!r}"
                )
            if key not in names:
                raise FaultSpecError(
                    f"{what}: unknown key {key!r} (expected p, r, '1-h' or '1-k')"
                )
        if "p" not in value:
            raise FaultSpecError(f"{what}: missing 'p' (good->bad transition probability)")
        given = {k: value[k] for k in names if k in value}
    elif isinstance(value, Sequence) and 1 <= len(value) <= 4:
        given = dict(zip(names, value, strict=False))
    else:
        raise FaultSpecError(
            f"{what}: expected {{p = .., r = ..}} or 'p,r[,1-h[,1-k]]', got {value!r}"
        )
    probs = {k: parse_probability(v, f"{what} {k}") for k, v in given.items()}
    return GilbertElliott(
        p=probs["p"],
        r=probs.get("r", 1.0 - probs["p"]),
        loss_bad=probs.get("1-h", 1.0),
        loss_good=probs.get("1-k", 0.0),
    )


def _parse_field(key: str, value: object, what: str) -> Any:
    if key in ("delay", "jitter"):
        return parse_duration(value, what)
    if key in ("drop", "duplicate"):
        return parse_probability(value, what)
    if key == "burst":
        return parse_burst(value, what)
    if key == "distribution":
        if value not in DISTRIBUTIONS:
            raise FaultSpecError(
                f"{what}: unknown distribution {value!r} (expected uniform, normal or pareto)"
            )
        return value
    if key == "reorder" and isinstance(value, bool):
        return value
    raise FaultSpecError(f"{what}: expected true or false, got {value!r}")


def parse_fault_values(
    table: Mapping[str, Any], where: str, extra: Sequence[str] = ()
) -> dict[str, Any]:
    """Validated ``LinkFaults`` fields of a table; ``extra`` keys are skipped, others rejected."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in extra:
            continue
        if key not in FAULT_FIELDS:
            expected = ", ".join((*FAULT_FIELDS, *extra))
            raise FaultSpecError(f"{where}: unknown key {key!r} (expected one of: {expected})")
        out[key] = _parse_field(key, value, f"{where}: {key}")
    return out


def _agent(value: object, where: str, agents: set[int] | None) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise FaultSpecError(f"{where}: agent ids are positive integers, got {value!r}")
    if agents is not None and value not in agents:
        known = ", ".join(map(str, sorted(agents)))
        raise FaultSpecError(f"{where}: agent {value} is not in the topology (agents {known})")
    return value


def _pair(
    value: object, where: str, agents: set[int] | None, edges: set[frozenset[int]] | None
) -> Link:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise FaultSpecError(f"{where}: expected a pair of agent ids [a, b], got {value!r}")
    a, b = (_agent(v, where, agents) for v in value)
    if a == b:
        raise FaultSpecError(f"{where}: {a}-{b} links an agent to itself")
    if edges is not None and frozenset((a, b)) not in edges:
        raise FaultSpecError(f"{where}: {a}-{b} is not an edge of the topology")
    return a, b


def _parse_scope(
    table: Mapping[str, Any],
    where: str,
    agents: set[int] | None,
    edges: set[frozenset[int]] | None,
    required: bool,
) -> tuple[Link, ...]:
    has_dir = "from" in table or "to" in table
    if has_dir and "between" in table:
        raise FaultSpecError(f"{where}: use either 'from'/'to' or 'between', not both")
    if has_dir:
        if "from" not in table or "to" not in table:
            raise FaultSpecError(f"{where}: needs both 'from' and 'to'")
        return (_pair([table["from"], table["to"]], where, agents, edges),)
    if "between" in table:
        a, b = _pair(table["between"], where, agents, edges)
        return ((a, b), (b, a))
    if required:
        raise FaultSpecError(f"{where}: needs 'from' and 'to', or 'between'")
    return ()


def _parse_change(
    table: object,
    where: str,
    agents: set[int] | None,
    edges: set[frozenset[int]] | None,
    extra: Sequence[str] = (),
) -> FaultChange:
    if not isinstance(table, Mapping):
        raise FaultSpecError(f"{where}: expected a table, got {table!r}")
    links = _parse_scope(table, where, agents, edges, required=False)
    reset = table.get("reset", False)
    if not isinstance(reset, bool):
        raise FaultSpecError(f"{where}: reset: expected true or false, got {reset!r}")
    values = parse_fault_values(table, where, extra=(*_SCOPE_KEYS, "reset", *extra))
    if not values and not reset:
        raise FaultSpecError(f"{where}: sets no fault field")
    return FaultChange.of(values, links, reset)


def parse_fault_change(
    data: Mapping[str, Any],
    *,
    agents: Iterable[int] | None = None,
    edges: Iterable[Iterable[int]] | None = None,
    source: str = "fault change",
) -> FaultChange:
    """A live change from its dict form (``FaultChange.to_dict()``, or a ``faults set`` message).

    Keys: optional scope (``from``/``to`` or ``between``; none = every link), ``reset``, fault
    fields; an envelope's ``v`` (must be 1), ``k`` and ``t`` are ignored.
    """
    if isinstance(data, Mapping) and data.get("v", 1) != 1:
        raise FaultSpecError(f"{source}: unsupported version v={data.get('v')!r}")
    known, pairs = _topology(agents, edges)
    return _parse_change(data, source, known, pairs, extra=("v", "k", "t"))


def _list_of_tables(data: Mapping[str, Any], key: str, source: str) -> list[Mapping[str, Any]]:
    items = data.get(key, [])
    if not isinstance(items, list) or not all(isinstance(t, Mapping) for t in items):
        raise FaultSpecError(f"{source}: '{key}' must be an array of tables ([[{key}]])")
    return items


def _parse_partition(
    table: Mapping[str, Any],
    where: str,
    agents: set[int] | None,
    edges: set[frozenset[int]] | None,
) -> Partition:
    for key in table:
        if key not in ("at", "until", "cut"):
            raise FaultSpecError(f"{where}: unknown key {key!r} (expected at, until, cut)")
    at = parse_duration(table.get("at", 0.0), f"{where}: at")
    until = math.inf
    if table.get("until") is not None:
        until = parse_duration(table["until"], f"{where}: until")
    if until <= at:
        raise FaultSpecError(f"{where}: until ({until:g} s) must be after at ({at:g} s)")
    cut = table.get("cut")
    if not isinstance(cut, list) or not cut:
        raise FaultSpecError(f"{where}: cut must be a non-empty list of links [[a, b], ...]")
    pairs = frozenset(frozenset(_pair(p, f"{where}: cut", agents, edges)) for p in cut)
    return Partition(at=at, until=until, cut=pairs)


def plan_from_dict(
    data: Mapping[str, Any],
    *,
    source: str = "faults",
    seed: int | None = None,
    agents: Iterable[int] | None = None,
    edges: Iterable[Iterable[int]] | None = None,
) -> FaultPlan:
    """A :class:`FaultPlan` from the TOML file's structure (or ``FaultPlan.to_dict()``).

    ``seed`` (the CLI's ``--seed``) overrides the file's; with ``agents``/``edges`` every agent
    and link named must exist in the topology. ``source`` prefixes error messages.
    """
    agents, edges = _topology(agents, edges)
    if not isinstance(data, Mapping):
        raise FaultSpecError(f"{source}: expected a table at top level")
    for key in data:
        if key not in ("seed", "default", "link", "partition", "change"):
            raise FaultSpecError(
                f"{source}: unknown key {key!r} at top level "
                "(expected [default], [[link]], [[partition]], [[change]], seed)"
            )
    file_seed = data.get("seed", 0)
    if not isinstance(file_seed, int) or isinstance(file_seed, bool):
        raise FaultSpecError(f"{source}: seed must be an integer, got {file_seed!r}")

    default_table = data.get("default", {})
    if not isinstance(default_table, Mapping):
        raise FaultSpecError(f"{source}: [default] must be a table")
    default = replace(IDEAL, **parse_fault_values(default_table, f"{source}: [default]"))

    links = []
    for i, table in enumerate(_list_of_tables(data, "link", source), start=1):
        where = f"{source}: [[link]] #{i}"
        scope = _parse_scope(table, where, agents, edges, required=True)
        values = parse_fault_values(table, where, extra=_SCOPE_KEYS)
        if not values:
            raise FaultSpecError(f"{where}: sets no fault field")
        links.append(FaultChange.of(values, scope))

    partitions = tuple(
        _parse_partition(table, f"{source}: [[partition]] #{i}", agents, edges)
        for i, table in enumerate(_list_of_tables(data, "partition", source), start=1)
    )

    changes = []
    for i, table in enumerate(_list_of_tables(data, "change", source), start=1):
        where = f"{source}: [[change]] #{i}"
        if "at" not in table:
            raise FaultSpecError(f"{where}: needs 'at' (when the change applies)")
        at = parse_duration(table["at"], f"{where}: at")
        changes.append((at, _parse_change(table, where, agents, edges, extra=("at",))))

    return FaultPlan(
        default=default,
        links=tuple(links),
        partitions=partitions,
        changes=tuple(changes),
        seed=file_seed if seed is None else seed,
    )


def load_fault_plan(
    path: str | Path,
    *,
    seed: int | None = None,
    agents: Iterable[int] | None = None,
    edges: Iterable[Iterable[int]] | None = None,
) -> FaultPlan:
    """Read and validate a ``--faults`` TOML file; every problem raises :class:`FaultSpecError`."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FaultSpecError(f"cannot read faults file {path}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise FaultSpecError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        message = " ".join(str(exc).split())
        raise FaultSpecError(f"{path}: invalid TOML: {message}") from None
    plan = plan_from_dict(data, source=str(path), seed=seed, agents=agents, edges=edges)
    log.info("faults from %s:\n%s", path, plan.describe())
    return plan


def _cli_values(flags: Mapping[str, object]) -> dict[str, Any]:
    """Validated fields from CLI flag values (strings as typed, or numbers); None = not given."""
    return {
        key: _parse_field(key, value, f"--{key}")
        for key, value in flags.items()
        if value is not None
    }


def faults_from_cli(
    *,
    delay: str | float | None = None,
    jitter: str | float | None = None,
    distribution: str | None = None,
    drop: str | float | None = None,
    burst: str | None = None,
    duplicate: str | float | None = None,
    reorder: bool = False,
) -> LinkFaults:
    """The default ``LinkFaults`` of every link from the CLI flags (``--delay 10ms`` ...)."""
    flags = dict(
        delay=delay, jitter=jitter, distribution=distribution, drop=drop, burst=burst,
        duplicate=duplicate, reorder=reorder,
    )
    return replace(IDEAL, **_cli_values(flags))


def parse_link_name(text: str, what: str = "--link") -> tuple[Link, ...]:
    """``"1-2"``: both directions of edge 1-2; ``"1->2"``: the directed link 1->2 only."""
    match = re.fullmatch(r"\s*(\d+)\s*(->|-)\s*(\d+)\s*", text)
    if match is None:
        raise FaultSpecError(f"{what}: expected 'a-b' (both directions) or 'a->b', got {text!r}")
    a, arrow, b = int(match[1]), match[2], int(match[3])
    if a == b:
        raise FaultSpecError(f"{what}: {text!r} links an agent to itself")
    return ((a, b),) if arrow == "->" else ((a, b), (b, a))


def fault_change_from_cli(
    *,
    link: str | None = None,
    reset: bool = False,
    delay: str | float | None = None,
    jitter: str | float | None = None,
    distribution: str | None = None,
    drop: str | float | None = None,
    burst: str | None = None,
    duplicate: str | float | None = None,
    reorder: bool | None = None,
    agents: Iterable[int] | None = None,
    edges: Iterable[Iterable[int]] | None = None,
) -> dict[str, Any]:
    """The message of ``agents faults set [--link 1-2] --drop 0.3 ...``: a JSON/msgpack-able dict
    (durations in seconds) that :func:`parse_fault_change` reads back. Only given flags change."""
    flags = dict(
        delay=delay, jitter=jitter, distribution=distribution, drop=drop, burst=burst,
        duplicate=duplicate, reorder=reorder,
    )
    values = _cli_values(flags)
    links: tuple[Link, ...] = ()
    if link is not None:
        links = parse_link_name(link)
        _pair(links[0], "--link", *_topology(agents, edges))
    if not values and not reset:
        raise FaultSpecError("faults set: give at least one fault flag (or --reset)")
    return FaultChange.of(values, links, reset).to_dict()
