"""The report's plots (PNG), one function per figure (see agents.apps.report)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure
from matplotlib.patches import Patch

from agents.apps.console import UNITS
from agents.apps.report_data import (
    PHASES,
    VECTORS,
    RecordedRun,
    _errors,
    _num,
    link_series,
    phase_segments,
    thin,
    windowed_loss,
)
from agents.runtime.scoring import QUANTITIES
from agents.runtime.targets import LABELS, NOISY_TARGETS
from hardware.sim.load import Truth

log = logging.getLogger(__name__)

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


def _plot_tracking(run: RecordedRun, agents: list[int], truths: list[Truth],
                   out_dir: Path) -> tuple[str, Path]:
    """Closed loop: v_C (x, y) and ω desired (the first agent's `desired` messages), true and
    estimated (every agent), with the stretch every agent controlled shaded."""
    fig = _figure(10, 8)
    axes = fig.subplots(3, 1, sharex=True)
    first = min(run.desired)
    desired = thin(run.desired[first])
    tt = [tr.t for tr in truths]
    for ax, (label, unit, c) in zip(axes, (("v_C x", "m/s", 0), ("v_C y", "m/s", 1),
                                           ("ω", "rad/s", None))):
        for pos, a in enumerate(agents):
            msgs = thin(run.estimates.get(a, []))
            key = "omega" if c is None else "v_c"
            ax.plot([m["t"] for m in msgs],
                    [_nan(m[key]) if c is None else _component(m[key], c) for m in msgs],
                    color=_colour(pos), linewidth=0.8, label=f"agent {a} estimate")
        if truths:
            ax.plot(tt, [tr.omega if c is None else tr.v_c[c] for tr in truths], color="black",
                    linewidth=1, label="truth")
        ax.plot([m["t"] for m in desired],
                [m["omega_d"] if c is None else m["v_d"][c] for m in desired], color="grey",
                linestyle="--", linewidth=1.5, label="desired")
        controlled = [m["t"] for m in desired if m["mode"] == "control"]
        if controlled:
            ax.axvspan(controlled[0], controlled[-1], color="green", alpha=0.06)
        _finish(ax, f"{label} ({unit})")
    axes[-1].set_xlabel("t (s)")
    title = "closed loop: desired (dashed), true (black) and estimated motion; shaded: under control"
    fig.suptitle(title)
    return title, _save(fig, out_dir / "tracking.png")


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


def _agent_key(a: str) -> tuple[int, str]:
    return (int(a), a) if a.isdigit() else (1 << 30, a)
