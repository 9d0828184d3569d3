"""A recording read for a report: its messages by kind and agent, thinned series, link
statistics over time, phase timelines (see agents.apps.report)."""

from __future__ import annotations

import itertools
import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.formats.recording import CONFIG_METADATA, SUMMARY_METADATA, read_metadata, read_recording
from agents.formats.run_state import truth_from_wire
from agents.formats.wire import estimate_from_wire
from agents.runtime.scoring import estimate_errors
from hardware.sim.load import Truth
from transport import codec

log = logging.getLogger(__name__)

MAX_POINTS = 2000
MCAP_MAGIC = b"\x89MCAP0\r\n"
PHASES = ("kinematic", "centroid", "dynamic", "complete")
VECTORS = frozenset({"z", "z_c", "v_c"})

_TOPIC = re.compile(r"^(?P<ns>.+)/(?:(?P<rig>rig/(?:truth|status))|rig/meas/(?P<meas>\d+)|"
                    r"agent/(?P<est>\d+)/estimate|agent/(?P<desired>\d+)/desired)$")


class ReportError(ValueError):
    """A source that cannot be reported on (one line naming the problem)."""


# --- reading a recording -------------------------------------------------------------------------


@dataclass
class RecordedRun:
    """The messages of a recording the report uses, per kind, in recording order; the truth
    decoded, by tick."""

    config: dict[str, Any]
    summary: dict[str, Any] | None
    truth: dict[int, Truth] = field(default_factory=dict)  # by tick k
    estimates: dict[int, list[dict[str, Any]]] = field(default_factory=dict)  # by agent
    meas: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    status: list[dict[str, Any]] = field(default_factory=list)
    desired: dict[int, list[dict[str, Any]]] = field(default_factory=dict)  # closed loop, by agent
    rejects: codec.RejectCounter = field(
        default_factory=lambda: codec.RejectCounter("recorded message"))

    @property
    def agents(self) -> list[int]:
        """The graph's agents from the configuration, else every agent heard from."""
        graph = self.config.get("graph")
        if isinstance(graph, dict) and isinstance(graph.get("agents"), list) \
                and all(isinstance(a, int) for a in graph["agents"]):
            return sorted(graph["agents"])
        return sorted(set(self.estimates) | set(self.meas))


def _metadata_value(text: str) -> Any:
    """Recorder metadata values are strings; non-strings were stored as JSON text."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def read_run(path: Path) -> RecordedRun:
    """The truth, estimate, measurement and status messages and the metadata of a recording."""
    meta = read_metadata(path)
    config = {k: _metadata_value(v) for k, v in meta.get(CONFIG_METADATA, {}).items()}
    summary = {k: _metadata_value(v) for k, v in meta[SUMMARY_METADATA].items()} \
        if SUMMARY_METADATA in meta else None
    run = RecordedRun(config, summary)
    for topic, _log_ns, msg in read_recording(path):
        m = _TOPIC.match(topic)
        if m is None:
            continue
        kind = "estimate" if m["est"] else "meas" if m["meas"] else "desired" if m["desired"] \
            else m["rig"].removeprefix("rig/")
        try:
            codec.validate(kind, msg)
        except codec.MessageError as exc:
            run.rejects.add(f"{kind}: {exc.reason}", topic)
            continue
        if kind == "estimate":
            run.estimates.setdefault(int(m["est"]), []).append(msg)
        elif kind == "meas":
            run.meas.setdefault(int(m["meas"]), []).append(msg)
        elif kind == "desired":
            run.desired.setdefault(int(m["desired"]), []).append(msg)
        elif kind == "truth":
            if msg["k"] not in run.truth:
                run.truth[msg["k"]] = truth_from_wire(msg)
        else:
            run.status.append(msg)
    return run


def thin(items: Sequence[Any], max_points: int = MAX_POINTS) -> list[Any]:
    """At most `max_points` items, evenly spaced, the first and the last always kept."""
    n = len(items)
    if n <= max_points:
        return list(items)
    return [items[round(i * (n - 1) / (max_points - 1))] for i in range(max_points)]


def _errors(run: RecordedRun, agent: int, index: int, msg: Mapping[str, Any]
            ) -> dict[str, float | None] | None:
    truth = run.truth.get(msg["k"])
    if truth is None or index >= len(truth.z):
        return None
    return estimate_errors(estimate_from_wire(agent, msg), truth, index)



def phase_segments(msgs: Sequence[Mapping[str, Any]]) -> list[tuple[str, float, float]]:
    """(phase, start, end) of the runs of equal phase in one agent's estimates (times in s)."""
    out: list[tuple[str, float, float]] = []
    for m in msgs:
        if out and out[-1][0] == m["phase"]:
            out[-1] = (m["phase"], out[-1][1], m["t"])
        else:
            if out:
                out[-1] = (out[-1][0], out[-1][1], m["t"])
            out.append((m["phase"], m["t"], m["t"]))
    return out


def link_series(run: RecordedRun) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """Per directed link, its counters over time: the receiving agent's health reports
    (every ~0.2 s in the estimate stream, cumulative since the run began), in time order."""
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {}
    for msgs in run.estimates.values():
        for m in msgs:
            health = m.get("health")
            links = health.get("links") if isinstance(health, dict) else None
            if not isinstance(links, dict):
                continue
            for name, stats in links.items():
                if isinstance(stats, dict):
                    out.setdefault(str(name), []).append((float(m["t"]), stats))
    for series in out.values():
        series.sort(key=lambda item: item[0])
    return dict(sorted(out.items()))


def windowed_loss(series: Sequence[tuple[float, Mapping[str, Any]]]
                  ) -> tuple[list[float], list[float]]:
    """(t, loss rate) between consecutive reports: Δdropped / Δsent, NaN where nothing was
    sent; the cumulative counters of a restarted agent (sent going down) restart the
    difference."""
    ts, rates = [], []
    for (_, a), (t, b) in itertools.pairwise(series):
        sent = _num(b.get("sent")) - _num(a.get("sent"))
        dropped = _num(b.get("dropped")) - _num(a.get("dropped"))
        ts.append(t)
        rates.append(dropped / sent if sent > 0 and dropped >= 0 else math.nan)
    return ts, rates


def _num(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan
