"""Planar pose extraction and the smoothing differentiator against exact rigid-body motion and
the stationary body of the real 518-frame NatNet session."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hardware.pose_velocity import (
    DEFAULT_WINDOW,
    BodyPose,
    LineFitDifferentiator,
    PlanarPose,
    PlanarVelocityTracker,
    floor_position,
    planar_pose,
    point_velocity,
    predict_rigid,
    yaw_from_quaternion,
)
from hardware.rospo.emulated_motive import z_up_to_y_up
from hardware.rospo.mocap_frames import rigid_body_frame
from hardware.rospo.natnet import FrameOfData, parse_packet

DATA = Path(__file__).parent / "data" / "natnet"  # tests/data/README.md
RATE_HZ = 120.0


def rotation_matrix(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_quaternion(yaw: float, tilt: tuple[float, float] = (0.0, 0.0)) -> tuple[float, ...]:
    """Z-up quaternion: yaw about z after a small roll/pitch (x, y axes)."""
    roll, pitch = tilt
    qz = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    qx = (math.sin(roll / 2), 0.0, 0.0, math.cos(roll / 2))
    qy = (0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2))

    def mul(a, b):
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        )

    return mul(qz, mul(qy, qx))


# --------------------------------------------------------------------------------------------
# Floor plane and yaw
# --------------------------------------------------------------------------------------------


def test_yaw_is_the_floor_heading_of_the_body_x_axis() -> None:
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(500, 4)):
        r = rotation_matrix(q)
        assert yaw_from_quaternion(tuple(q), "z") == pytest.approx(
            math.atan2(r[1, 0], r[0, 0]), abs=1e-12
        )
        # Y-up floor is (X, -Z): heading of the body x axis there
        assert yaw_from_quaternion(tuple(q), "y") == pytest.approx(
            math.atan2(-r[2, 0], r[0, 0]), abs=1e-12
        )
        # q and -q are the same rotation: the yaw cannot see the sign
        assert yaw_from_quaternion(tuple(-q), "z") == yaw_from_quaternion(tuple(q), "z")
        assert yaw_from_quaternion(tuple(-q), "y") == yaw_from_quaternion(tuple(q), "y")


def test_pure_rotations_about_the_up_axis() -> None:
    for angle in np.linspace(-3.1, 3.1, 25):
        s, c = math.sin(angle / 2), math.cos(angle / 2)
        assert yaw_from_quaternion((0.0, 0.0, s, c), "z") == pytest.approx(angle, abs=1e-12)
        assert yaw_from_quaternion((0.0, s, 0.0, c), "y") == pytest.approx(angle, abs=1e-12)
    assert floor_position((1.0, 2.0, 3.0), "z") == (1.0, 2.0)
    assert floor_position((1.0, 2.0, 3.0), "y") == (1.0, -3.0)
    with pytest.raises(ValueError):
        floor_position((0.0, 0.0, 0.0), "x")  # type: ignore[arg-type]


def test_y_up_motive_frame_gives_the_same_planar_pose() -> None:
    m = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # Z-up (x, y, z) -> Y-up (x, z, -y)
    rng = np.random.default_rng(2)
    for _ in range(200):
        yaw = rng.uniform(-math.pi, math.pi)
        tilt = tuple(rng.normal(scale=0.05, size=2))
        q = yaw_quaternion(yaw, tilt)
        p = tuple(rng.uniform(-2, 2, size=3))
        p_y, q_y = z_up_to_y_up(p, q)
        # the converted pose is the same physical pose in Motive's Y-up axes
        assert np.allclose(p_y, m @ np.array(p))
        assert np.allclose(rotation_matrix(q_y), m @ rotation_matrix(q) @ m.T, atol=1e-12)
        pz = planar_pose(BodyPose(p, q), "z")
        py = planar_pose(BodyPose(p_y, q_y), "y")
        assert pz is not None and py is not None
        assert (py.x, py.y) == pytest.approx((pz.x, pz.y), abs=1e-12)
        assert py.yaw == pytest.approx(pz.yaw, abs=1e-9)
        # a small tilt barely moves the heading of a level body
        assert math.remainder(pz.yaw - yaw, 2 * math.pi) == pytest.approx(0.0, abs=0.01)


def test_planar_pose_rejects_stale_and_bad_poses() -> None:
    good = BodyPose((1.0, 2.0, 0.1), (0.0, 0.0, 0.0, 1.0))
    assert planar_pose(good, "z") == PlanarPose(1.0, 2.0, 0.0)
    assert planar_pose(BodyPose(good.position, good.orientation, tracked=False), "z") is None
    assert planar_pose(BodyPose((math.nan, 0.0, 0.0), good.orientation), "z") is None
    assert planar_pose(BodyPose(good.position, (0.0, 0.0, math.inf, 1.0)), "z") is None
    assert planar_pose(BodyPose(good.position, (0.0, 0.0, 0.0, 0.0)), "z") is None
    # unnormalised quaternions are normalised
    assert planar_pose(BodyPose(good.position, (0.0, 0.0, 2.0, 2.0)), "z").yaw == pytest.approx(
        math.pi / 2
    )


def test_point_velocity_is_the_derivative_of_the_attached_point() -> None:
    v, omega, r = (0.2, -0.1), 0.7, (0.3, -0.15)

    def point(t: float) -> np.ndarray:
        yaw = 0.4 + omega * t
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([v[0] * t + c * r[0] - s * r[1], v[1] * t + s * r[0] + c * r[1]])

    for t in (0.0, 0.5, 3.0):
        h = 1e-6
        numeric = (point(t + h) - point(t - h)) / (2 * h)
        assert point_velocity(v[0], v[1], omega, 0.4 + omega * t, r) == pytest.approx(
            tuple(numeric), abs=1e-8
        )


# --------------------------------------------------------------------------------------------
# Exact rigid-body motion
# --------------------------------------------------------------------------------------------

V = (0.12, -0.05)  # m/s
OMEGA = 2.5  # rad/s: 25 rad over the run, through the ±π wrap many times
OFFSET = (0.3, 0.1)  # m, contact point in the body frame


def motion(n: int, rng: np.random.Generator | None = None, jitter_s: float = 0.0):
    """Times and exact planar poses of a body translating at V and rotating at OMEGA."""
    k = np.arange(n)
    t = 400_000.0 + k / RATE_HZ  # a large clock origin like Motive's tick clock
    if rng is not None and jitter_s:
        t = t + rng.uniform(-jitter_s, jitter_s, size=n)
    x = 1.0 + V[0] * (t - t[0])
    y = -0.5 + V[1] * (t - t[0])
    yaw = 0.3 + OMEGA * (t - t[0])
    return t, x, y, yaw


def pose(x: float, y: float, yaw: float, flip: bool = False) -> BodyPose:
    q = np.array(yaw_quaternion(yaw))
    if flip:
        q = -q
    return BodyPose((x, y, 0.05), tuple(q))


def exact_point_velocity(yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    rx, ry = c * OFFSET[0] - s * OFFSET[1], s * OFFSET[0] + c * OFFSET[1]
    return V[0] - OMEGA * ry, V[1] + OMEGA * rx


def test_noise_free_motion_is_recovered_exactly() -> None:
    rng = np.random.default_rng(3)
    t, x, y, yaw = motion(600, rng, jitter_s=1e-4)  # non-uniform times are fitted as they are
    tracker = PlanarVelocityTracker(up_axis="z")
    count = 0
    for k in range(len(t)):
        out = tracker.update(1000 + k, t[k], {7: pose(x[k], y[k], yaw[k])})
        if k < DEFAULT_WINDOW - 1:
            assert out == {}
            continue
        est = out[7]
        count += 1
        assert (est.vx, est.vy) == pytest.approx(V, abs=1e-7)
        assert est.omega == pytest.approx(OMEGA, abs=1e-7)
        assert est.samples == DEFAULT_WINDOW
        # the estimate refers to the window's mean time; pose and yaw are the line there
        true_yaw = 0.3 + OMEGA * (est.t - t[0])
        assert est.yaw == pytest.approx(true_yaw, abs=1e-7)  # unwrapped, continuous
        assert est.lag_s == pytest.approx((DEFAULT_WINDOW - 1) / 2 / RATE_HZ, abs=2e-4)
        assert est.point_velocity(OFFSET) == pytest.approx(exact_point_velocity(true_yaw), abs=1e-6)
    assert count == 600 - DEFAULT_WINDOW + 1
    assert sum(tracker.resets.values()) == 0


def test_noisy_motion_beats_finite_differences() -> None:
    rng = np.random.default_rng(4)
    n, sigma_p, sigma_yaw = 1200, 0.3e-3, 2e-3
    t, x, y, yaw = motion(n)
    xn = x + rng.normal(scale=sigma_p, size=n)
    yn = y + rng.normal(scale=sigma_p, size=n)
    yawn = yaw + rng.normal(scale=sigma_yaw, size=n)
    flips = rng.random(n) < 0.5  # q and -q at random: must change nothing

    tracker = PlanarVelocityTracker(up_axis="z")
    flipped = PlanarVelocityTracker(up_axis="z")
    err_v, err_w, err_p = [], [], []
    for k in range(n):
        out = tracker.update(k, t[k], {1: pose(xn[k], yn[k], yawn[k])})
        out_flipped = flipped.update(k, t[k], {1: pose(xn[k], yn[k], yawn[k], flip=flips[k])})
        assert out.keys() == out_flipped.keys()
        if 1 in out:
            est = out[1]
            assert est.omega == pytest.approx(out_flipped[1].omega, abs=1e-9)
            err_v.append((est.vx - V[0], est.vy - V[1]))
            err_w.append(est.omega - OMEGA)
            true_yaw = 0.3 + OMEGA * (est.t - t[0])
            vp = est.point_velocity(OFFSET)
            exact = exact_point_velocity(true_yaw)
            err_p.append((vp[0] - exact[0], vp[1] - exact[1]))

    # raw finite differences of the same noisy poses, at the midpoint times
    dt = np.diff(t)
    fd_v = np.c_[np.diff(xn), np.diff(yn)] / dt[:, None] - np.array(V)
    fd_w = np.diff(np.unwrap(yawn)) / dt - OMEGA
    px = xn + np.cos(yawn) * OFFSET[0] - np.sin(yawn) * OFFSET[1]
    py = yn + np.sin(yawn) * OFFSET[0] + np.cos(yawn) * OFFSET[1]
    mid_yaw = 0.3 + OMEGA * ((t[:-1] + t[1:]) / 2 - t[0])
    exact_mid = np.array([exact_point_velocity(a) for a in mid_yaw])
    fd_p = np.c_[np.diff(px), np.diff(py)] / dt[:, None] - exact_mid

    def rms(a) -> float:
        return float(np.sqrt(np.mean(np.square(a))))

    smoothed = {"v": rms(err_v), "omega": rms(err_w), "contact": rms(err_p)}
    raw = {"v": rms(fd_v), "omega": rms(fd_w), "contact": rms(fd_p)}
    print(
        f"\nRMS error, line fit N={DEFAULT_WINDOW} vs finite difference: "
        f"v {smoothed['v'] * 1e3:.2f} vs {raw['v'] * 1e3:.2f} mm/s, "
        f"omega {smoothed['omega']:.3f} vs {raw['omega']:.3f} rad/s, "
        f"contact point {smoothed['contact'] * 1e3:.2f} vs {raw['contact'] * 1e3:.2f} mm/s"
    )
    for key in smoothed:
        assert smoothed[key] < raw[key] / 6, key
    # and it is the least-squares slope noise: sigma/h * sqrt(12 / (N (N^2 - 1))) per axis
    h, w = 1 / RATE_HZ, DEFAULT_WINDOW
    theory = sigma_p / h * math.sqrt(12 / (w * (w * w - 1)))
    assert rms(err_v) == pytest.approx(theory, rel=0.3)
    assert rms(err_w) == pytest.approx(sigma_yaw / h * math.sqrt(12 / (w * (w * w - 1))), rel=0.3)


# --------------------------------------------------------------------------------------------
# Resets
# --------------------------------------------------------------------------------------------


def feed(tracker: PlanarVelocityTracker, frames):
    """frames: (frame_number, t, {id: BodyPose}, models_changed) -> outputs per frame."""
    return [tracker.update(n, t, bodies, changed) for n, t, bodies, changed in frames]


def still(x: float = 0.0) -> BodyPose:
    return BodyPose((x, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def test_untracked_body_restarts_only_its_own_filter() -> None:
    tracker = PlanarVelocityTracker()
    frames = []
    for k in range(40):
        body1 = still(0.01 * k)
        if k == 20:
            body1 = BodyPose(body1.position, body1.orientation, tracked=False)
        frames.append((k, k / RATE_HZ, {1: body1, 2: still()}, False))
    outs = feed(tracker, frames)
    has1 = [1 in o for o in outs]
    assert has1[:8] == [False] * 8 and all(has1[8:20])
    # frame 20 untracked: nothing from 20 until the window is full again at 21 + 8 = 29
    assert not any(has1[20:29]) and all(has1[29:])
    assert all(2 in o for o in outs[8:])  # the other body never noticed
    assert tracker.resets == {"untracked": 1}
    assert outs[35][1].vx == pytest.approx(0.01 * RATE_HZ)


@pytest.mark.parametrize(
    ("reason", "mutate"),
    [
        ("frame_gap", lambda n, t, b, c: (n + 1, t, b, c)),  # one frame number skipped
        ("models_changed", lambda n, t, b, c: (n, t, b, True)),
        ("time_not_increasing", lambda n, t, b, c: (n, t - 1.0, b, c)),
        ("absent", lambda n, t, b, c: (n, t, {}, c)),
        ("non_finite", lambda n, t, b, c: (n, t, {1: BodyPose((math.nan, 0, 0), (0, 0, 0, 1))}, c)),
    ],
)
def test_discontinuities_reset(reason: str, mutate) -> None:
    tracker = PlanarVelocityTracker()
    frames = [(k, k / RATE_HZ, {1: still(0.002 * k)}, False) for k in range(30)]
    frames[15] = mutate(*frames[15])
    if reason == "frame_gap":  # the later frames keep counting from the skipped number
        frames[16:] = [(n + 1, t, b, c) for n, t, b, c in frames[16:]]
    outs = feed(tracker, frames)
    assert all(1 in o for o in outs[8:15])
    assert tracker.resets[reason] == 1
    assert sum(tracker.resets.values()) == 1
    first_again = next(k for k in range(16, 30) if 1 in outs[k])
    # the body restarts at frame 15 (if it was usable there) or 16, and needs a full window
    assert first_again in (15 + DEFAULT_WINDOW - 1, 16 + DEFAULT_WINDOW - 1)
    assert outs[-1][1].vx == pytest.approx(0.002 * RATE_HZ, rel=1e-9)


def test_differentiator_arguments_and_min_samples() -> None:
    with pytest.raises(ValueError):
        LineFitDifferentiator(window=1)
    with pytest.raises(ValueError):
        LineFitDifferentiator(window=5, min_samples=6)
    with pytest.raises(ValueError):
        PlanarVelocityTracker(up_axis="x")  # type: ignore[arg-type]
    d = LineFitDifferentiator(window=9, min_samples=3)
    outs = [d.update(k * 0.01, PlanarPose(0.1 * k, 0.0, 0.0)) for k in range(5)]
    assert outs[:2] == [None, None]
    assert [o.samples for o in outs[2:]] == [3, 4, 5]
    assert outs[-1].vx == pytest.approx(10.0)
    # a repeated time restarts the window
    assert d.update(0.04, PlanarPose(0.0, 0.0, 0.0)) is None and len(d) == 1


# --------------------------------------------------------------------------------------------
# The stationary body of the real capture
# --------------------------------------------------------------------------------------------


def test_stationary_capture_speed_distribution() -> None:
    lines = (DATA / "python_natnet/derived/traffic_udp_datagrams.jsonl").read_text().splitlines()
    datagrams = [json.loads(line) for line in lines if line.strip()]
    frames = [
        parse_packet(bytes.fromhex(d["hex"]), (3, 0)) for d in datagrams if d["message_id"] == 7
    ]
    assert len(frames) == 518 and all(isinstance(f, FrameOfData) for f in frames)
    clock_hz = 3312787  # the session's SERVERINFO
    events = [rigid_body_frame(f, clock_hz) for f in frames]

    tracker = PlanarVelocityTracker(up_axis="y")  # Motive's default: the body sits at Y = 1.45 m
    smoothed, omega, contact = [], [], []
    for e in events:
        out = tracker.update(e.frame_number, e.time_s, e.bodies, e.models_changed)
        if 2 in out:
            smoothed.append(out[2].speed)
            omega.append(abs(out[2].omega))
            contact.append(math.hypot(*out[2].point_velocity((0.3, 0.0))))
    assert sum(tracker.resets.values()) == 0 and len(smoothed) == 518 - DEFAULT_WINDOW + 1

    planar = [planar_pose(e.bodies[2], "y") for e in events]
    times = np.array([e.time_s for e in events])
    xy = np.array([(p.x, p.y) for p in planar])
    raw = np.hypot(*(np.diff(xy, axis=0) / np.diff(times)[:, None]).T)
    raw_omega = np.abs(np.diff(np.unwrap([p.yaw for p in planar])) / np.diff(times))

    def stats(a) -> str:
        a = np.asarray(a) * 1e3
        return f"median {np.median(a):.3f} p95 {np.percentile(a, 95):.3f} max {a.max():.3f}"

    print(f"\nstationary planar speed, mm/s: finite difference {stats(raw)}")
    print(f"stationary planar speed, mm/s: line fit N={DEFAULT_WINDOW}  {stats(smoothed)}")
    print(f"yaw rate, mrad/s: finite difference {stats(raw_omega)}; line fit {stats(omega)}")
    print(f"contact point 0.3 m out, mm/s: line fit {stats(contact)}")
    # docs/natnet.md: ~1.2 mm/s median in 3-D; the floor-plane share is a little less
    assert 0.5e-3 < np.median(raw) < 1.5e-3
    assert np.median(smoothed) < np.median(raw) / 6
    assert np.percentile(smoothed, 95) < 0.5e-3
    assert max(smoothed) < max(raw) / 4
    assert np.median(omega) < np.median(raw_omega) / 6


def test_predict_rigid_carries_lagging_fits_to_the_present():
    """A platform turning at 2 rad/s while drifting, and a turret 0.4 m out on it: the line fits
    lag their newest frame by ~33 ms; the prediction at a later tick matches the exact motion
    far better than the fits themselves."""
    omega, v, r = 2.0, (0.15, -0.05), (0.3, 0.25)

    def pose(t: float, offset=(0.0, 0.0)) -> PlanarPose:
        yaw = 0.3 + omega * t
        c, s = math.cos(yaw), math.sin(yaw)
        return PlanarPose(x=0.1 + v[0] * t + c * offset[0] - s * offset[1],
                          y=-0.2 + v[1] * t + s * offset[0] + c * offset[1], yaw=yaw)

    def exact(t: float):
        yaw = 0.3 + omega * t
        p = pose(t, r)
        vel = point_velocity(v[0], v[1], omega, yaw, r)
        return (p.x, p.y), vel, yaw

    body, turret = LineFitDifferentiator(), LineFitDifferentiator()
    for k in range(40):
        t = k / RATE_HZ
        fb, ft = body.update(t, pose(t)), turret.update(t, pose(t, r))
    tick = t + 0.012  # a measurement tick after the newest frame
    (x, y), (vx, vy), yaw = predict_rigid(fb, ft, tick)
    (ex, ey), (evx, evy), eyaw = exact(tick)
    assert yaw == pytest.approx(eyaw, abs=1e-9)
    assert math.hypot(x - ex, y - ey) < 2e-3
    assert math.hypot(vx - evx, vy - evy) < 5e-3
    stale = math.hypot(ft.vx - evx, ft.vy - evy)
    assert stale > 0.05  # what the lagging fit alone would have published
    assert math.hypot(vx - evx, vy - evy) < stale / 10
    # without a point: the platform's origin
    (ox, oy), (ovx, ovy), _ = predict_rigid(fb, None, tick)
    origin = pose(tick)
    assert math.hypot(ox - origin.x, oy - origin.y) < 1e-9
    assert (ovx, ovy) == pytest.approx(v, abs=1e-9)
