"""Turret thrust law and its inverse (hardware/forces.py)."""

from __future__ import annotations

import math
import random

import pytest

from hardware.forces import (
    K_W,
    LIMIT_MAX_THRUST,
    LIMIT_MIN_THRUST,
    LIMIT_SERVO_RANGE,
    ThrustModel,
    rotate,
    turret_command,
    turret_commands,
    turret_force_body,
    turret_force_world,
    turret_forces_world,
)

ROSPO = ThrustModel(reversible=True)


def close(a: tuple[float, float], b: tuple[float, float], tol: float = 1e-12) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= tol * max(1.0, math.hypot(*b))


def test_thrust_is_k_w_times_speed_squared():
    assert K_W == 6.5e-4
    for w in (16.0, 40.0, 63.2, 90.0):
        fx, fy = turret_force_body(w, 0.0)
        assert fx == pytest.approx(6.5e-4 * w * w, rel=1e-15)
        assert fy == 0.0
    # The docs/tk3.md figure: about 5 N per rotor at 90 Hz.
    assert ROSPO.max_thrust_n == pytest.approx(5.265)
    assert ROSPO.min_thrust_n == pytest.approx(0.1664)


def test_servo_angle_sets_the_direction_in_the_body_frame():
    f = turret_force_body(50.0, math.pi / 2)
    assert f[0] == pytest.approx(0.0, abs=1e-15)
    assert f[1] == pytest.approx(K_W * 2500.0)
    fx, fy = turret_force_body(50.0, -0.4)
    assert math.atan2(fy, fx) == pytest.approx(-0.4)


def test_yaw_rotates_the_body_force_to_the_world():
    # The platform turned by +90°: a force along body x points along world y.
    fx, fy = turret_force_world(40.0, 0.0, math.pi / 2)
    assert fx == pytest.approx(0.0, abs=1e-15)
    assert fy == pytest.approx(K_W * 1600.0)
    rng = random.Random(3)
    for _ in range(100):
        w, s, psi = rng.uniform(-90, 90), rng.uniform(-1.6, 1.6), rng.uniform(-7, 7)
        assert close(turret_force_world(w, s, psi), rotate(turret_force_body(w, s), psi))


def test_reversed_rotor_pushes_backwards():
    ahead = turret_force_body(30.0, 0.7)
    back = turret_force_body(-30.0, 0.7)
    assert close(back, (-ahead[0], -ahead[1]))


def test_forces_of_all_turrets_and_length_check():
    forces = turret_forces_world([20.0, 30.0], [0.0, 0.5], 0.1)
    assert close(forces[1], turret_force_world(30.0, 0.5, 0.1))
    with pytest.raises(ValueError):
        turret_forces_world([20.0], [0.0, 0.5], 0.1)


def test_inverse_round_trip_within_limits():
    rng = random.Random(7)
    for _ in range(2000):
        mag = rng.uniform(ROSPO.min_thrust_n, ROSPO.max_thrust_n)
        a = rng.uniform(-math.pi, math.pi)
        f = (mag * math.cos(a), mag * math.sin(a))
        psi = rng.uniform(-10.0, 10.0)
        cmd = turret_command(f, psi, ROSPO, rng.uniform(-1.5, 1.5))
        assert cmd.limited is None
        assert ROSPO.speed_min_hz - 1e-9 <= abs(cmd.rotor_hz) <= ROSPO.speed_max_hz + 1e-9
        assert -math.pi / 2 <= cmd.servo_rad <= math.pi / 2
        assert close(turret_force_world(cmd.rotor_hz, cmd.servo_rad, psi), f)
        assert close(cmd.force, f)


def test_unlimited_model_reaches_any_force_forwards():
    model = ThrustModel.unlimited()
    rng = random.Random(11)
    for mag in (1e-9, 1e-3, 0.05, 3.0, 40.0, 1e3):
        a = rng.uniform(-math.pi, math.pi)
        f = (mag * math.cos(a), mag * math.sin(a))
        cmd = turret_command(f, 0.3, model)
        assert cmd.limited is None
        assert cmd.rotor_hz >= 0.0
        assert close(turret_force_world(cmd.rotor_hz, cmd.servo_rad, 0.3), f, 1e-12)


def test_above_max_thrust_runs_at_max_speed_in_the_right_direction():
    f = (0.0, 20.0)  # far above 5.3 N
    cmd = turret_command(f, 0.0, ROSPO)
    assert cmd.limited == LIMIT_MAX_THRUST
    assert abs(cmd.rotor_hz) == ROSPO.speed_max_hz
    assert math.hypot(*cmd.force) == pytest.approx(ROSPO.max_thrust_n)
    assert math.atan2(cmd.force[1], cmd.force[0]) == pytest.approx(math.pi / 2)


def test_below_min_thrust_idles_at_min_speed_in_the_right_direction():
    f = (0.05 * math.cos(2.0), 0.05 * math.sin(2.0))
    cmd = turret_command(f, 0.0, ROSPO)
    assert cmd.limited == LIMIT_MIN_THRUST
    assert abs(cmd.rotor_hz) == ROSPO.speed_min_hz
    assert math.hypot(*cmd.force) == pytest.approx(ROSPO.min_thrust_n)  # more than asked
    assert math.atan2(cmd.force[1], cmd.force[0]) == pytest.approx(2.0)


def test_zero_request_keeps_the_servo_still():
    cmd = turret_command((0.0, 0.0), 1.0, ROSPO, servo_now_rad=0.6)
    assert cmd.servo_rad == 0.6
    assert cmd.rotor_hz == ROSPO.speed_min_hz
    assert cmd.limited == LIMIT_MIN_THRUST
    exact = turret_command((0.0, 0.0), 1.0, ThrustModel.unlimited(), servo_now_rad=0.6)
    assert exact.rotor_hz == 0.0 and exact.force == (0.0, 0.0) and exact.limited is None


def test_reversible_rotor_covers_the_back_half_plane():
    f = (-2.0, 0.1)  # behind the turret: servo range ±90° only reaches it reversed
    cmd = turret_command(f, 0.0, ROSPO)
    assert cmd.rotor_hz < 0
    assert abs(cmd.servo_rad) <= math.pi / 2
    assert close(cmd.force, f)


def test_equivalent_solutions_prefer_the_current_servo_angle():
    f = (0.0, 1.0)  # body +y: servo +90° forwards or -90° reversed
    near_plus = turret_command(f, 0.0, ROSPO, servo_now_rad=1.4)
    near_minus = turret_command(f, 0.0, ROSPO, servo_now_rad=-1.4)
    assert near_plus.servo_rad == pytest.approx(math.pi / 2) and near_plus.rotor_hz > 0
    assert near_minus.servo_rad == pytest.approx(-math.pi / 2) and near_minus.rotor_hz < 0
    assert close(near_plus.force, f) and close(near_minus.force, f)


def test_unreachable_direction_gets_the_component_along_the_servo_end():
    model = ThrustModel(reversible=False)
    # Body direction 120°, 2 N: the +90° end gives 2 cos 30° along +y.
    f = (2.0 * math.cos(math.radians(120)), 2.0 * math.sin(math.radians(120)))
    cmd = turret_command(f, 0.0, model)
    assert cmd.limited == LIMIT_SERVO_RANGE
    assert cmd.servo_rad == pytest.approx(math.pi / 2)
    assert cmd.rotor_hz > 0
    assert math.hypot(*cmd.force) == pytest.approx(2.0 * math.cos(math.radians(30)))
    # Straight behind: nothing useful, the rotor idles.
    behind = turret_command((-1.0, 0.0), 0.0, model)
    assert behind.limited == LIMIT_SERVO_RANGE
    assert behind.rotor_hz == model.speed_min_hz


def test_commands_for_several_turrets():
    cmds = turret_commands([(1.0, 0.0), (0.0, -1.0)], 0.0, ROSPO, [0.0, 0.0])
    assert [round(c.servo_rad, 9) for c in cmds] == [0.0, round(-math.pi / 2, 9)]
    with pytest.raises(ValueError):
        turret_commands([(1.0, 0.0)], 0.0, ROSPO, [0.0, 0.0])


def test_speed_clamping_follows_the_esc_rules():
    assert ROSPO.clamp_speed(0.0) == 0.0  # stopped stays stopped
    assert ROSPO.clamp_speed(5.0) == 16.0
    assert ROSPO.clamp_speed(200.0) == 90.0
    assert ROSPO.clamp_speed(-50.0) == -50.0
    assert ThrustModel().clamp_speed(-50.0) == 16.0  # not reversible by default
    assert ROSPO.clamp_servo(3.0) == pytest.approx(math.pi / 2)
    unlimited = ThrustModel.unlimited()
    assert unlimited.clamp_speed(-500.0) == -500.0 and unlimited.clamp_speed(0.01) == 0.01
    assert unlimited.clamp_servo(7.0) == 7.0


@pytest.mark.parametrize("kwargs", [
    {"k_w": 0.0}, {"k_w": math.nan}, {"speed_min_hz": 50.0, "speed_max_hz": 20.0},
    {"speed_min_hz": -1.0}, {"servo_min_rad": 1.0, "servo_max_rad": -1.0}, {"servo_max_rad": 4.0},
])
def test_bad_models_are_refused(kwargs):
    with pytest.raises(ValueError):
        ThrustModel(**kwargs)
