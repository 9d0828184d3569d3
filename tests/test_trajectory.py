"""Desired trajectories (agents/control/trajectory.py): the built-ins' values and derivatives,
CSV interpolation and holding, and one-line errors for bad specs and
files."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from agents.control.law import Desired
from agents.control.trajectory import (
    Circle,
    Hold,
    Spin,
    Table,
    Trajectory,
    TrajectoryError,
    parse_trajectory,
)


def check_derivatives(traj: Trajectory, times: list[float], h: float = 1e-5, tol: float = 1e-6) -> None:
    """v̇^d and ω̇^d equal the central finite differences of v^d and ω^d."""
    for t in times:
        d = traj.desired(t)
        lo, hi = traj.desired(t - h), traj.desired(t + h)
        assert d.a[0] == pytest.approx((hi.v[0] - lo.v[0]) / (2 * h), abs=tol), t
        assert d.a[1] == pytest.approx((hi.v[1] - lo.v[1]) / (2 * h), abs=tol), t
        assert d.omega_dot == pytest.approx((hi.omega - lo.omega) / (2 * h), abs=tol), t


def test_builtins_parse() -> None:
    assert parse_trajectory("hold") == Hold()
    assert parse_trajectory("spin:0.4") == Spin(rate=0.4)
    assert parse_trajectory("circle:0.5:30") == Circle(radius=0.5, period=30.0, rate=0.0)
    assert parse_trajectory(" circle:0.5:30:-0.3 ") == Circle(radius=0.5, period=30.0, rate=-0.3)


def test_hold_and_spin_values() -> None:
    assert parse_trajectory("hold").desired(12.0) == Desired((0.0, 0.0), (0.0, 0.0), 0.0, 0.0)
    assert parse_trajectory("spin:-0.5").desired(3.0) == Desired((0.0, 0.0), (0.0, 0.0), -0.5, 0.0)


@pytest.mark.parametrize("period", [40.0, -25.0])
def test_circle_values_and_derivatives(period: float) -> None:
    c = Circle(radius=0.4, period=period, rate=0.3)
    w = 2 * math.pi / period
    for t in (0.0, 1.3, 7.7, 33.0):
        d = c.desired(t)
        assert math.hypot(*d.v) == pytest.approx(0.4 * abs(w))
        assert math.hypot(*d.a) == pytest.approx(0.4 * w * w)  # centripetal
        assert d.a[0] * d.v[0] + d.a[1] * d.v[1] == pytest.approx(0.0, abs=1e-15)
        assert (d.omega, d.omega_dot) == (0.3, 0.0)
    # Counter-clockwise for a positive period: the velocity turns at +2π/P.
    v0, v1 = c.desired(0.0).v, c.desired(0.1).v
    assert math.copysign(1.0, v0[0] * v1[1] - v0[1] * v1[0]) == math.copysign(1.0, period)
    # Integrating v^d closes the circle after one period.
    x = y = 0.0
    steps = 20000
    h = abs(period) / steps
    for k in range(steps):
        v = c.desired((k + 0.5) * h).v
        x, y = x + v[0] * h, y + v[1] * h
    assert math.hypot(x, y) < 1e-6
    check_derivatives(c, [0.5, 3.0, 17.0])


def write(tmp_path: Path, text: str, name: str = "traj.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_interpolates_and_holds(tmp_path: Path) -> None:
    path = write(tmp_path, "t,vcx,vcy,omega\n10,0,0,0\n12,0.1,-0.2,0.4\n\n# a comment\n16,0.1,0.2,0.0\n")
    traj = parse_trajectory(str(path))
    assert isinstance(traj, Table)
    d = traj.desired(11.0)
    assert d.v == pytest.approx((0.05, -0.1)) and d.omega == pytest.approx(0.2)
    assert d.a == pytest.approx((0.05, -0.1)) and d.omega_dot == pytest.approx(0.2)
    d = traj.desired(14.0)
    assert d.v == pytest.approx((0.1, 0.0)) and d.omega == pytest.approx(0.2)
    assert d.a == pytest.approx((0.0, 0.1)) and d.omega_dot == pytest.approx(-0.1)
    assert traj.desired(12.0).v == pytest.approx((0.1, -0.2))  # at a row: its values exactly
    # Held before the first and after the last row, with zero derivatives.
    assert traj.desired(3.0) == Desired((0.0, 0.0), (0.0, 0.0), 0.0, 0.0)
    assert traj.desired(16.0) == Desired((0.1, 0.2), (0.0, 0.0), 0.0, 0.0)
    assert traj.desired(1e6) == Desired((0.1, 0.2), (0.0, 0.0), 0.0, 0.0)
    check_derivatives(traj, [10.5, 11.7, 13.0, 15.2, 20.0, 5.0])


def test_csv_columns_in_any_order_and_single_row(tmp_path: Path) -> None:
    traj = parse_trajectory(str(write(tmp_path, " omega , t,vcy,vcx\n0.3,1,0.2,0.1\n0.5,3,0.2,0.1\n")))
    d = traj.desired(2.0)
    assert d.v == pytest.approx((0.1, 0.2)) and d.omega == pytest.approx(0.4)
    assert d.omega_dot == pytest.approx(0.1)
    one = parse_trajectory(str(write(tmp_path, "t,vcx,vcy,omega\n5,0.1,0,0.2\n", "one.csv")))
    assert one.desired(0.0) == one.desired(9.0) == Desired((0.1, 0.0), (0.0, 0.0), 0.2, 0.0)


@pytest.mark.parametrize("text, where, what", [
    ("", "", "empty"),
    ("\n# nothing\n", "", "empty"),
    ("t,vcx,vcy,omega\n", "", "no rows"),
    ("t,vcx,vcy\n1,0,0\n", ":1:", "missing omega"),
    ("t,vcx,vcy,omega,extra\n", ":1:", "unexpected 'extra'"),
    ("t,vcx,vcy,omega,t\n", ":1:", "repeated"),
    ("t,vcx,vcy,omega\n0,0,0,0\n1,0,0\n", ":3:", "3 fields"),
    ("t,vcx,vcy,omega\n0,0,0,0\n1,0,abc,0\n", ":3:", "vcy 'abc' is not a number"),
    ("t,vcx,vcy,omega\n0,0,0,0\n1,0,0,nan\n", ":3:", "omega is nan"),
    ("t,vcx,vcy,omega\n0,0,0,0\ninf,0,0,0\n", ":3:", "t is inf"),
    ("t,vcx,vcy,omega\n0,0,0,0\n\n2,0,0,0\n2,0,0,0\n", ":5:", "not after"),
    ("t,vcx,vcy,omega\n3,0,0,0\n1,0,0,0\n", ":3:", "not after"),
])
def test_bad_csv_names_file_and_line(tmp_path: Path, text: str, where: str, what: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(TrajectoryError) as info:
        parse_trajectory(str(path))
    message = str(info.value)
    assert "\n" not in message
    assert f"{path}{where}" in message
    assert what in message


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="cannot read"):
        parse_trajectory(str(tmp_path / "missing.csv"))
    bad = tmp_path / "bin.csv"
    bad.write_bytes(b"t,vcx,vcy,omega\n\xff\xfe\n")
    with pytest.raises(TrajectoryError, match=r"bin\.csv:1: not a UTF-8"):
        parse_trajectory(str(bad))


@pytest.mark.parametrize("spec, what", [
    ("", "empty"),
    ("spiral:3", "unknown trajectory"),
    ("hold:1", "no parameters"),
    ("spin", "spin:RATE"),
    ("spin:fast", "RATE 'fast' is not a number"),
    ("circle:1", "circle:RADIUS:PERIOD"),
    ("circle:1:2:3:4", "circle:RADIUS:PERIOD"),
    ("circle:0:10", "RADIUS must be positive"),
    ("circle:1:0", "PERIOD must not be 0"),
    ("circle:1:inf", "PERIOD is inf"),
])
def test_bad_specs(spec: str, what: str) -> None:
    with pytest.raises(TrajectoryError) as info:
        parse_trajectory(spec)
    assert what in str(info.value) and "\n" not in str(info.value)
