"""The simulated ROSPO platform (hardware/sim/platform.py) and the simulated rig (hardware/sim/rig.py)."""

from __future__ import annotations

import itertools
import math

import pytest

from hardware.forces import K_W, turret_force_world
from hardware.pose_velocity import DEFAULT_WINDOW, planar_pose
from hardware.sim.excitation import Excitation, ExcitationProfile
from hardware.sim.load import LoadParams, LoadState, RigidLoad
from hardware.sim.platform import (
    TURRET_RADIUS_M,
    PlatformPhysics,
    PlatformProfile,
    body_pose,
    platform_params,
)
from hardware.sim.rig import SimRig, SimRigError

AGENTS = (1, 2, 3, 4)


def exact_contact_velocities(truth: dict) -> list[tuple[float, float]]:
    """v_i = v_C + ω Q (p_i - p_C) from a truth message."""
    (vx, vy), w, (px, py) = truth["v_c"], truth["omega"], truth["p_c"]
    return [(vx - w * (cy - py), vy + w * (cx - px)) for cx, cy in truth["contacts"]]


# --- ideal profile ----------------------------------------------------------------------------


def test_ideal_rig_reproduces_the_load_model_bit_for_bit():
    rate = 500.0
    dt = 1.0 / rate
    load = RigidLoad(LoadParams.rospo())
    excitation = Excitation(ExcitationProfile())
    rig = SimRig(AGENTS, "ideal", rate_hz=rate)
    forces_before: list[tuple[float, float]] = []
    yaw_before = 0.0
    for k in range(2001):  # 4 s: spin-up and the start of the Lissajous motion
        t = k * dt
        load.t = t
        forces = excitation.forces(load, t)
        velocities = load.contact_velocities()
        truth = load.truth()
        tick = rig.advance(k, t, None)
        if k:
            # Status rotor speeds and servo angles give back the forces of the last step, at the
            # yaw it started from.
            for w, s, f in zip(tick.status["rotor_hz"], tick.status["servo_rad"], forces_before):
                assert turret_force_world(w, s, yaw_before) == pytest.approx(f, abs=1e-12)
        for i, a in enumerate(AGENTS):
            assert tick.meas[a].f == forces[i]
            assert tick.meas[a].vel == velocities[i]
        assert tick.truth["p_c"] == list(truth.p_c)
        assert tick.truth["theta"] == truth.theta
        assert tick.truth["omega"] == truth.omega
        assert tick.truth["z_c"] == list(truth.z_c)
        forces_before, yaw_before = forces, truth.theta
        load.step(forces, dt)
    assert tick.truth["omega"] > 0.5  # the excitation really spun it up
    assert tick.status["rig"] == "sim" and tick.status["armed"] is True


def test_ideal_actuators_push_at_once_without_friction():
    # Two turrets either side of the CoM, both pushing along body x: a pure force.
    physics = PlatformPhysics(turret_offsets=[(0.4, 0.0), (-0.4, 0.0)], profile="ideal")
    w = 50.0
    for _ in range(500):
        physics.step(0.002, [w, w], [0.0, 0.0])
    vx, vy, omega = physics.velocity
    assert vx == pytest.approx(2 * K_W * w * w / physics.params.mass * 1.0, rel=1e-12)
    assert vy == 0.0 and omega == 0.0
    assert physics.rotor_hz == [w, w]


def test_ideal_profile_keeps_a_coasting_platform_going():
    physics = PlatformPhysics(profile="ideal")
    physics.load.state = LoadState(v_c=(0.3, 0.0), omega=1.0)
    for _ in range(500):
        physics.step(0.002)
    vx, vy, omega = physics.velocity
    assert math.hypot(vx, vy) == pytest.approx(0.3, rel=1e-12)
    assert omega == pytest.approx(1.0, rel=1e-12)


# --- rospo physics -----------------------------------------------------------------------------


def test_friction_decelerates_translation_and_rotation():
    physics = PlatformPhysics(profile="rospo")
    physics.load.state = LoadState(v_c=(0.3, 0.0), omega=1.0)
    friction = physics.profile.friction
    m, J = physics.params.mass, physics.params.inertia
    physics.step(0.001)
    vx, _, omega = physics.velocity
    # Initial deceleration: (β v + K) / m and (b ω + K_ω) / J (tanh saturated at these speeds).
    assert (0.3 - vx) / 0.001 == pytest.approx((friction.viscous * 0.3 + friction.coulomb) / m, rel=0.01)
    assert (1.0 - omega) / 0.001 == pytest.approx(
        (friction.rot_viscous * 1.0 + friction.rot_coulomb) / J, rel=0.01)
    assert friction.rot_viscous == 0.2243  # the thesis's identified value
    speeds, rates = [], []
    for _ in range(1000):
        physics.step(0.002)
        vx, vy, omega = physics.velocity
        speeds.append(math.hypot(vx, vy))
        rates.append(omega)
    assert all(b <= a for a, b in itertools.pairwise(speeds))
    assert all(b <= a for a, b in itertools.pairwise(rates))
    assert speeds[-1] < 0.1 and rates[-1] < 0.5


def test_rotor_speed_follows_its_command_to_first_order():
    physics = PlatformPhysics(profile="rospo")
    tau = physics.profile.rotor_time_constant_s
    assert 0.05 <= tau <= 0.1
    cmd = [50.0] * 4
    steps = round(tau / 0.001)
    for _ in range(steps):
        physics.step(0.001, cmd, [0.0] * 4)
    assert physics.rotor_hz[0] == pytest.approx(50.0 * (1 - math.exp(-1.0)), rel=1e-9)
    # The force lags the command too.
    assert math.hypot(*physics.forces[0]) < 0.5 * K_W * 50.0 ** 2
    for _ in range(1000):
        physics.step(0.001)
    assert physics.rotor_hz[0] == pytest.approx(50.0, rel=1e-6)


def test_actuator_commands_are_limited():
    physics = PlatformPhysics(profile="rospo")
    physics.command([200.0, 5.0, 0.0, -40.0], [3.0, -3.0, 0.2, 0.0])
    assert physics.rotor_cmd_hz == [90.0, 16.0, 0.0, -40.0]
    assert physics.servo_cmd_rad == pytest.approx([math.pi / 2, -math.pi / 2, 0.2, 0.0])


def test_servo_slews_at_a_bounded_rate():
    physics = PlatformPhysics(profile="rospo")
    rate = physics.profile.servo_rate_rad_s
    for _ in range(100):
        physics.step(0.001, [20.0] * 4, [math.pi / 2] * 4)
    assert physics.servo_rad[0] == pytest.approx(rate * 0.1, rel=1e-9)
    for _ in range(300):
        physics.step(0.001)
    assert physics.servo_rad[0] == pytest.approx(math.pi / 2)


def test_stopped_rotors_spin_down():
    physics = PlatformPhysics(profile="rospo")
    for _ in range(300):
        physics.step(0.002, [60.0] * 4, [0.0] * 4)
    physics.stop_rotors()
    for _ in range(300):
        physics.step(0.002)
    assert max(abs(w) for w in physics.rotor_hz) < 0.1


def test_mocap_poses_are_exact_without_noise_and_noisy_with():
    physics = PlatformPhysics(profile="rospo", seed=5)
    physics.load.state = LoadState(p_c=(1.0, 2.0), theta=0.5)
    physics.servo_rad = [0.1, 0.2, 0.3, 0.4]
    exact = physics.turret_poses(noise=False)
    assert (exact.platform.x, exact.platform.y, exact.platform.yaw) == (1.0, 2.0, 0.5)
    for pose, p, s in zip(exact.turrets, physics.load.contact_positions(), physics.servo_rad):
        assert (pose.x, pose.y) == p
        assert pose.yaw == pytest.approx(0.5 + s)
    dx, dyaw = [], []
    for _ in range(2000):
        seen = physics.turret_poses()
        dx.append(seen.turrets[0].x - exact.turrets[0].x)
        dyaw.append(seen.platform.yaw - exact.platform.yaw)
    rms = math.sqrt(sum(d * d for d in dx) / len(dx))
    rms_yaw = math.sqrt(sum(d * d for d in dyaw) / len(dyaw))
    assert rms == pytest.approx(physics.profile.mocap_position_noise_m, rel=0.1)
    assert rms_yaw == pytest.approx(physics.profile.mocap_yaw_noise_rad, rel=0.1)


def test_body_pose_round_trips_through_the_mocap_floor_mapping():
    from hardware.pose_velocity import PlanarPose

    pose = PlanarPose(0.3, -0.2, 2.5)
    back = planar_pose(body_pose(pose), "z")
    assert (back.x, back.y) == (0.3, -0.2)
    assert back.yaw == pytest.approx(2.5)


def test_other_agent_counts_sit_on_a_circle():
    params = platform_params(3)
    assert params.n == 3
    for x, y in params.contacts:
        assert math.hypot(x, y) == pytest.approx(TURRET_RADIUS_M)
    assert params.mass == LoadParams.rospo().mass
    assert platform_params(4) == LoadParams.rospo()
    rig = SimRig((1, 2, 3), "rospo", rate_hz=200)
    for k in range(100):
        tick = rig.advance(k, k / 200, None)
    assert sorted(tick.meas) == [1, 2, 3]
    with pytest.raises(ValueError):
        platform_params(1)


# --- rospo rig: sensing ------------------------------------------------------------------------


def test_rospo_contact_velocities_come_from_mocap_with_the_expected_noise():
    # 480 Hz ticks: every mocap frame (120 Hz) falls on a tick, so the exact velocity at the time
    # each estimate refers to is in the truth of that tick.
    rate = 480.0
    rig = SimRig(AGENTS, "rospo", rate_hz=rate, seed=2)
    profile = rig.profile
    truths: dict[int, dict] = {}
    errors: list[float] = []
    lags: list[float] = []
    for k in range(round(5.0 * rate)):
        t = k / rate
        tick = rig.advance(k, t, None)
        truths[k] = tick.truth
        if k < rate:  # leave out the first second (spin-up, filters filling)
            continue
        for i, a in enumerate(AGENTS):
            t_ref = rig.velocity_times[a]
            k_ref = round(t_ref * rate)
            assert abs(k_ref / rate - t_ref) < 1e-9
            exact = exact_contact_velocities(truths[k_ref])[i]
            vel = tick.meas[a].vel
            errors += [vel[0] - exact[0], vel[1] - exact[1]]
            lags.append(t - t_ref)
    n = DEFAULT_WINDOW
    h = 1.0 / profile.mocap_rate_hz
    expected = profile.mocap_position_noise_m / h * math.sqrt(12.0 / (n * (n * n - 1)))
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    mean = sum(errors) / len(errors)
    assert 0.8 * expected < rms < 1.2 * expected  # ~4.6 mm/s for 0.3 mm at 120 Hz, 9 frames
    assert abs(mean) < 0.2 * expected
    # The estimate refers to the middle of the window, seen after the mocap latency.
    lag_min = (n - 1) / 2 * h + profile.mocap_latency_s
    assert min(lags) >= lag_min - 1e-9
    assert max(lags) <= lag_min + h + 1e-9
    assert rig.tracker.resets.total() == 0


def test_rospo_motor_data_is_sampled_and_held():
    rate = 500.0
    rig = SimRig(AGENTS, "rospo", rate_hz=rate)
    changes = []
    previous = None
    for k in range(500):
        tick = rig.advance(k, k / rate, None)
        rotor = tick.status["rotor_hz"]
        if rotor != previous:
            changes.append(k)
        previous = rotor
    step = round(rate / rig.profile.motor_data_rate_hz)
    assert len(changes) > 50
    assert all(k % step == 0 for k in changes)


def test_rospo_measured_force_comes_from_measured_rotor_and_servo():
    rig = SimRig(AGENTS, "rospo", rate_hz=500)
    for k in range(1500):
        tick = rig.advance(k, k / 500, None)
    yaw = rig._yaw_meas  # the latest mocap yaw, what the real rig would use
    assert abs(yaw - rig.physics.pose[2]) < 0.05
    for i, a in enumerate(AGENTS):
        w, s = tick.status["rotor_hz"][i], tick.status["servo_rad"][i]
        assert tick.meas[a].f == turret_force_world(w, s, yaw)


# --- closed loop and stop ------------------------------------------------------------------------


def test_ideal_closed_loop_applies_the_commands_exactly():
    rig = SimRig(AGENTS, "ideal", rate_hz=500)
    commands = {1: (0.5, -0.25), 3: (-1.0, 2.0)}
    for k in range(10):
        tick = rig.advance(k, k / 500, commands)
    assert tick.meas[1].f == (0.5, -0.25)
    assert tick.meas[3].f == (-1.0, 2.0)
    assert tick.meas[2].f == (0.0, 0.0)  # no command yet: no force


def test_rospo_closed_loop_forces_settle_on_the_commands():
    """The turrets' measured forces have the commands' net force and torque about the contacts'
    centroid (each turret's own may differ by the allocation's internal squeeze, which keeps it
    clear of its rotor's idle: hardware/allocation.py), with no turret limited."""
    rig = SimRig(AGENTS, "rospo", rate_hz=500)
    commands = {a: (0.8, 0.4) for a in AGENTS}
    for k in range(500):
        tick = rig.advance(k, k / 500, commands)
    forces = [tick.meas[a].f for a in AGENTS]
    contacts = tick.truth["contacts"]
    gx = sum(c[0] for c in contacts) / len(contacts)
    gy = sum(c[1] for c in contacts) / len(contacts)

    def wrench(fs):
        return (sum(f[0] for f in fs), sum(f[1] for f in fs),
                sum((c[0] - gx) * f[1] - (c[1] - gy) * f[0] for c, f in zip(contacts, fs)))

    assert wrench(forces) == pytest.approx(wrench([commands[a] for a in AGENTS]), abs=0.06)
    assert tick.status["limited"] == [None] * 4


async def test_stop_removes_the_forces_and_is_idempotent():
    async with SimRig(AGENTS, "ideal", rate_hz=500) as rig:
        for k in range(1000):
            await rig.tick(k, k / 500, None)
        await rig.stop("test stop")
        await rig.stop("again")
        tick = await rig.tick(1000, 2.0, None)
        assert all(m.f == (0.0, 0.0) for m in tick.meas.values())
    assert rig.stop_reasons == [(1.998, "test stop")]


async def test_rospo_stop_spins_the_rotors_down():
    async with SimRig(AGENTS, "rospo", rate_hz=500) as rig:
        for k in range(500):
            await rig.tick(k, k / 500, None)
        await rig.stop("test")
        for k in range(500, 1000):
            tick = await rig.tick(k, k / 500, None)
    assert max(abs(w) for w in tick.status["rotor_hz"]) < 0.5
    assert all(math.hypot(*m.f) < 1e-3 for m in tick.meas.values())


def test_battery_drains_slowly():
    rig = SimRig(AGENTS, "rospo", rate_hz=500)
    first = rig.advance(0, 0.0, None).status["battery_v"]
    for k in range(1, 2500):
        last = rig.advance(k, k / 500, None).status["battery_v"]
    assert 16.0 < last < first


@pytest.mark.parametrize("kwargs, match", [
    ({"agents": (1,)}, "at least 2"),
    ({"agents": (1, 1, 2)}, "distinct"),
    ({"profile": "perfect"}, "unknown simulation profile"),
    ({"rate_hz": 0.0}, "tick rate"),
])
def test_bad_settings_are_refused(kwargs, match):
    args = {"agents": AGENTS, "profile": "ideal", "rate_hz": 500.0, **kwargs}
    agents = args.pop("agents")
    with pytest.raises(SimRigError, match=match):
        SimRig(agents, **args)


def test_profiles_by_name():
    assert PlatformProfile.named("ideal").friction is None
    assert PlatformProfile.named("rospo").mocap_rate_hz == 120.0
    with pytest.raises(ValueError):
        PlatformProfile.named("nope")
