"""Desired trajectories of the load: v_c^d, v̇_c^d, ω^d, ω̇^d over rig time t (s) (docs/control.md).

:func:`parse_trajectory` reads the ``--trajectory`` option:

* ``hold``: v^d = 0, ω^d = 0 (stay still);
* ``spin:RATE``: turn on the spot, ω^d = RATE rad/s, v^d = 0;
* ``circle:RADIUS:PERIOD[:RATE]``: the CoM runs round a circle of RADIUS m in PERIOD s
  (counter-clockwise; a negative PERIOD runs clockwise) while the load turns at RATE rad/s
  (default 0): with φ = 2π t / PERIOD, v^d = R (2π/P) (−sin φ, cos φ) and v̇^d = −R (2π/P)²
  (cos φ, sin φ), the centripetal acceleration (analytic), so |v^d| = 2π R / |P|;
* anything else is a CSV file (below).

Every trajectory runs on rig time, the built-ins from t = 0 like a CSV file: every agent then asks
for the same motion at the same tick whenever it took over (docs/control.md, "Learning, then
control": the take-over itself is smoothed by the command's weight, not by the trajectory).

CSV files: a header naming exactly the columns ``t,vcx,vcy,omega`` (any order), then one row per
instant — rig time t (s, strictly increasing), v_c^d = (vcx, vcy) (m/s), ω^d = omega (rad/s), all
finite numbers. Blank lines and lines starting with ``#`` are skipped. Between rows the values are
interpolated linearly and v̇^d, ω̇^d are the slopes of that interpolation; before the first row
and after the last the first / last row's values are held, with zero derivatives. Every problem
raises :class:`TrajectoryError` with one line naming the file and line.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from agents.control.law import Desired

AT_REST = Desired(v=(0.0, 0.0), a=(0.0, 0.0), omega=0.0, omega_dot=0.0)

CSV_COLUMNS = ("t", "vcx", "vcy", "omega")

SPEC_HELP = "hold, spin:RATE, circle:RADIUS:PERIOD[:RATE] or a CSV file with columns t,vcx,vcy,omega"


class TrajectoryError(ValueError):
    """A trajectory spec or file that cannot be used; the message is one line naming the problem
    (and ``file:line`` for a CSV row)."""


class Trajectory(Protocol):
    """The desired motion as a function of rig time t (s)."""

    def desired(self, t: float) -> Desired: ...


@dataclass(frozen=True)
class Hold:
    """v^d = 0, ω^d = 0."""


    def desired(self, t: float) -> Desired:
        return AT_REST


@dataclass(frozen=True)
class Spin:
    """ω^d = rate (rad/s), v^d = 0."""

    rate: float

    def desired(self, t: float) -> Desired:
        return Desired(v=(0.0, 0.0), a=(0.0, 0.0), omega=self.rate, omega_dot=0.0)


@dataclass(frozen=True)
class Circle:
    """The CoM on a circle of ``radius`` (m) run in ``period`` s (negative: clockwise), the load
    turning at ``rate`` (rad/s). Phase 0 at t = 0: v^d = (0, R 2π/P)."""

    radius: float
    period: float
    rate: float = 0.0

    def desired(self, t: float) -> Desired:
        w = 2.0 * math.pi / self.period
        phi = w * t
        c, s = math.cos(phi), math.sin(phi)
        speed = self.radius * w
        return Desired(v=(-speed * s, speed * c), a=(-speed * w * c, -speed * w * s),
                       omega=self.rate, omega_dot=0.0)


@dataclass(frozen=True)
class Table:
    """A piecewise-linear trajectory through rows (t, vcx, vcy, omega) (s, m/s, m/s, rad/s), held
    before the first and after the last row; ``source`` names where it came from."""

    times: tuple[float, ...]
    vcx: tuple[float, ...]
    vcy: tuple[float, ...]
    omega: tuple[float, ...]
    source: str = "<table>"

    def __post_init__(self) -> None:
        n = len(self.times)
        if n == 0 or not (len(self.vcx) == len(self.vcy) == len(self.omega) == n):
            raise ValueError("a table trajectory needs at least one row and equal-length columns")
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ValueError("a table trajectory's times must be strictly increasing")

    def desired(self, t: float) -> Desired:
        times = self.times
        if t <= times[0] or len(times) == 1:
            return Desired(v=(self.vcx[0], self.vcy[0]), a=(0.0, 0.0), omega=self.omega[0], omega_dot=0.0)
        if t >= times[-1]:
            return Desired(v=(self.vcx[-1], self.vcy[-1]), a=(0.0, 0.0), omega=self.omega[-1],
                           omega_dot=0.0)
        k = bisect.bisect_right(times, t) - 1  # times[k] <= t < times[k + 1]
        dt = times[k + 1] - times[k]
        x = (t - times[k]) / dt

        def lerp(col: tuple[float, ...]) -> tuple[float, float]:
            a, b = col[k], col[k + 1]
            return a + (b - a) * x, (b - a) / dt

        vx, ax = lerp(self.vcx)
        vy, ay = lerp(self.vcy)
        w, dw = lerp(self.omega)
        return Desired(v=(vx, vy), a=(ax, ay), omega=w, omega_dot=dw)


def _number(text: str, what: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TrajectoryError(f"{where}: {what} {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise TrajectoryError(f"{where}: {what} is {text.strip()}, not a finite number")
    return value


def _builtin(spec: str) -> Hold | Spin | Circle | None:
    name, _, rest = spec.partition(":")
    args = rest.split(":") if rest else []
    where = f"trajectory {spec!r}"
    if name == "hold":
        if args:
            raise TrajectoryError(f"{where}: hold takes no parameters")
        return Hold()
    if name == "spin":
        if len(args) != 1:
            raise TrajectoryError(f"{where}: expected spin:RATE (rad/s)")
        return Spin(rate=_number(args[0], "RATE", where))
    if name == "circle":
        if len(args) not in (2, 3):
            raise TrajectoryError(f"{where}: expected circle:RADIUS:PERIOD[:RATE] (m, s, rad/s)")
        radius = _number(args[0], "RADIUS", where)
        period = _number(args[1], "PERIOD", where)
        rate = _number(args[2], "RATE", where) if len(args) == 3 else 0.0
        if radius <= 0.0:
            raise TrajectoryError(f"{where}: RADIUS must be positive, got {args[0]} m")
        if period == 0.0:
            raise TrajectoryError(f"{where}: PERIOD must not be 0 s")
        return Circle(radius=radius, period=period, rate=rate)
    return None


def read_trajectory_csv(path: str | Path) -> Table:
    """A CSV trajectory file (module docstring) as a :class:`Table`; :class:`TrajectoryError` on
    any problem."""
    name = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise TrajectoryError(f"cannot read trajectory file {name}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise TrajectoryError(f"{name}:1: not a UTF-8 text file") from None
    columns: dict[str, int] | None = None
    rows: list[tuple[float, float, float, float]] = []
    for line_no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{name}:{line_no}"
        fields = [f.strip() for f in line.split(",")]
        if columns is None:
            names = [f.lower() for f in fields]
            if len(set(names)) != len(names):
                raise TrajectoryError(f"{where}: repeated column in header {line!r}")
            if set(names) != set(CSV_COLUMNS):
                missing = [c for c in CSV_COLUMNS if c not in names]
                extra = [c for c in names if c not in CSV_COLUMNS]
                what = "; ".join(part for part in (
                    f"missing {', '.join(missing)}" if missing else "",
                    f"unexpected {', '.join(repr(e) for e in extra)}" if extra else "") if part)
                raise TrajectoryError(f"{where}: header must name exactly the columns "
                                      f"{','.join(CSV_COLUMNS)} ({what})")
            columns = {c: names.index(c) for c in CSV_COLUMNS}
            continue
        if len(fields) != len(CSV_COLUMNS):
            raise TrajectoryError(f"{where}: {len(fields)} fields, expected {len(CSV_COLUMNS)}")
        t, vx, vy, w = (_number(fields[columns[c]], c, where) for c in CSV_COLUMNS)
        if rows and t <= rows[-1][0]:
            raise TrajectoryError(f"{where}: t = {t:g} s is not after the previous row's {rows[-1][0]:g} s")
        rows.append((t, vx, vy, w))
    if columns is None:
        raise TrajectoryError(f"{name} is empty (expected a header {','.join(CSV_COLUMNS)} and rows)")
    if not rows:
        raise TrajectoryError(f"{name}: no rows after the header")
    times, vcx, vcy, omega = (tuple(col) for col in zip(*rows))
    return Table(times=times, vcx=vcx, vcy=vcy, omega=omega, source=name)


def parse_trajectory(spec: str) -> Hold | Spin | Circle | Table:
    """The trajectory a ``--trajectory`` value names (module docstring): a built-in or a CSV
    file, on rig time. :class:`TrajectoryError` with one line naming the problem otherwise."""
    text = spec.strip()
    if not text:
        raise TrajectoryError(f"empty trajectory (expected {SPEC_HELP})")
    builtin = _builtin(text)
    if builtin is not None:
        return builtin
    path = Path(text)
    if path.suffix.lower() == ".csv" or path.exists():
        return read_trajectory_csv(path)
    raise TrajectoryError(f"unknown trajectory {text!r} (expected {SPEC_HELP})")
