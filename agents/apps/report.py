"""Reports (`agents report SOURCE --out DIR`): PNG plots and a Markdown page `report.md`.

SOURCE is one of

- a recording (``run.mcap``, layout in :mod:`agents.formats.recording`): per quantity (ω, ẑ_i, ẑ_C, J, m,
  v_C) every agent's estimate against the truth over time, the errors over time (log scale), the
  consensus signals (f̃, η̃), each agent's phase timeline, the measurements, the rig status, the
  network as the agents saw it (latency, stale neighbour messages), each directed link's loss,
  delay and stale counts over time (from the agents' health reports), and the final link
  statistics when the recording holds the run summary; a table of final estimates and errors;
- a run summary (``summary.json``, docs/design.md "Run summary"): the final estimates and errors per
  agent (table and bar chart) and the link statistics;
- a sweep directory (``sweep.json`` + ``runs.csv``): the sweep's plots and page again
  (:func:`agents.apps.sweep_page.render_sweep`), the page named ``report.md``.

Errors are those of :mod:`agents.runtime.scoring`: absolute for ω, ẑ_i, ẑ_C, v_C, relative for J and m,
each estimate against the truth of the same tick, drawn against the noisy-sensor targets of
:mod:`agents.runtime.targets`. Time series are thinned to at most :data:`MAX_POINTS` evenly spaced
samples per line (the last one kept) so plotting a long run stays fast; phase timelines use every
sample. Recorded messages are validated with the codec's schemas; one that does not fit is left
out and counted per reason (listed in the report). Truth and estimates are decoded as a live run
decodes them (:func:`agents.formats.run_state.truth_from_wire`,
:func:`agents.formats.wire.estimate_from_wire`).
"""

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

from matplotlib.figure import Figure
from matplotlib.patches import Patch

from agents.apps.console import UNITS
from agents.apps.sweep_page import render_sweep
from agents.formats.recording import CONFIG_METADATA, SUMMARY_METADATA, read_metadata, read_recording
from agents.formats.run_state import truth_from_wire
from agents.formats.summary import estimate_dict
from agents.formats.sweep_store import load_sweep
from agents.formats.wire import estimate_from_wire
from agents.runtime.scoring import QUANTITIES, estimate_errors
from agents.runtime.targets import LABELS, NOISY_TARGETS
from hardware.sim.load import Truth
from transport import codec

log = logging.getLogger(__name__)

MAX_POINTS = 2000
MCAP_MAGIC = b"\x89MCAP0\r\n"
PHASES = ("kinematic", "centroid", "dynamic", "complete")
VECTORS = frozenset({"z", "z_c", "v_c"})

_TOPIC = re.compile(r"^(?P<ns>.+)/(?:(?P<rig>rig/(?:truth|status))|rig/meas/(?P<meas>\d+)|"
                    r"agent/(?P<est>\d+)/estimate)$")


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
        kind = "estimate" if m["est"] else "meas" if m["meas"] else m["rig"].removeprefix("rig/")
        try:
            codec.validate(kind, msg)
        except codec.MessageError as exc:
            run.rejects.add(f"{kind}: {exc.reason}", topic)
            continue
        if kind == "estimate":
            run.estimates.setdefault(int(m["est"]), []).append(msg)
        elif kind == "meas":
            run.meas.setdefault(int(m["meas"]), []).append(msg)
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


# --- plotting ------------------------------------------------------------------------------------


def _colour(pos: int) -> str:
    return f"C{pos % 10}"


def _figure(width: float, height: float) -> Figure:
    # Fixed margins: constrained layout would double the time of every figure.
    fig = Figure(figsize=(width, height))
    top = 1.0 - 0.55 / height
    fig.subplots_adjust(left=1.0 / width, right=0.97, bottom=0.5 / height + 0.02, top=top,
                        hspace=0.3, wspace=0.25)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=90)
    return path


def _nan(x: float | None) -> float:
    return math.nan if x is None else x


def _component(v: Sequence[float] | None, c: int) -> float:
    return math.nan if v is None else v[c]


def _finish(ax: Any, ylabel: str, log_y: bool = False) -> None:
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="x-small", ncol=2)
    if log_y and any(len(line.get_ydata()) for line in ax.get_lines()):
        ax.set_yscale("log")


def _plot_estimates(run: RecordedRun, agents: list[int], truths: list[Truth],
                    out_dir: Path) -> list[tuple[str, Path]]:
    """One figure per quantity: every agent's estimate (solid), the truth (dashed)."""
    out = []
    tt = [tr.t for tr in truths]
    for q in QUANTITIES:
        comps = (0, 1) if q in VECTORS else (None,)
        fig = _figure(10, 3.2 * len(comps))
        axes = fig.subplots(len(comps), 1, sharex=True, squeeze=False)[:, 0]
        for ax, c in zip(axes, comps):
            for pos, a in enumerate(agents):
                msgs = thin(run.estimates.get(a, []))
                t = [m["t"] for m in msgs]
                y = [_nan(m[q]) if c is None else _component(m[q], c) for m in msgs]
                ax.plot(t, y, color=_colour(pos), linewidth=1, label=f"agent {a}")
                if q == "z" and truths:
                    ax.plot(tt, [tr.z[pos][c] if pos < len(tr.z) else math.nan
                                 for tr in truths], color=_colour(pos), linestyle="--",
                            linewidth=1)
            if q != "z" and truths:
                ys = [getattr(tr, q) if c is None else getattr(tr, q)[c] for tr in truths]
                ax.plot(tt, ys, color="black", linestyle="--", linewidth=1, label="truth")
            axis = "" if c is None else f" {'xy'[c]}"
            unit = "kg·m²" if q == "J" else "kg" if q == "m" else UNITS[q]
            _finish(ax, f"{LABELS[q]}{axis} ({unit})")
        axes[-1].set_xlabel("t (s)")
        title = f"{LABELS[q]}: estimates (solid) and truth (dashed)"
        fig.suptitle(title)
        out.append((title, _save(fig, out_dir / f"estimate_{q}.png")))
    return out


def _plot_errors(run: RecordedRun, agents: list[int], out_dir: Path) -> tuple[str, Path]:
    fig = _figure(11, 9)
    axes = fig.subplots(3, 2, sharex=True).ravel()
    series = {}
    for pos, a in enumerate(agents):
        pts = [(m["t"], _errors(run, a, pos, m)) for m in thin(run.estimates.get(a, []))]
        series[a] = [(t, e) for t, e in pts if e is not None]
    for ax, q in zip(axes, QUANTITIES):
        for pos, a in enumerate(agents):
            pts = [(t, e[q]) for t, e in series[a] if e[q] is not None and e[q] > 0]
            ax.plot([t for t, _ in pts], [v for _, v in pts], color=_colour(pos),
                    linewidth=1, label=f"agent {a}")
        ax.axhline(NOISY_TARGETS[q], color="grey", linestyle="--", linewidth=1, label="target")
        _finish(ax, f"{LABELS[q]} error ({UNITS[q]})", log_y=True)
    for ax in axes[-2:]:
        ax.set_xlabel("t (s)")
    title = "errors against the truth (J, m relative)"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "errors.png")


def _plot_consensus(run: RecordedRun, agents: list[int], out_dir: Path) -> tuple[str, Path]:
    fig = _figure(10, 8)
    axes = fig.subplots(3, 1, sharex=True)
    for pos, a in enumerate(agents):
        msgs = thin(run.estimates.get(a, []))
        t = [m["t"] for m in msgs]
        for ax, y in zip(axes, ([_component(m["f_mean"], 0) for m in msgs],
                                [_component(m["f_mean"], 1) for m in msgs],
                                [_nan(m["eta"]) for m in msgs])):
            ax.plot(t, y, color=_colour(pos), linewidth=1, label=f"agent {a}")
    for ax, label in zip(axes, ("f̃ x (N)", "f̃ y (N)", "η̃ (N·m)")):
        _finish(ax, label)
    axes[-1].set_xlabel("t (s)")
    title = "consensus signals: mean force f̃ and torque η̃"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "consensus.png")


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


def _plot_phases(run: RecordedRun, agents: list[int], out_dir: Path) -> tuple[str, Path]:
    segments = {a: phase_segments(run.estimates.get(a, [])) for a in agents}
    seen = [p for p in PHASES if any(s[0] == p for segs in segments.values() for s in segs)]
    seen += sorted({s[0] for segs in segments.values() for s in segs} - set(seen))
    colours = {p: _colour(i) for i, p in enumerate(seen)}
    fig = _figure(10, 0.6 * len(agents) + 1.5)
    ax = fig.subplots()
    for row, a in enumerate(agents):
        for phase, start, end in segments[a]:
            ax.broken_barh([(start, max(end - start, 1e-9))], (row - 0.4, 0.8),
                           color=colours[phase])
    ax.set_yticks(range(len(agents)), [f"agent {a}" for a in agents])
    ax.set_xlabel("t (s)")
    fig.subplots_adjust(right=0.84)
    ax.legend(handles=[Patch(color=colours[p], label=p) for p in seen], fontsize="small",
              loc="upper left", bbox_to_anchor=(1.01, 1.0))
    title = "phase of each agent over time"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "phases.png")


def _plot_measurements(run: RecordedRun, agents: list[int], out_dir: Path) -> tuple[str, Path]:
    fig = _figure(11, 6)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for pos, a in enumerate(agents):
        msgs = thin(run.meas.get(a, []))
        t = [m["t"] for m in msgs]
        for ax, (key, c) in zip(axes, (("f", 0), ("f", 1), ("vel", 0), ("vel", 1))):
            ax.plot(t, [m[key][c] for m in msgs], color=_colour(pos), linewidth=1,
                    label=f"agent {a}")
    for ax, label in zip(axes, ("f x (N)", "f y (N)", "contact v x (m/s)", "contact v y (m/s)")):
        _finish(ax, label)
    for ax in axes[-2:]:
        ax.set_xlabel("t (s)")
    title = "measurements: applied forces and contact-point velocities"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "measurements.png")


def _plot_status(run: RecordedRun, out_dir: Path) -> tuple[str, Path]:
    msgs = thin(run.status)
    t = [m["t"] for m in msgs]
    fig = _figure(10, 7)
    axes = fig.subplots(3, 1, sharex=True)
    for key, ax, name in (("rotor_hz", axes[0], "rotor"), ("servo_rad", axes[1], "servo")):
        width = max((len(m[key]) for m in msgs), default=0)
        for c in range(width):
            ax.plot(t, [m[key][c] if c < len(m[key]) else math.nan for m in msgs],
                    color=_colour(c), linewidth=1, label=f"{name} {c + 1}")
    axes[2].plot(t, [_nan(m["battery_v"]) for m in msgs], color="C0", linewidth=1,
                 label="battery")
    axes[2].fill_between(t, 0, 1, where=[bool(m["armed"]) for m in msgs], step="post",
                         transform=axes[2].get_xaxis_transform(), color="C3", alpha=0.15,
                         label="armed")
    axes[2].ticklabel_format(axis="y", useOffset=False)
    for ax, label in zip(axes, ("rotor speed (Hz)", "servo angle (rad)", "battery (V)")):
        _finish(ax, label)
    axes[-1].set_xlabel("t (s)")
    title = "rig status"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "status.png")


def _plot_network(run: RecordedRun, agents: list[int], out_dir: Path) -> tuple[str, Path]:
    fig = _figure(10, 6)
    axes = fig.subplots(2, 1, sharex=True)
    for pos, a in enumerate(agents):
        msgs = thin(run.estimates.get(a, []))
        t = [m["t"] for m in msgs]
        axes[0].plot(t, [_nan(m.get("lat_ms")) for m in msgs], color=_colour(pos),
                     linewidth=1, label=f"agent {a}")
        axes[1].plot(t, [_nan(m.get("stale")) for m in msgs], color=_colour(pos),
                     linewidth=1, label=f"agent {a}")
    _finish(axes[0], "measurement → estimate (ms)")
    _finish(axes[1], "stale neighbour messages")
    axes[-1].set_xlabel("t (s)")
    title = "network as seen by the agents"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "network.png")


def _plot_links(links: Mapping[str, Mapping[str, Any]], out_dir: Path) -> tuple[str, Path]:
    names = sorted(links)
    fig = _figure(max(6.0, 0.7 * len(names) + 3), 6)
    axes = fig.subplots(2, 1, sharex=True)
    x = range(len(names))
    loss = [(_num(links[n].get("dropped")) / _num(links[n].get("sent")))
            if _num(links[n].get("sent")) else math.nan for n in names]
    axes[0].bar(x, loss, color="C3")
    _finish(axes[0], "loss rate (dropped / sent)")
    for i, p in enumerate(("p50", "p95", "p99")):
        vals = [_num((links[n].get("delay_ms") or {}).get(p)) for n in names]
        axes[1].bar([v + (i - 1) * 0.27 for v in x], vals, width=0.27, color=_colour(i),
                    label=p)
    _finish(axes[1], "delay (ms)")
    axes[1].set_xticks(list(x), names, rotation=45, ha="right")
    title = "link statistics (directed links, counted at the receiver)"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "links.png")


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


def _plot_links_over_time(run: RecordedRun, out_dir: Path) -> tuple[str, Path] | None:
    series = link_series(run)
    if not series:
        return None
    fig = _figure(10, 8)
    axes = fig.subplots(3, 1, sharex=True)
    for pos, (name, points) in enumerate(series.items()):
        colour = _colour(pos)
        t, loss = windowed_loss(points)
        axes[0].plot(t, loss, color=colour, linewidth=1, label=name)
        ts = [p[0] for p in points]
        axes[1].plot(ts, [_num((p[1].get("delay_ms") or {}).get("p95")) for p in points],
                     color=colour, linewidth=1, label=name)
        axes[2].plot(ts, [_num(p[1].get("stale")) for p in points], color=colour,
                     linewidth=1, label=name)
    _finish(axes[0], "loss rate per report")
    _finish(axes[1], "delay p95 so far (ms)")
    _finish(axes[2], "stale (cumulative)")
    axes[-1].set_xlabel("t (s)")
    title = "link statistics over time (directed links, counted at the receiver)"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "links_over_time.png")


def _plot_final_errors(finals: Mapping[str, tuple[dict, dict | None]], out_dir: Path
                       ) -> tuple[str, Path]:
    agents = sorted(finals, key=_agent_key)
    fig = _figure(11, 7)
    axes = fig.subplots(2, 3).ravel()
    for ax, q in zip(axes, QUANTITIES):
        vals = [_num((finals[a][1] or {}).get(q)) for a in agents]
        ax.bar(range(len(agents)), [v if v > 0 else math.nan for v in vals],
               color=[_colour(i) for i in range(len(agents))])
        ax.axhline(NOISY_TARGETS[q], color="grey", linestyle="--", linewidth=1, label="target")
        ax.set_xticks(range(len(agents)), agents)
        ax.set_xlabel("agent")
        _finish(ax, f"{LABELS[q]} error ({UNITS[q]})",
                log_y=any(math.isfinite(v) and v > 0 for v in vals))
    title = "errors at the last tick, per agent (J, m relative)"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "final_errors.png")


def _num(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def _agent_key(a: str) -> tuple[int, str]:
    return (int(a), a) if a.isdigit() else (1 << 30, a)


# --- the page ------------------------------------------------------------------------------------


def _g(x: Any, digits: int = 4) -> str:
    if isinstance(x, bool) or x is None:
        return "—"
    if isinstance(x, (int, float)):
        return "—" if math.isnan(x) else "∞" if math.isinf(x) else f"{x:.{digits}g}"
    if isinstance(x, (list, tuple)) and len(x) == 2:
        return f"({_g(x[0])}, {_g(x[1])})"
    return "—"


def _config_lines(config: Mapping[str, Any]) -> list[str]:
    if not config:
        return ["(no configuration recorded)"]
    lines = ["| setting | value |", "|---|---|"]
    for key, value in config.items():
        if key == "faults" and isinstance(value, dict):
            text = _describe_faults(value)
        elif isinstance(value, (dict, list)):
            text = json.dumps(value, separators=(",", ":"), default=str)
        else:
            text = str(value)
        if len(text) > 300:
            text = text[:297] + "..."
        lines.append(f"| {key} | {text.replace('|', '/').replace(chr(10), '; ')} |")
    return lines


def _describe_faults(data: Mapping[str, Any]) -> str:
    from transport.fault_spec import FaultSpecError, plan_from_dict

    try:
        return plan_from_dict(data).describe()
    except (FaultSpecError, ValueError, TypeError):
        return json.dumps(data, separators=(",", ":"), default=str)


def _final_tables(finals: Mapping[str, tuple[dict, dict | None]]) -> list[str]:
    agents = sorted(finals, key=_agent_key)
    lines = ["| agent | phase | ω rad/s | ẑ_i m | ẑ_C m | J kg·m² | m kg | v_C m/s | f̃ N | η̃ N·m |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for a in agents:
        e = finals[a][0]
        lines.append(f"| {a} | {e.get('phase', '—')} | " + " | ".join(
            _g(e.get(k)) for k in ("omega", "z", "z_c", "J", "m", "v_c", "f_mean", "eta")) + " |")
    if any(finals[a][1] for a in agents):
        lines += ["", "Errors at the last tick (absolute; J and m relative; — without truth or "
                  "not estimated):", "",
                  "| agent | " + " | ".join(f"{LABELS[q]} ({UNITS[q]})" for q in QUANTITIES)
                  + " |", "|---|" + "---|" * len(QUANTITIES)]
        for a in agents:
            err = finals[a][1] or {}
            lines.append(f"| {a} | " + " | ".join(_g(err.get(q), 3) for q in QUANTITIES) + " |")
    return lines


def _link_table(links: Mapping[str, Mapping[str, Any]]) -> list[str]:
    lines = ["| link | sent | delivered | dropped | loss | duplicated | stale | delay p50 / p95 / "
             "p99 ms |", "|---|---|---|---|---|---|---|---|"]
    for name in sorted(links):
        s = links[name]
        sent, dropped = _num(s.get("sent")), _num(s.get("dropped"))
        d = s.get("delay_ms") or {}
        lines.append(f"| {name} | {_g(sent, 9)} | {_g(s.get('delivered'), 9)} | "
                     f"{_g(dropped, 9)} | {_g(dropped / sent if sent else math.nan, 3)} | "
                     f"{_g(s.get('duplicated'), 9)} | {_g(s.get('stale'), 9)} | "
                     f"{_g(d.get('p50'), 3)} / {_g(d.get('p95'), 3)} / {_g(d.get('p99'), 3)} |")
    return lines


def _write_page(out_dir: Path, title: str, source: Path, config: Mapping[str, Any],
                finals: Mapping[str, tuple[dict, dict | None]], final_note: str,
                links: Mapping[str, Mapping[str, Any]] | None,
                plots: Sequence[tuple[str, Path]], notes: Sequence[str] = ()) -> Path:
    lines = [f"# {title}", "", f"Source: `{source}`", "", "## Configuration", "",
             *_config_lines(config), "", "## Final estimates", ""]
    if finals:
        lines += [final_note, "", *_final_tables(finals)]
    else:
        lines.append("No estimates.")
    if links:
        lines += ["", "## Links", "", *_link_table(links)]
    if notes:
        lines += ["", "## Notes", "", *(f"- {n}" for n in notes)]
    lines += ["", "## Plots", ""]
    for plot_title, path in plots:
        lines += [f"### {plot_title}", "", f"![{plot_title}]({path.name})", ""]
    page = out_dir / "report.md"
    page.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return page


# --- entry point ---------------------------------------------------------------------------------


def make_report(source: Path, out_dir: Path) -> Path:
    """Write the plots and `report.md` for `source` into `out_dir`; returns report.md's path."""
    if source.is_dir():
        meta, rows = load_sweep(source)
        out_dir.mkdir(parents=True, exist_ok=True)
        render_sweep(meta, rows, out_dir, page="report.md")
        return out_dir / "report.md"
    try:
        with source.open("rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ReportError(f"cannot read {source}: {exc.strerror or exc}") from None
    out_dir.mkdir(parents=True, exist_ok=True)
    if head == MCAP_MAGIC:
        return _recording_report(source, out_dir)
    return _summary_report(source, _read_summary(source), out_dir)


def _read_summary(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        raise ReportError(f"{path} is neither an MCAP recording, a run summary (JSON) nor a "
                          "sweep directory") from None
    if not isinstance(data, dict) or not isinstance(data.get("agents"), dict):
        raise ReportError(f"{path}: not a run summary (no 'agents' table)")
    return data


def _summary_finals(summary: Mapping[str, Any]) -> dict[str, tuple[dict, dict | None]]:
    finals = {}
    for agent, entry in summary.get("agents", {}).items():
        if not isinstance(entry, dict) or not isinstance(entry.get("estimate"), dict):
            log.warning("summary: agent %s has no estimate table; left out", agent)
            continue
        err = entry.get("error")
        finals[str(agent)] = (entry["estimate"], err if isinstance(err, dict) else None)
    return finals


def _links_of(summary: Mapping[str, Any] | None) -> dict[str, dict[str, Any]]:
    links = (summary or {}).get("links")
    if not isinstance(links, dict):
        return {}
    return {str(k): v for k, v in links.items() if isinstance(v, dict)}


def _summary_report(source: Path, summary: Mapping[str, Any], out_dir: Path) -> Path:
    finals = _summary_finals(summary)
    links = _links_of(summary)
    plots = []
    if any(err for _, err in finals.values()):
        plots.append(_plot_final_errors(finals, out_dir))
    if links:
        plots.append(_plot_links(links, out_dir))
    config = summary.get("config") if isinstance(summary.get("config"), dict) else {}
    stops = summary.get("stops")
    notes = [f"stopped at t = {_g(s.get('t'))} s: {s.get('process')}: {s.get('reason')}"
             for s in stops if isinstance(s, dict)] if isinstance(stops, list) else []
    return _write_page(out_dir, "Run report (summary)", source, config or {}, finals,
                       f"After {summary.get('ticks', '?')} ticks:", links, plots, notes)


def _final_estimate(msgs: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
    """The last estimate that holds a value: a live agent closes with an all-null report."""
    for m in reversed(msgs):
        if any(m[q] is not None for q in (*QUANTITIES, "f_mean", "eta")):
            return m
    return msgs[-1]


def _recording_report(source: Path, out_dir: Path) -> Path:
    run = read_run(source)
    agents = run.agents
    truths = thin([run.truth[k] for k in sorted(run.truth)])
    plots: list[tuple[str, Path]] = []
    if run.estimates:
        plots += _plot_estimates(run, agents, truths, out_dir)
        if run.truth:
            plots.append(_plot_errors(run, agents, out_dir))
        plots.append(_plot_consensus(run, agents, out_dir))
        plots.append(_plot_phases(run, agents, out_dir))
        if any(("lat_ms" in m or "stale" in m) for msgs in run.estimates.values()
               for m in msgs[-1:]):
            plots.append(_plot_network(run, agents, out_dir))
    if run.meas:
        plots.append(_plot_measurements(run, agents, out_dir))
    if run.status:
        plots.append(_plot_status(run, out_dir))
    links = _links_of(run.summary)
    if links:
        plots.append(_plot_links(links, out_dir))
    over_time = _plot_links_over_time(run, out_dir)
    if over_time is not None:
        plots.append(over_time)
    finals: dict[str, tuple[dict, dict | None]] = {}
    last_t = None
    for pos, a in enumerate(agents):
        msgs = run.estimates.get(a)
        if msgs:
            last = _final_estimate(msgs)
            last_t = last["t"] if last_t is None else max(last_t, last["t"])
            finals[str(a)] = (estimate_dict(estimate_from_wire(a, last)),
                              _errors(run, a, pos, last))
    notes = [f"{n} recorded message(s) left out: {reason}"
             for reason, n in run.rejects.counts.items()]
    if not run.truth:
        notes.append("no truth in the recording: no errors")
    return _write_page(out_dir, "Run report (recording)", source, run.config, finals,
                       f"Last estimate of each agent (t = {_g(last_t)} s):", links, plots, notes)
