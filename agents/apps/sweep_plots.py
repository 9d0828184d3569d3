"""A fault sweep's plots (``plots/*.png``): per variant, each quantity's error against loss rate
and against delay, and the convergence times — median over seeds with min–max bars, the target
as a dashed line.

matplotlib is imported when plotting, so that a sweep run with ``--no-plots`` does not load it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.apps.console import UNITS
from agents.apps.sweep_stats import Spread, grid_spread, variants
from agents.runtime.scoring import QUANTITIES
from agents.runtime.targets import LABELS


def _slug(label: str) -> str:
    """A variant's label as a file-name suffix."""
    return re.sub(r"[^A-Za-z0-9.=-]+", "_", label).strip("_")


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
