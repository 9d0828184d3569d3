"""A fault sweep's page (``README.md`` of the sweep directory, or ``report.md`` from
`agents report DIR`): the grid, the targets, per variant the tolerated loss rate and delay and
the median errors, links to the plots, and the failed runs.

The targets are the accuracy asked of the estimator with realistic contact-velocity noise on an
ideal network (:data:`agents.runtime.targets.NOISY_TARGETS`, or the spec's own): a fault setting
whose median error stays within them costs no more than the sensors already do.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from agents.apps.console import UNITS
from agents.apps.sweep_plots import plot_sweep
from agents.apps.sweep_stats import grid_spread, spread, tolerated, variants
from agents.formats.sweep_store import as_float, atomic_write
from agents.runtime.scoring import QUANTITIES
from agents.runtime.targets import LABELS, NOISY_TARGETS


def _fmt(x: float, digits: int = 3) -> str:
    """A table cell: '—' for no value, '∞' for not estimated."""
    if math.isnan(x):
        return "—"
    if math.isinf(x):
        return "∞"
    return f"{x:.{digits}g}"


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
    """Per (loss, delay): the runs, the realised loss and the median error per quantity."""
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
    targets = {q: float(spec.get("targets", NOISY_TARGETS).get(q, NOISY_TARGETS[q]))
               for q in QUANTITIES}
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
    atomic_write(page_path, "\n".join(lines) + "\n")
    return [path for _, _, path in figures] + [page_path]
