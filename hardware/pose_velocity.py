"""Planar poses and velocities from motion-capture rigid bodies, sans-I/O.

Shared by the real rig (poses from OptiTrack NatNet) and the simulated rig (mocap-like noisy
poses): numbers in, numbers out, on the frames' own time base (never packet arrival).

Floor plane (``docs/natnet.md``, "Poses to velocities"). Motive's world is Y-up by default,
Z-up optionally; both map to a right-handed planar frame (x, y) with the yaw ψ counter-clockwise
about the up axis, measured as the heading of the body's x axis:

- Z-up: ``(x, y) = (X, Y)``,  ``ψ = atan2(2(qw qz + qx qy), 1 - 2(qy² + qz²))``
- Y-up: ``(x, y) = (X, -Z)``, ``ψ = atan2(2(qw qy - qx qz), 1 - 2(qy² + qz²))``

(the Y-up pair is the Z-up one seen through the rotation X→X, Y→Z, Z→-Y: a rotation θ about +Y
is a yaw θ). Both yaw formulas are quadratic in q, so the sign ambiguity q ≡ -q of quaternions
cannot flip the yaw; the unwrapping below only has to remove the ±2π jumps of ``atan2``.

Differentiation: a least-squares line through the last N samples (x, y, unwrapped ψ against t).
Its slope is the velocity at the window's mean time t̄, so the estimate lags the newest frame by
(N-1)/2 frame periods; for a uniformly sampled window of white position noise σ its standard
deviation is ``σ/h · sqrt(12 / (N (N² - 1)))`` against ``σ/h · sqrt(2)`` for a finite difference
(h the frame period). On the stationary body of the 518-frame NatNet capture (120 Hz) the planar
finite-difference speed has a median of 0.97 mm/s (Y-up floor; 1.2 mm/s in 3-D) and the N-frame
line fit gives 0.22 (N=5), 0.13 (N=7), 0.093 (N=9), 0.069 (N=11), 0.045 mm/s (N=15).
:data:`DEFAULT_WINDOW` = 9 takes the noise down ~10x (to ~0.1 mm/s, ~0.2 mm/s at p95) for a
33 ms lag at 120 Hz; wider windows buy little more while the lag keeps growing.

Filters restart from scratch on untracked or non-finite poses, frame-number gaps, model changes
and non-increasing times (``PlanarVelocityTracker``).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

log = logging.getLogger(__name__)

UpAxis = Literal["y", "z"]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

DEFAULT_WINDOW = 9
"""Frames per least-squares line (see the module docstring for the numbers behind it)."""

RESET_UNTRACKED = "untracked"
RESET_NON_FINITE = "non_finite"
RESET_FRAME_GAP = "frame_gap"
RESET_MODELS_CHANGED = "models_changed"
RESET_TIME = "time_not_increasing"
RESET_ABSENT = "absent"


@dataclass(frozen=True)
class BodyPose:
    """A rigid body's pose as motion capture reports it: position (m) in the capture's world
    frame, orientation quaternion (qx, qy, qz, qw), and whether tracking was valid."""

    position: Vec3
    orientation: Quat
    tracked: bool = True


@dataclass(frozen=True)
class PlanarPose:
    """Floor-plane pose: x, y (m) and yaw (rad, counter-clockwise about the up axis)."""

    x: float
    y: float
    yaw: float


def _check_up_axis(up_axis: str) -> None:
    if up_axis not in ("y", "z"):
        raise ValueError(f"up axis must be 'y' or 'z', not {up_axis!r}")


def floor_position(position: Vec3, up_axis: UpAxis) -> tuple[float, float]:
    """Floor-plane (x, y) in metres: ``(X, Y)`` for Z-up, ``(X, -Z)`` for Y-up."""
    _check_up_axis(up_axis)
    if up_axis == "z":
        return position[0], position[1]
    return position[0], -position[2]


def yaw_from_quaternion(orientation: Quat, up_axis: UpAxis) -> float:
    """Yaw ψ (rad, in (-π, π]) of the body x axis about the up axis, from (qx, qy, qz, qw).

    Z-up: ``ψ = atan2(2(qw qz + qx qy), 1 - 2(qy² + qz²))`` (docs/natnet.md);
    Y-up: ``ψ = atan2(2(qw qy - qx qz), 1 - 2(qy² + qz²))`` (same heading, floor (X, -Z)).
    The quaternion is normalised first; ``ValueError`` if it is zero or not finite.
    """
    _check_up_axis(up_axis)
    qx, qy, qz, qw = orientation
    norm2 = qx * qx + qy * qy + qz * qz + qw * qw
    if not (math.isfinite(norm2) and norm2 > 0.0):
        raise ValueError(f"not a rotation quaternion: {orientation}")
    s = 2.0 / norm2
    cos_term = 1.0 - s * (qy * qy + qz * qz)
    if up_axis == "z":
        return math.atan2(s * (qw * qz + qx * qy), cos_term)
    return math.atan2(s * (qw * qy - qx * qz), cos_term)


def planar_pose(pose: BodyPose, up_axis: UpAxis) -> PlanarPose | None:
    """The floor-plane pose of a mocap pose, or ``None`` if it is untracked or not finite."""
    if not pose.tracked:
        return None
    values = (*pose.position, *pose.orientation)
    if not all(math.isfinite(v) for v in values):
        return None
    try:
        yaw = yaw_from_quaternion(pose.orientation, up_axis)
    except ValueError:
        return None
    x, y = floor_position(pose.position, up_axis)
    return PlanarPose(x, y, yaw)


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped to [-π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def point_velocity(
    vx: float, vy: float, omega: float, yaw: float, offset: tuple[float, float]
) -> tuple[float, float]:
    """Velocity (m/s, world) of a point rigidly attached to the body at body-frame ``offset``
    r (m): ``v_p = v + ω Q R(ψ) r`` with ``Q = [[0, -1], [1, 0]]`` and R(ψ) the rotation by ψ."""
    c, s = math.cos(yaw), math.sin(yaw)
    rx = c * offset[0] - s * offset[1]
    ry = s * offset[0] + c * offset[1]
    return vx - omega * ry, vy + omega * rx


@dataclass(frozen=True)
class PlanarVelocity:
    """A smoothed planar state of one body.

    ``t`` (s, the frames' time base) is the time the estimate refers to: the mean time of the
    fitted window, ``lag_s`` before the newest frame ``t_latest``. ``x, y, yaw`` (m, m, rad;
    yaw unwrapped, continuous since the last reset) are the fitted line at ``t``; ``vx, vy``
    (m/s, world frame) and ``omega`` (rad/s) its slopes; ``samples`` the frames fitted.
    """

    t: float
    t_latest: float
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    omega: float
    samples: int

    @property
    def lag_s(self) -> float:
        return self.t_latest - self.t

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    def point_velocity(self, offset: tuple[float, float]) -> tuple[float, float]:
        """Velocity (m/s) at time ``t`` of the body point at body-frame ``offset`` (m)."""
        return point_velocity(self.vx, self.vy, self.omega, self.yaw, offset)


def predict_rigid(platform: PlanarVelocity, point: PlanarVelocity | None, t: float
                  ) -> tuple[tuple[float, float], tuple[float, float], float]:
    """Position (m), velocity (m/s) and the platform's yaw (rad) at time ``t`` (s, the frames'
    time base) of ``point``, a body rigidly attached to ``platform`` (the platform's own origin
    when None), from their line fits.

    A fit describes the body ``lag_s`` (~33 ms) before its newest frame; on a platform turning
    at 2 rad/s that is 4° of rotation, so forces rotated by a lagging yaw and contact velocities
    that lag their forces bias the estimator. Rigid motion carries the fits forward: the
    platform's origin at its constant velocity, the point's offset from it (and the offset's
    velocity ω Q r) turned by ω (t - t_fit)."""
    d = t - platform.t
    turn = platform.omega * d
    c, s = math.cos(turn), math.sin(turn)
    ox, oy = platform.x + platform.vx * d, platform.y + platform.vy * d
    yaw = platform.yaw + turn
    if point is None:
        return (ox, oy), (platform.vx, platform.vy), yaw
    # the point's fit may refer to another instant (fewer frames in its window)
    shift = platform.t - point.t
    rx = point.x + point.vx * shift - platform.x
    ry = point.y + point.vy * shift - platform.y
    wx, wy = point.vx - platform.vx, point.vy - platform.vy
    return ((ox + c * rx - s * ry, oy + s * rx + c * ry),
            (platform.vx + c * wx - s * wy, platform.vy + s * wx + c * wy), yaw)


class LineFitDifferentiator:
    """Least-squares-line differentiator of one body's planar pose over its last ``window``
    samples (times need not be uniform). Call :meth:`reset` on any discontinuity."""

    def __init__(self, window: int = DEFAULT_WINDOW, min_samples: int | None = None) -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2 frames, not {window}")
        min_samples = window if min_samples is None else min_samples
        if not 2 <= min_samples <= window:
            raise ValueError(f"min_samples must be in [2, {window}], not {min_samples}")
        self.window = window
        self.min_samples = min_samples
        self._samples: deque[tuple[float, float, float, float]] = deque(maxlen=window)
        self._last_raw_yaw = 0.0

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def last_time(self) -> float | None:
        return self._samples[-1][0] if self._samples else None

    def reset(self) -> None:
        self._samples.clear()

    def update(self, t: float, pose: PlanarPose) -> PlanarVelocity | None:
        """Add the pose at time ``t`` (s); the estimate once ``min_samples`` are in, else None.

        A time not after the previous one restarts the window (the caller should count it).
        """
        if self._samples and not t > self._samples[-1][0]:
            self.reset()
        yaw = self._samples[-1][3] + wrap_angle(pose.yaw - self._last_raw_yaw) if self._samples else pose.yaw
        self._last_raw_yaw = pose.yaw
        self._samples.append((t, pose.x, pose.y, yaw))
        n = len(self._samples)
        if n < self.min_samples:
            return None
        # Centre the times: frame clocks run in the 1e5-1e6 s range, and the fit must not lose
        # the millisecond spacing to rounding.
        t_mean = sum(s[0] for s in self._samples) / n
        x_mean = sum(s[1] for s in self._samples) / n
        y_mean = sum(s[2] for s in self._samples) / n
        a_mean = sum(s[3] for s in self._samples) / n
        stt = sx = sy = sa = 0.0
        for ts, xs, ys, a in self._samples:
            dt = ts - t_mean
            stt += dt * dt
            sx += dt * (xs - x_mean)
            sy += dt * (ys - y_mean)
            sa += dt * (a - a_mean)
        return PlanarVelocity(
            t=t_mean,
            t_latest=t,
            x=x_mean,
            y=y_mean,
            yaw=a_mean,
            vx=sx / stt,
            vy=sy / stt,
            omega=sa / stt,
            samples=n,
        )


class PlanarVelocityTracker:
    """Per-rigid-body :class:`LineFitDifferentiator` driven frame by frame.

    Resets (counted by reason in :attr:`resets`): a body untracked or not finite in a frame, a
    body absent from the previous frame, a frame-number gap (any frame number other than the
    previous + 1 resets every body), models changed, and a frame time not after the previous.
    """

    def __init__(
        self,
        up_axis: UpAxis = "z",
        window: int = DEFAULT_WINDOW,
        min_samples: int | None = None,
    ) -> None:
        _check_up_axis(up_axis)
        self.up_axis: UpAxis = up_axis
        self.window = window
        self.min_samples = min_samples
        self._filters: dict[int, LineFitDifferentiator] = {}
        self._last_frame: dict[int, int] = {}
        self._previous_frame: int | None = None
        self._previous_time: float | None = None
        self.resets: Counter[str] = Counter()
        self.latest: dict[int, PlanarVelocity] = {}

    def reset(self, reason: str | None = None) -> None:
        """Forget every body's history (counted under ``reason`` if given)."""
        if reason is not None:
            self.resets[reason] += 1
        for f in self._filters.values():
            f.reset()
        self._last_frame.clear()
        self.latest.clear()

    def _filter(self, body_id: int) -> LineFitDifferentiator:
        f = self._filters.get(body_id)
        if f is None:
            f = LineFitDifferentiator(self.window, self.min_samples)
            self._filters[body_id] = f
        return f

    def _drop(self, body_id: int, reason: str) -> None:
        f = self._filters.get(body_id)
        if f is not None and len(f):
            self.resets[reason] += 1
            f.reset()
        self._last_frame.pop(body_id, None)
        self.latest.pop(body_id, None)

    def update(
        self,
        frame_number: int,
        t: float,
        bodies: Mapping[int, BodyPose],
        models_changed: bool = False,
    ) -> dict[int, PlanarVelocity]:
        """Feed one mocap frame (its number, its time in s, its bodies); the bodies with a
        velocity estimate after it."""
        planar: dict[int, PlanarPose | None] = {}
        for body_id, pose in bodies.items():
            p = planar_pose(pose, self.up_axis)
            if p is None and pose.tracked:
                self._drop(body_id, RESET_NON_FINITE)
            planar[body_id] = p
        return self.update_planar(frame_number, t, planar, models_changed)

    def update_planar(
        self,
        frame_number: int,
        t: float,
        bodies: Mapping[int, PlanarPose | None],
        models_changed: bool = False,
    ) -> dict[int, PlanarVelocity]:
        """As :meth:`update` with floor-plane poses already extracted (``None`` = untracked)."""
        if models_changed:
            self.reset(RESET_MODELS_CHANGED)
        elif self._previous_frame is not None and frame_number != self._previous_frame + 1:
            self.reset(RESET_FRAME_GAP)
        elif self._previous_time is not None and not (math.isfinite(t) and t > self._previous_time):
            self.reset(RESET_TIME)
        self._previous_frame = frame_number
        self._previous_time = t if math.isfinite(t) else None
        if not math.isfinite(t):
            return {}

        for body_id in list(self._last_frame):
            if body_id not in bodies:
                self._drop(body_id, RESET_ABSENT)

        out: dict[int, PlanarVelocity] = {}
        for body_id, pose in bodies.items():
            if pose is None:
                self._drop(body_id, RESET_UNTRACKED)
                continue
            f = self._filter(body_id)
            if self._last_frame.get(body_id) != frame_number - 1 and len(f):
                f.reset()
            self._last_frame[body_id] = frame_number
            estimate = f.update(t, pose)
            if estimate is None:
                self.latest.pop(body_id, None)
            else:
                self.latest[body_id] = estimate
                out[body_id] = estimate
        return out
