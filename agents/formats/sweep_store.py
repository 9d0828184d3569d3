"""A fault sweep's directory on disk (`agents sweep --out DIR`), written by one process — the
sweep's main one — and read back by `agents report DIR` and by a resumed sweep:

- ``sweep.json``: the spec, the resolved graph, the input's identity and the list of cell ids
  (:func:`write_sweep_meta`, :func:`load_sweep`);
- ``runs.csv``: one row per finished cell (:data:`COLUMNS`), appended, flushed and fsynced as
  each cell finishes; ``runs/<cell-id>.json``: that run's summary (docs/design.md "Run summary", plus
  ``rms``/``convergence_s`` per agent and a ``sweep`` entry), written before its row
  (:class:`RunStore`). A killed sweep leaves at worst a torn last line, which reading skips.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from agents.formats.summary import write_summary
from agents.runtime.scoring import QUANTITIES
from agents.runtime.sweep_cell import CellOutcome
from agents.runtime.sweep_grid import SWEEP_FORMAT, SweepError

log = logging.getLogger(__name__)

SETTING_COLUMNS = ("cell_id", "topology", "input", "estimator", "seed", "drop", "delay_ms",
                   "jitter_ms", "distribution", "burst", "reorder")
RESULT_COLUMNS = (*(f"rms_{q}" for q in QUANTITIES), *(f"last_{q}" for q in QUANTITIES),
                  *(f"conv_{q}_s" for q in QUANTITIES))
LINK_COLUMNS = ("sent", "delivered", "dropped", "duplicated", "stale", "loss", "delay_p50_ms",
                "delay_p95_ms", "delay_p99_ms")
RUN_COLUMNS = ("ticks", "wall_s", "worker", "error")
COLUMNS = (*SETTING_COLUMNS, *RESULT_COLUMNS, *LINK_COLUMNS, *RUN_COLUMNS)


def _text(value: Any) -> str:
    """A row value as its runs.csv text: None empty, booleans lower-case, floats exactly."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def as_float(text: str | None) -> float:
    """A numeric runs.csv cell as float: empty or malformed -> nan, 'inf' -> inf."""
    try:
        return float(text) if text else math.nan
    except ValueError:
        return math.nan


def atomic_write(path: Path, text: str) -> None:
    """Write a text file of the sweep directory through a temporary file and a rename, so that
    a reader (or a killed sweep) never sees half of it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_rows(path: Path, rejected: Counter[str] | None = None) -> dict[str, dict[str, str]]:
    """Rows of a runs.csv by cell id (a later row of a cell wins); torn or malformed rows — a
    killed sweep's last line — are skipped and counted in `rejected` by reason."""
    rows: dict[str, dict[str, str]] = {}
    rejected = Counter() if rejected is None else rejected
    try:
        fh = path.open(encoding="utf-8", newline="")
    except FileNotFoundError:
        return rows
    except OSError as exc:
        raise SweepError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        try:
            for row in csv.DictReader(fh):
                if None in row or None in row.values():
                    rejected["wrong number of fields"] += 1
                elif not re.fullmatch(r"[0-9a-f]{16}", row.get("cell_id") or ""):
                    rejected["no cell id"] += 1
                else:
                    rows[row["cell_id"]] = {c: row.get(c, "") for c in COLUMNS}
        except (csv.Error, UnicodeDecodeError) as exc:
            rejected["unreadable"] += 1
            log.warning("%s: stopped reading at a malformed line (%s)", path, exc)
    for reason, n in rejected.items():
        log.warning("%s: skipped %d row(s): %s", path, n, reason)
    return rows


def _csv_text(rows: Iterable[Mapping[str, str]]) -> str:
    """A whole runs.csv: the header and `rows`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


class RunStore:
    """runs.csv and runs/<id>.json of a sweep directory; one writer (the sweep's main process)."""

    def __init__(self, out_dir: Path) -> None:
        self.csv_path = out_dir / "runs.csv"
        self.json_dir = out_dir / "runs"
        self.json_dir.mkdir(parents=True, exist_ok=True)
        self.rejected: Counter[str] = Counter()
        self.rows = read_rows(self.csv_path, self.rejected)
        # Rewrite without torn or superseded rows, so that appends start on a fresh line.
        atomic_write(self.csv_path, _csv_text(self.rows.values()))
        self._fh = self.csv_path.open("a", encoding="utf-8", newline="")
        self._writer = csv.DictWriter(self._fh, COLUMNS, lineterminator="\n")

    def summary_path(self, cell: str) -> Path:
        return self.json_dir / f"{cell}.json"

    def finished(self, cell: str) -> bool:
        row = self.rows.get(cell)
        return row is not None and not row["error"] and self.summary_path(cell).is_file()

    def add(self, outcome: CellOutcome) -> None:
        """The summary first, then the row that marks the cell finished, flushed to disk."""
        if outcome.summary is not None:
            write_summary(self.summary_path(outcome.cell_id), outcome.summary)
        row = {c: _text(outcome.row.get(c)) for c in COLUMNS}
        self._writer.writerow(row)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.rows[outcome.cell_id] = row

    def close(self) -> None:
        """Close the append handle and rewrite runs.csv in one piece, one row per cell."""
        self._fh.close()
        atomic_write(self.csv_path, _csv_text(self.rows.values()))


def write_sweep_meta(out_dir: Path, meta: Mapping[str, Any]) -> None:
    """sweep.json: `meta` as the sweep's front end made it (format, spec, graph, input, cells)."""
    atomic_write(out_dir / "sweep.json", json.dumps(meta, indent=1) + "\n")


def load_sweep(sweep_dir: Path) -> tuple[dict[str, Any], list[dict[str, str]]]:
    """sweep.json and the runs.csv rows of its cells (in grid order)."""
    try:
        meta = json.loads((sweep_dir / "sweep.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepError(f"{sweep_dir} is not a sweep directory (no sweep.json)") from None
    except (OSError, ValueError) as exc:
        raise SweepError(f"{sweep_dir / 'sweep.json'}: unreadable ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != SWEEP_FORMAT \
            or not isinstance(meta.get("cells"), list) or not isinstance(meta.get("spec"), dict):
        raise SweepError(f"{sweep_dir / 'sweep.json'}: not a format-{SWEEP_FORMAT} sweep file")
    rows = read_rows(sweep_dir / "runs.csv")
    return meta, [rows[i] for i in meta["cells"] if i in rows]


