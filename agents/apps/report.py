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

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.apps.console import UNITS
from agents.apps.report_data import MCAP_MAGIC, ReportError, _errors, _num, read_run, thin
from agents.apps.report_plots import (
    _agent_key,
    _plot_consensus,
    _plot_errors,
    _plot_estimates,
    _plot_final_errors,
    _plot_links,
    _plot_links_over_time,
    _plot_measurements,
    _plot_network,
    _plot_phases,
    _plot_status,
    _plot_tracking,
)
from agents.apps.sweep_page import render_sweep
from agents.formats.summary import estimate_dict
from agents.formats.sweep_store import load_sweep
from agents.formats.wire import estimate_from_wire
from agents.runtime.scoring import QUANTITIES
from agents.runtime.targets import LABELS

log = logging.getLogger(__name__)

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
        if run.desired:
            plots.append(_plot_tracking(run, agents, truths, out_dir))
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
