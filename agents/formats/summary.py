"""The run summary of docs/design.md (`--summary FILE`): configuration, final estimates, errors against
truth at the last tick, per-agent health, link statistics and why the run stopped."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from agents.estimator.messages import Estimate
from agents.runtime.replay import ReplayResult

SUMMARY_VERSION = 1


def estimate_dict(e: Estimate) -> dict[str, Any]:
    def vec(v: tuple[float, float] | None) -> list[float] | None:
        return None if v is None else [v[0], v[1]]

    out: dict[str, Any] = {
        "omega": e.omega, "z": vec(e.z), "z_c": vec(e.z_c), "J": e.J, "m": e.m,
        "v_c": vec(e.v_c), "f_mean": vec(e.f_mean), "eta": e.eta, "phase": e.phase,
        "d": {str(j): d for j, d in e.d.items()}}
    # Friction estimates (docs/friction.md), present once identifiable, as on the wire.
    for name, value in (("viscous", e.viscous), ("coulomb", e.coulomb),
                        ("rot_viscous", e.rot_viscous), ("rot_coulomb", e.rot_coulomb)):
        if value is not None:
            out[name] = value
    return out


def clean(x: Any) -> Any:
    """JSON-safe: inf and NaN become null, recursively."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    return x


def agent_entry(e: Estimate, error: Mapping[str, float | None] | None, **health: Any) -> dict:
    entry: dict[str, Any] = {"estimate": estimate_dict(e), "error": dict(error) if error else None}
    entry.update({"late_ticks": 0, "latency_ms": None, "age_ms": None, "cpu_s": None, "restarts": 0,
                  "rejected": 0})
    entry.update(health)
    return entry


def offline_summary(result: ReplayResult, config: Mapping[str, Any], process: str,
                    extra: Callable[[int], Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The summary of an offline run (replay, a sweep cell): one entry per agent with its errors
    at the last tick (and ``extra(agent)``), the links' statistics, and a stop at the end of
    the input by ``process``."""
    windows = result.windows or {}
    agents = {str(i): agent_entry(e, windows[i].last if i in windows else None,
                                  **(extra(i) if extra is not None else {}))
              for i, e in result.final.items()}
    return {"config": dict(config), "ticks": result.ticks, "agents": agents,
            "links": {name: stats.to_dict() for name, stats in result.links.items()},
            "stops": [{"t": result.duration_s, "process": process, "reason": "end of input"}]}


OVERLOAD_LATE_FRACTION = 0.05
"""A process with more than this share of its ticks late did not keep up."""


def overload(summary: Mapping[str, Any]) -> list[str]:
    """Why a live run's summary says the host did not keep up, one phrase per process (empty:
    it kept up): more than OVERLOAD_LATE_FRACTION of its ticks late (an agent: later than a
    batch period after the measurement was published; the rig: later than half of its wake-up
    period, a tick or, simulated, a batch); or the rig had to send larger batches than the run
    asked for (hardware.batch_growth: a fifth of a second of an agent's or its own ticks late)."""
    found = []
    for agent, entry in sorted((summary.get("agents") or {}).items()):
        ticks, late = entry.get("ticks") or 0, entry.get("late_ticks") or 0
        if ticks and late / ticks > OVERLOAD_LATE_FRACTION:
            worst = (entry.get("latency_ms") or {}).get("max")
            found.append(f"agent {agent}: {100 * late / ticks:.0f} % of ticks late"
                         + (f", worst {worst:.0f} ms" if worst is not None else ""))
    rig = summary.get("rig") or {}
    ticks, late = rig.get("ticks") or 0, rig.get("late_ticks") or 0
    if ticks and late / ticks > OVERLOAD_LATE_FRACTION:
        found.append(f"rig: {100 * late / ticks:.0f} % of ticks late")
    grown = [c for c in rig.get("batch_changes") or [] if isinstance(c, Mapping)]
    if grown:
        found.append(f"batches grew to {grown[-1].get('batch')} ticks ({grown[0].get('why')})")
    return found


def write_summary(path: Path, summary: Mapping[str, Any]) -> None:
    """Write atomically (temp file + rename), so a reader never sees half a summary."""
    data = json.dumps(clean(dict(summary, summary_version=SUMMARY_VERSION)), indent=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(data + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
