"""The CSV file contracts of docs/design.md: measurements in, estimates out, and ground truth.

Reading validates at the boundary: a bad file raises `DataError` with one line naming the row
(1-based line number) and the problem — never a traceback.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO

from agents.estimator.messages import Estimate, Measurement
from agents.runtime.tick import Tick
from hardware.sim.load import Truth

MEAS_COLUMNS = ("t", "agent", "fx", "fy", "vx", "vy")
EST_COLUMNS = ("t", "agent", "omega", "zx", "zy", "zcx", "zcy", "J", "m", "vcx", "vcy",
               "fmx", "fmy", "eta")
# Appended after the contract's columns (old readers unaffected): the friction estimates of
# docs/friction.md — viscous β N·s/m, Coulomb K_c N, rotational b N·m·s/rad, K_ω N·m.
EST_EXTRA_COLUMNS = ("viscous", "coulomb", "rot_viscous", "rot_coulomb")


class DataError(ValueError):
    """A measurement or truth file that cannot be used; one line, naming the row."""


def _float(text: str, what: str, where: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise DataError(f"{where}: {what} {text!r} is not a number") from None
    if not math.isfinite(x):
        raise DataError(f"{where}: {what} is {text}")
    return x


def read_measurement_ticks(path: Path, agents: Sequence[int]) -> Iterator[Tick]:
    """Yield ticks from a measurement CSV (`t,agent,fx,fy,vx,vy[,tau]`, sorted by t), checking
    that every tick holds exactly one row per agent of the topology.

    Rows are split on commas (the format is numeric; a quoted field is rejected as not a number),
    which is several times faster than the csv module on the 100k-row files of a minute's run.
    """
    expected = set(agents)
    try:
        fh = path.open(encoding="utf-8", newline="")
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        try:
            header = [h.strip() for h in fh.readline().strip().split(",")]
        except UnicodeDecodeError:
            raise DataError(f"{path}:1: not a UTF-8 text file") from None
        if header == [""]:
            raise DataError(f"{path} is empty")
        missing = [c for c in MEAS_COLUMNS if c not in header]
        if missing:
            raise DataError(f"{path}:1: missing column(s) {', '.join(missing)} "
                            f"(expected header {','.join(MEAS_COLUMNS)}[,tau])")
        width = len(header)
        ct, ca, cfx, cfy, cvx, cvy = (header.index(c) for c in MEAS_COLUMNS)
        ctau = header.index("tau") if "tau" in header else None
        isfinite = math.isfinite
        k = 0
        current_t: float | None = None
        rows: dict[int, Measurement] = {}
        first_line = 2
        line = 1
        try:
            for line, text in enumerate(fh, start=2):
                parts = text.rstrip("\r\n").split(",")
                if len(parts) != width:
                    if not text.strip():
                        continue
                    raise DataError(f"{path}:{line}: {len(parts)} fields, expected {width}")
                try:
                    t = float(parts[ct])
                    agent = int(parts[ca])
                    fx, fy = float(parts[cfx]), float(parts[cfy])
                    vx, vy = float(parts[cvx]), float(parts[cvy])
                    tau = float(parts[ctau]) if ctau is not None and parts[ctau].strip() else 0.0
                except ValueError:
                    raise DataError(_bad_field(path, line, header, parts)) from None
                if not isfinite(t + fx + fy + vx + vy + tau):
                    raise DataError(_bad_field(path, line, header, parts))
                if agent not in expected:
                    raise DataError(f"{path}:{line}: agent {agent} is not in the topology "
                                    f"(agents {sorted(expected)})")
                if t != current_t:
                    if current_t is not None:
                        if t < current_t:
                            raise DataError(f"{path}:{line}: time goes backwards "
                                            f"({t} after {current_t})")
                        yield _close_tick(path, first_line, k, current_t, rows, expected)
                        k += 1
                        rows = {}
                        first_line = line
                    current_t = t
                if agent in rows:
                    raise DataError(f"{path}:{line}: agent {agent} appears twice at t={t}")
                rows[agent] = Measurement(k, t, (fx, fy), (vx, vy), tau)
        except UnicodeDecodeError:
            raise DataError(f"{path}:{line}: not UTF-8 text") from None
        if current_t is None:
            raise DataError(f"{path}: no measurement rows")
        yield _close_tick(path, first_line, k, current_t, rows, expected)


def _bad_field(path: Path, line: int, header: list[str], parts: list[str]) -> str:
    """The one-line reason a row was rejected: the first field that is not a finite number."""
    for name, text in zip(header, parts):
        if name not in (*MEAS_COLUMNS, "tau"):
            continue
        try:
            x = int(text) if name == "agent" else float(text) if text.strip() or name != "tau" \
                else 0.0
        except ValueError:
            what = "an integer" if name == "agent" else "a number"
            return f"{path}:{line}: {name} {text.strip()!r} is not {what}"
        if not math.isfinite(x):
            return f"{path}:{line}: {name} is {text.strip()}"
    return f"{path}:{line}: a value is not finite"


def _close_tick(path: Path, line: int, k: int, t: float, rows: dict[int, Measurement],
                expected: set[int]) -> Tick:
    if set(rows) != expected:
        missing = sorted(expected - set(rows))
        raise DataError(f"{path}:{line}: tick at t={t} has no row for agent(s) {missing}")
    return Tick(k, t, rows)


def write_measurements(fh: IO[str], ticks: Iterable[Tick]) -> None:
    w = csv.writer(fh, lineterminator="\n")
    w.writerow((*MEAS_COLUMNS, "tau"))
    for tick in ticks:
        for agent in sorted(tick.by_agent):
            m = tick.by_agent[agent]
            w.writerow((repr(m.t), agent, repr(m.f[0]), repr(m.f[1]), repr(m.vel[0]),
                        repr(m.vel[1]), repr(m.tau)))


def _cell(x: float | None) -> str:
    return "" if x is None else f"{x:.9g}"


def estimate_line(e: Estimate) -> str:
    """One estimate CSV row (with newline); empty cells where not yet estimated."""
    z, zc, vc, fm = e.z, e.z_c, e.v_c, e.f_mean
    c = _cell
    return ",".join((
        repr(e.t), str(e.agent), c(e.omega),
        *((c(z[0]), c(z[1])) if z else ("", "")),
        *((c(zc[0]), c(zc[1])) if zc else ("", "")),
        c(e.J), c(e.m),
        *((c(vc[0]), c(vc[1])) if vc else ("", "")),
        *((c(fm[0]), c(fm[1])) if fm else ("", "")),
        c(e.eta), c(e.viscous), c(e.coulomb), c(e.rot_viscous), c(e.rot_coulomb))) + "\n"


class EstimateWriter:
    """Streams estimate rows (`t,agent,omega,zx,zy,zcx,zcy,J,m,vcx,vcy,fmx,fmy,eta`, then
    `viscous,coulomb,rot_viscous,rot_coulomb`)."""

    def __init__(self, fh: IO[str]) -> None:
        self._fh = fh
        fh.write(",".join(EST_COLUMNS + EST_EXTRA_COLUMNS) + "\n")

    def write(self, e: Estimate) -> None:
        self._fh.write(estimate_line(e))


def truth_columns(agents: Sequence[int]) -> list[str]:
    cols = ["t", "pcx", "pcy", "theta", "vcx", "vcy", "omega", "m", "J", "zcx", "zcy"]
    for a in agents:
        cols += [f"z{a}x", f"z{a}y"]
    return cols


def write_truth(fh: IO[str], agents: Sequence[int], truths: Iterable[Truth]) -> None:
    """Ground truth, one row per tick: CoM state, m, J, z_C = p_G - p_C and every z_i = p_i - p_G."""
    w = csv.writer(fh, lineterminator="\n")
    w.writerow(truth_columns(agents))
    for tr in truths:
        row = [repr(tr.t), repr(tr.p_c[0]), repr(tr.p_c[1]), repr(tr.theta), repr(tr.v_c[0]),
               repr(tr.v_c[1]), repr(tr.omega), repr(tr.m), repr(tr.J), repr(tr.z_c[0]),
               repr(tr.z_c[1])]
        for z in tr.z:
            row += [repr(z[0]), repr(z[1])]
        w.writerow(row)


def read_truth(path: Path, agents: Sequence[int]) -> list[Truth]:
    """Read a truth CSV written by `write_truth` (the agents' z columns must all be present)."""
    try:
        fh = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    out: list[Truth] = []
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise DataError(f"{path} is empty") from None
        missing = [c for c in truth_columns(agents) if c not in header]
        if missing:
            raise DataError(f"{path}:1: missing truth column(s) {', '.join(missing[:6])}")
        col = {name: header.index(name) for name in header}
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            where = f"{path}:{line}"
            if len(row) < len(header):
                raise DataError(f"{where}: {len(row)} fields, expected {len(header)}")

            def g(name: str, row: list[str] = row, where: str = where) -> float:
                return _float(row[col[name]], name, where)

            out.append(Truth(
                t=g("t"), p_c=(g("pcx"), g("pcy")), theta=g("theta"), v_c=(g("vcx"), g("vcy")),
                omega=g("omega"), contacts=(), contact_velocities=(),
                z=tuple((g(f"z{a}x"), g(f"z{a}y")) for a in agents),
                z_c=(g("zcx"), g("zcy")), m=g("m"), J=g("J")))
    return out
