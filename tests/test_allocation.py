"""Force allocation within the turrets' reach (hardware/allocation.py) on the ROSPO thrust model
(hardware/forces.py), reversible and not: outputs never beyond the limits, the wrench kept where
it can be, saturation reported where it cannot, reachable requests untouched."""

from __future__ import annotations

import math
import random

import pytest

from hardware.allocation import allocate
from hardware.forces import ThrustModel, turret_command
from hardware.sim.load import LoadParams, Vec2

ONE_WAY = ThrustModel()  # ROSPO: 16-90 Hz, servo ±90°, rotor forwards only
REVERSIBLE = ThrustModel(reversible=True)
F_MAX = ONE_WAY.max_thrust_n  # k_w · 90² ≈ 5.27 N


def within_limits(g: Vec2, model: ThrustModel, direction: float) -> bool:
    """g reachable by a turret whose servo neutral points along ``direction`` (world, rad):
    |g| ≤ f_max and, on a one-way rotor, no component against neutral (servo ±90°)."""
    if math.hypot(*g) > model.max_thrust_n * (1.0 + 1e-12):
        return False
    along = g[0] * math.cos(direction) + g[1] * math.sin(direction)
    return model.reversible or along >= -1e-12 * model.max_thrust_n


def wrench(forces: list[Vec2] | tuple[Vec2, ...], positions: list[Vec2]) -> tuple[float, float, float]:
    n = len(positions)
    cx = sum(p[0] for p in positions) / n
    cy = sum(p[1] for p in positions) / n
    fx = sum(f[0] for f in forces)
    fy = sum(f[1] for f in forces)
    tau = sum((p[0] - cx) * f[1] - (p[1] - cy) * f[0] for p, f in zip(positions, forces))
    return fx, fy, tau


def placed(params: LoadParams, yaw: float, at: Vec2 = (0.3, -1.2)) -> list[Vec2]:
    c, s = math.cos(yaw), math.sin(yaw)
    return [(at[0] + c * r[0] - s * r[1], at[1] + s * r[0] + c * r[1]) for r in params.contacts]


def internal(rng: random.Random, positions: list[Vec2]) -> list[Vec2]:
    """A random set of internal forces: zero net force, zero moment."""
    n = len(positions)
    cx = sum(p[0] for p in positions) / n
    cy = sum(p[1] for p in positions) / n
    arms = [(p[0] - cx, p[1] - cy) for p in positions]
    spread = sum(a[0] ** 2 + a[1] ** 2 for a in arms)
    d = [(rng.gauss(0, 1), rng.gauss(0, 1)) for _ in range(n)]
    ex = sum(v[0] for v in d) / n
    ey = sum(v[1] for v in d) / n
    et = sum(a[0] * v[1] - a[1] * v[0] for a, v in zip(arms, d)) / spread
    return [(v[0] - ex + et * a[1], v[1] - ey - et * a[0]) for v, a in zip(d, arms)]


@pytest.mark.parametrize("model", [ONE_WAY, REVERSIBLE], ids=["one-way", "reversible"])
def test_random_feasible_requests_are_made_reachable_with_the_same_wrench(model: ThrustModel) -> None:
    rng = random.Random(13)
    moved = 0
    for case in range(150):
        n = rng.choice([3, 4, 4, 5, 8])
        params = LoadParams.rospo() if n == 4 and case % 2 else LoadParams.random(case, n)
        yaw = rng.uniform(-math.pi, math.pi)
        positions = placed(params, yaw)
        # A reachable set of forces, then internal forces that take some out of reach.
        reach = []
        for _ in range(n):
            a = yaw + rng.uniform(-0.95, 0.95) * math.pi / 2
            if model.reversible and rng.random() < 0.5:
                a += math.pi
            r = rng.uniform(0.0, 0.95) * F_MAX
            reach.append((r * math.cos(a), r * math.sin(a)))
        k = rng.uniform(0.5, 6.0)
        desired = [(g[0] + k * d[0], g[1] + k * d[1]) for g, d in zip(reach, internal(rng, positions))]
        if all(within_limits(f, model, yaw) for f in desired):
            continue
        moved += 1
        result = allocate(desired, positions, yaw, model)
        assert not result.saturated
        assert all(within_limits(g, model, yaw) for g in result.forces)
        got, want = wrench(result.forces, positions), wrench(desired, positions)
        assert max(abs(a - b) for a, b in zip(got, want)) <= 1e-6
        assert max(abs(e) for e in result.wrench_error) <= 1e-6
        # The turret can push so (to rounding on the servo's ends; the idle speed aside).
        for g in result.forces:
            cmd = turret_command(g, yaw, model)
            if math.hypot(*g) >= model.min_thrust_n:
                assert cmd.force == pytest.approx(g, abs=1e-9)
    assert moved > 75


@pytest.mark.parametrize("model", [ONE_WAY, REVERSIBLE], ids=["one-way", "reversible"])
def test_infeasible_requests_stay_within_limits_and_report_saturation(model: ThrustModel) -> None:
    rng = random.Random(4)
    positions = placed(LoadParams.rospo(), 0.4)
    for _ in range(60):
        # More net force than the turrets have together, in a random direction, or a torque
        # beyond them.
        a = rng.uniform(-math.pi, math.pi)
        big = rng.uniform(4.2, 8.0) * F_MAX
        if rng.random() < 0.5:
            desired = [(big / 4 * math.cos(a), big / 4 * math.sin(a))] * 4
        else:
            cx = sum(p[0] for p in positions) / 4
            cy = sum(p[1] for p in positions) / 4
            desired = [(-(p[1] - cy) * big, (p[0] - cx) * big) for p in positions]
        result = allocate(desired, positions, 0.4, model)
        assert result.saturated
        assert all(within_limits(g, model, 0.4) for g in result.forces)
        assert max(abs(e) for e in result.wrench_error) > 1e-3
        got, want = wrench(result.forces, positions), wrench(desired, positions)
        assert result.wrench_error == pytest.approx(tuple(w - g for w, g in zip(want, got)), abs=1e-9)


def test_a_one_way_team_cannot_pull_backwards() -> None:
    """Every ROSPO turret (no offsets) pushes along positive body x: a net force along −x is out
    of reach; the compromise pushes sideways (or not at all), never backwards."""
    positions = placed(LoadParams.rospo(), 0.0)
    desired = [(-1.0, 0.3)] * 4
    result = allocate(desired, positions, 0.0, ONE_WAY)
    assert result.saturated
    assert all(g[0] >= -1e-12 for g in result.forces)
    assert sum(g[1] for g in result.forces) == pytest.approx(1.2, abs=1e-4)
    assert result.wrench_error[0] == pytest.approx(-4.0, abs=1e-4)


@pytest.mark.parametrize("model", [ONE_WAY, ThrustModel.unlimited()], ids=["one-way", "unlimited"])
def test_reachable_requests_are_returned_unchanged(model: ThrustModel) -> None:
    """ROSPO's one-way turrets all push along body +x: no squeeze reaches every one of them, so
    the minimum thrust is left to the turret (as without it) and reachable requests pass."""
    rng = random.Random(9)
    positions = placed(LoadParams.rospo(), 1.1)
    for _ in range(50):
        desired = []
        for _ in range(4):
            a = 1.1 + rng.uniform(-1.0, 1.0) * math.pi / 2
            r = rng.uniform(0.0, 1.0) * F_MAX
            desired.append((r * math.cos(a), r * math.sin(a)))
        result = allocate(desired, positions, 1.1, model)
        assert result.forces == tuple(desired)
        assert not result.saturated and result.wrench_error == (0.0, 0.0, 0.0)


def squeeze_sides(positions: list[Vec2], yaw: float) -> list[float]:
    """+1 where the inward squeeze p̄ − p_i has a component along body +x (a reversible ROSPO
    turret's servo neutral), else −1."""
    n = len(positions)
    cx = sum(p[0] for p in positions) / n
    cy = sum(p[1] for p in positions) / n
    return [1.0 if (cx - p[0]) * math.cos(yaw) + (cy - p[1]) * math.sin(yaw) >= 0.0 else -1.0
            for p in positions]


def test_firm_requests_are_returned_unchanged() -> None:
    """Reversible turrets: requests at least 1.25 f_min along the squeeze's side of neutral (the
    firm pieces) are returned as they are."""
    rng = random.Random(9)
    yaw = 1.1
    positions = placed(LoadParams.rospo(), yaw)
    low = 1.25 * REVERSIBLE.min_thrust_n
    ex, ey = math.cos(yaw), math.sin(yaw)
    for _ in range(50):
        desired = []
        for side in squeeze_sides(positions, yaw):
            along = low + rng.uniform(0.0, 2.0)
            across = rng.uniform(-2.0, 2.0)
            desired.append((side * along * ex - across * ey, side * along * ey + across * ex))
        result = allocate(desired, positions, yaw, REVERSIBLE)
        assert result.forces == tuple(desired)
        assert not result.saturated and result.wrench_error == (0.0, 0.0, 0.0)


def test_small_requests_are_lifted_above_the_minimum_thrust_on_a_fixed_side() -> None:
    """The closed loop's case (docs/control.md): a circle asks for a few tenths of a newton per
    turret, under f_min ≈ 0.17 N for many of them and in directions that wander. The allocation
    adds internal forces (same net force and moment) so that every turret pushes with at least
    1.25 f_min, the turret delivers it exactly (no min_thrust limit), and each rotor keeps the
    sign of the squeeze's side (never reverses) whatever the request's direction."""
    rng = random.Random(17)
    for case in range(200):
        yaw = rng.uniform(-math.pi, math.pi)
        positions = placed(LoadParams.rospo(), yaw)
        sides = squeeze_sides(positions, yaw)
        desired = [(rng.gauss(0.0, 0.15), rng.gauss(0.0, 0.15)) for _ in range(4)]
        result = allocate(desired, positions, yaw, REVERSIBLE)
        assert not result.saturated
        got, want = wrench(result.forces, positions), wrench(desired, positions)
        assert max(abs(a - b) for a, b in zip(got, want)) <= 1e-6
        for g, side in zip(result.forces, sides):
            assert math.hypot(*g) >= 1.25 * REVERSIBLE.min_thrust_n * (1.0 - 1e-9)
            cmd = turret_command(g, yaw, REVERSIBLE)
            assert cmd.limited is None, (case, g)
            assert cmd.force == pytest.approx(g, abs=1e-9)
            assert math.copysign(1.0, cmd.rotor_hz) == side


def test_the_lift_is_the_least_internal_force() -> None:
    """The closed-form allocation on the firm pieces is the nearest point: no random internal
    force that also keeps every turret firm is smaller."""
    rng = random.Random(23)
    yaw = 0.7
    positions = placed(LoadParams.rospo(), yaw)
    sides = squeeze_sides(positions, yaw)
    low = 1.25 * REVERSIBLE.min_thrust_n
    ex, ey = math.cos(yaw), math.sin(yaw)

    def firm(forces: list[Vec2] | tuple[Vec2, ...]) -> bool:
        return all(side * (g[0] * ex + g[1] * ey) >= low - 1e-9 for g, side in zip(forces, sides))

    for _ in range(20):
        desired = [(rng.gauss(0.0, 0.15), rng.gauss(0.0, 0.15)) for _ in range(4)]
        result = allocate(desired, positions, yaw, REVERSIBLE)
        assert firm(result.forces)
        change = math.sqrt(sum((g[0] - f[0]) ** 2 + (g[1] - f[1]) ** 2
                               for g, f in zip(result.forces, desired)))
        for _ in range(200):
            k = rng.uniform(0.0, 1.0)
            other = [(g[0] + 0.3 * k * d[0], g[1] + 0.3 * k * d[1])
                     for g, d in zip(result.forces, internal(rng, positions))]
            if firm(other):
                size = math.sqrt(sum((g[0] - f[0]) ** 2 + (g[1] - f[1]) ** 2
                                     for g, f in zip(other, desired)))
                assert size >= change - 1e-9


def test_unlimited_returns_any_request_exactly() -> None:
    desired = [(1e3, -2e4), (-7.0, 0.5), (0.0, 0.0), (3.3, 1e5)]
    positions = placed(LoadParams.rospo(), 2.0)
    assert allocate(desired, positions, 2.0, ThrustModel.unlimited()).forces == tuple(desired)


def test_mounting_offsets_and_per_turret_models() -> None:
    """deploy/rig/rospo.toml's turrets push tangentially at neutral (zero_offsets_deg): a request
    against one turret's neutral is moved to the others."""
    rng = random.Random(21)
    params = LoadParams.rospo()
    offsets = [math.radians(d) for d in (65.0, 125.0, -175.0, -120.0)]
    models = [ThrustModel(servo_min_rad=-math.pi / 2, servo_max_rad=math.pi / 2)] * 4
    checked = 0
    for _ in range(80):
        yaw = rng.uniform(-math.pi, math.pi)
        positions = placed(params, yaw)
        reach = []
        for o in offsets:
            a = yaw + o + rng.uniform(-0.9, 0.9) * math.pi / 2
            r = rng.uniform(0.1, 0.9) * F_MAX
            reach.append((r * math.cos(a), r * math.sin(a)))
        desired = [(g[0] + 3 * d[0], g[1] + 3 * d[1]) for g, d in zip(reach, internal(rng, positions))]
        result = allocate(desired, positions, yaw, models, offsets=offsets)
        assert all(within_limits(g, ONE_WAY, yaw + o) for g, o in zip(result.forces, offsets))
        if not result.saturated:
            checked += 1
            got, want = wrench(result.forces, positions), wrench(desired, positions)
            assert max(abs(a - b) for a, b in zip(got, want)) <= 1e-6
    assert checked == 80  # feasible by construction


def test_deterministic_and_validated() -> None:
    positions = placed(LoadParams.rospo(), 0.2)
    desired = [(4.0, 3.0), (-3.0, 1.0), (2.0, -4.5), (-2.0, 0.0)]
    assert allocate(desired, positions, 0.2, ONE_WAY) == allocate(desired, positions, 0.2, ONE_WAY)
    with pytest.raises(ValueError):
        allocate(desired[:3], positions, 0.2, ONE_WAY)
    with pytest.raises(ValueError):
        allocate([(math.nan, 0.0)] * 4, positions, 0.2, ONE_WAY)
    with pytest.raises(ValueError):
        allocate(desired, positions, 0.2, [ONE_WAY] * 3)
    assert allocate([], [], 0.0, ONE_WAY).forces == ()


@pytest.mark.parametrize("lo, hi, reversible", [(-2.5, 2.5, False), (-0.6, 0.6, True), (-0.6, 0.6, False)])
def test_other_servo_ranges_stay_within_reach(lo: float, hi: float, reversible: bool) -> None:
    """Servo ranges whose reachable set is not convex (over 180° one-way, under 180° reversible)
    or narrower than 180°: the result is always reachable."""
    model = ThrustModel(servo_min_rad=lo, servo_max_rad=hi, reversible=reversible)
    rng = random.Random(3)
    positions = placed(LoadParams.rospo(), 0.0)
    for _ in range(40):
        desired = [(rng.gauss(0, 4), rng.gauss(0, 4)) for _ in range(4)]
        result = allocate(desired, positions, 0.0, model)
        for g in result.forces:
            assert math.hypot(*g) <= F_MAX * (1 + 1e-12)
            if math.hypot(*g) > 1e-9:
                a = math.atan2(g[1], g[0])
                ok = lo - 1e-9 <= a <= hi + 1e-9
                if reversible:
                    b = math.remainder(a + math.pi, 2 * math.pi)
                    ok = ok or lo - 1e-9 <= b <= hi + 1e-9
                assert ok, (a, g)

