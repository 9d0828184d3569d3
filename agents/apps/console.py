"""Terminal output: progress bars and result tables (rich, on stderr so stdout stays clean)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from agents.estimator.messages import Estimate
from agents.runtime.scoring import QUANTITIES, ErrorWindow

err_console = Console(stderr=True)
if not err_console.is_terminal:
    err_console = Console(stderr=True, width=120)  # logs and CI: no terminal to size from

UNITS = {"omega": "rad/s", "z": "m", "z_c": "m", "J": "rel", "m": "rel", "v_c": "m/s"}


@contextmanager
def progress_bar(description: str, total: int | None) -> Iterator[Progress]:
    """A progress bar on stderr; advance it with `bar.update(task, completed=n)` (task 0)."""
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), console=err_console, transient=True,
                   disable=not err_console.is_terminal)
    with bar:
        bar.add_task(description, total=total)
        yield bar


def _fmt(x: float | None, digits: int = 4) -> str:
    if x is None:
        return "-"
    if math.isinf(x):
        return "n/a"
    return f"{x:.{digits}g}"


def _vec(v: tuple[float, float] | None) -> str:
    return "-" if v is None else f"({v[0]:.4f}, {v[1]:.4f})"


def friction_cell(e: Estimate) -> str:
    """"β, K_c | b, K_ω" (N·s/m, N | N·m·s/rad, N·m; docs/friction.md), "-" where not known."""
    return (f"{_fmt(e.viscous, 3)}, {_fmt(e.coulomb, 3)} | "
            f"{_fmt(e.rot_viscous, 3)}, {_fmt(e.rot_coulomb, 3)}")


def _has_friction(e: Estimate) -> bool:
    return any(x is not None for x in (e.viscous, e.coulomb, e.rot_viscous, e.rot_coulomb))


def estimates_table(final: Mapping[int, Estimate], windows: Mapping[int, ErrorWindow] | None,
                    window_s: float, title: str,
                    last_errors: Mapping[int, Mapping[str, float | None] | None] | None = None
                    ) -> Table:
    """Each agent's final estimates and, with truth, its errors over the last window (replay) or
    at the last tick (a live run)."""
    table = Table(title=title, title_justify="left")
    for col in ("agent", "phase", "ω rad/s", "ẑ_i m", "ẑ_C m", "J kg·m²", "m kg", "v_C m/s"):
        table.add_column(col, justify="right")
    friction = any(_has_friction(e) for e in final.values())
    if friction:
        table.add_column("friction β, K_c | b, K_ω", justify="right")
    for i, e in sorted(final.items()):
        table.add_row(str(i), e.phase, _fmt(e.omega), _vec(e.z), _vec(e.z_c), _fmt(e.J),
                      _fmt(e.m), _vec(e.v_c), *((friction_cell(e),) if friction else ()))
    if windows:
        table.add_section()
        for i, w in sorted(windows.items()):
            rms = w.rms()
            table.add_row(f"{i} err", f"RMS {window_s:g}s", *(_fmt(rms[q], 2) for q in QUANTITIES))
        table.caption = ("errors: RMS over the final window; ω, ẑ_i, ẑ_C, v_C absolute (SI), "
                         "J and m relative; n/a = not estimated in the window")
    elif last_errors:
        table.add_section()
        for i, err in sorted(last_errors.items()):
            if err:
                table.add_row(f"{i} err", "last tick", *(_fmt(err.get(q), 2) for q in QUANTITIES))
        table.caption = ("errors against truth at the last tick: ω, ẑ_i, ẑ_C, v_C absolute (SI), "
                         "J and m relative")
    return table
