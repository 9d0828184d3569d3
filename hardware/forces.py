"""A turret's force from its rotor speed and servo angle, and back (sans-I/O).

Shared by the simulated rig and the real one (docs/algorithm.md "ROSPO platform numbers", the thesis
§3 "Input Forces"):

* thrust law ``|f| = k_w w²`` with ``k_w = 6.5e-4 N/Hz²`` and ``w`` the rotor speed in Hz (rev/s);
* the force points along the servo angle ``s`` in the platform body frame (``s = 0`` is the body
  x axis, counter-clockwise positive) and is rotated to the world frame by the platform yaw ψ,
  ``f_world = R(ψ) f_body``, ``R(ψ) = [[cos ψ, -sin ψ], [sin ψ, cos ψ]]``.

Rotor speeds are signed: a negative speed (a reversed rotor, as tk3's signed set-points allow)
pushes along ``s + π``, so ``f_body = k_w w |w| (cos s, sin s)``. Whether a turret may reverse
is :attr:`ThrustModel.reversible` (default False, as the ESC link's ``allow_reverse``).

The inverse (:func:`turret_command`) turns a desired world force into a rotor speed and a servo
angle within the model's limits (16–90 Hz, servo ±90° on ROSPO):

* **direction**: the servo angle whose force direction matches the request; with a reversible
  rotor either ``s`` or ``s + π`` does, and the one nearer the current servo angle wins (so a
  request turning past the servo's end flips the rotor rather than slewing the servo by π).
  A direction no servo angle reaches is served by the servo end nearest to it, with the
  magnitude cut to the request's component along that end (``limited = "servo_range"``);
* **above the maximum thrust** ``k_w w_max²`` (≈ 5.3 N) the rotor runs at ``w_max``;
* **below the minimum thrust** ``k_w w_min²`` (≈ 0.17 N) the rotor idles at ``w_min`` in the
  requested direction, so the turret pushes *more* than asked: a spinning rotor cannot be held
  slower (tk3 clamps set-points to the lowest speed), and stopping it means a restart that takes
  far longer than a tick. A zero request keeps the servo where it is.

:meth:`ThrustModel.unlimited` has no limits at all: there ``turret_command`` followed by
:func:`turret_force_world` returns the request to rounding (~1e-16 relative).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vec2 = tuple[float, float]

K_W = 6.5e-4
"""Thrust coefficient of the ROSPO propellers, N/Hz² (thesis §3)."""

SPEED_LIMITS_HZ = (16.0, 90.0)
"""Rotor speed bounds of the LAAS controllers, Hz (docs/tk3.md)."""

SERVO_LIMITS_RAD = (-math.pi / 2.0, math.pi / 2.0)
"""Servo hard limits of the turret board, rad (±90°, ``hardware.rospo.servo_protocol``)."""

LIMIT_MIN_THRUST = "min_thrust"
LIMIT_MAX_THRUST = "max_thrust"
LIMIT_SERVO_RANGE = "servo_range"


def _wrap(angle: float) -> float:
    """``angle`` wrapped to (-π, π]."""
    a = math.remainder(angle, 2.0 * math.pi)
    return math.pi if a == -math.pi else a


@dataclass(frozen=True)
class ThrustModel:
    """Thrust law and actuator limits of one turret.

    k_w: thrust coefficient (N/Hz²); speed_min_hz / speed_max_hz: bounds of |w| while the rotor
    spins (Hz); servo_min_rad / servo_max_rad: servo range (rad, within [-π, π]; the full circle
    when both are infinite); reversible: whether the rotor may turn backwards.
    """

    k_w: float = K_W
    speed_min_hz: float = SPEED_LIMITS_HZ[0]
    speed_max_hz: float = SPEED_LIMITS_HZ[1]
    servo_min_rad: float = SERVO_LIMITS_RAD[0]
    servo_max_rad: float = SERVO_LIMITS_RAD[1]
    reversible: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k_w) and self.k_w > 0):
            raise ValueError(f"thrust coefficient must be a positive number, got {self.k_w!r}")
        if not (0.0 <= self.speed_min_hz <= self.speed_max_hz) or math.isnan(self.speed_max_hz):
            raise ValueError(f"speed limits must satisfy 0 <= min <= max, got "
                             f"[{self.speed_min_hz}, {self.speed_max_hz}] Hz")
        lo, hi = self.servo_min_rad, self.servo_max_rad
        if math.isinf(lo) and math.isinf(hi) and lo < 0 < hi:
            return
        if not (-math.pi <= lo <= hi <= math.pi):
            raise ValueError(f"servo limits must satisfy -pi <= min <= max <= pi, got [{lo}, {hi}] rad")

    @classmethod
    def unlimited(cls, k_w: float = K_W) -> ThrustModel:
        """No speed limits, a servo that turns all the way round, a reversible rotor: every force
        is reachable exactly (up to rounding), and any rotor speed is accepted as it is."""
        return cls(k_w=k_w, speed_min_hz=0.0, speed_max_hz=math.inf,
                   servo_min_rad=-math.inf, servo_max_rad=math.inf, reversible=True)

    @property
    def full_circle(self) -> bool:
        """Whether the servo reaches every angle."""
        return math.isinf(self.servo_min_rad) and math.isinf(self.servo_max_rad)

    @property
    def min_thrust_n(self) -> float:
        """Thrust of a rotor at the lowest speed (N)."""
        return self.k_w * self.speed_min_hz ** 2

    @property
    def max_thrust_n(self) -> float:
        """Thrust of a rotor at the highest speed (N)."""
        return self.k_w * self.speed_max_hz ** 2

    def servo_in_range(self, servo_rad: float) -> bool:
        return self.full_circle or self.servo_min_rad <= servo_rad <= self.servo_max_rad

    def clamp_servo(self, servo_rad: float) -> float:
        """A servo command within the range (rad)."""
        if self.full_circle:
            return servo_rad
        return min(max(servo_rad, self.servo_min_rad), self.servo_max_rad)

    def clamp_speed(self, rotor_hz: float) -> float:
        """A rotor command within the limits (Hz). 0 stays 0 (rotor stopped); a non-zero speed
        below the minimum runs at the minimum; a reverse speed on a non-reversible rotor runs at
        the minimum forwards (as tk3 hosts clamp set-points)."""
        if rotor_hz == 0.0 or math.isnan(rotor_hz):
            return 0.0
        if rotor_hz < 0.0 and not self.reversible:
            return self.speed_min_hz
        return math.copysign(min(max(abs(rotor_hz), self.speed_min_hz), self.speed_max_hz), rotor_hz)


def rotate(v: Vec2, angle_rad: float) -> Vec2:
    """``R(angle) v`` (the body -> world rotation when ``angle`` is the platform yaw ψ)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return c * v[0] - s * v[1], s * v[0] + c * v[1]


def turret_force_body(rotor_hz: float, servo_rad: float, k_w: float = K_W) -> Vec2:
    """Body-frame force (N) of a rotor at ``rotor_hz`` (Hz, signed) tilted to ``servo_rad``:
    ``k_w w |w| (cos s, sin s)``."""
    thrust = k_w * rotor_hz * abs(rotor_hz)
    return thrust * math.cos(servo_rad), thrust * math.sin(servo_rad)


def turret_force_world(rotor_hz: float, servo_rad: float, yaw_rad: float, k_w: float = K_W) -> Vec2:
    """World-frame force (N): :func:`turret_force_body` rotated by the platform yaw ψ (rad).

    One rotation by ψ + s, which is R(ψ) applied to the body force."""
    thrust = k_w * rotor_hz * abs(rotor_hz)
    a = yaw_rad + servo_rad
    return thrust * math.cos(a), thrust * math.sin(a)


def turret_forces_world(rotor_hz: Sequence[float], servo_rad: Sequence[float], yaw_rad: float,
                        k_w: float = K_W) -> list[Vec2]:
    """:func:`turret_force_world` for every turret (same order in and out)."""
    if len(rotor_hz) != len(servo_rad):
        raise ValueError(f"{len(rotor_hz)} rotor speeds but {len(servo_rad)} servo angles")
    return [turret_force_world(w, s, yaw_rad, k_w) for w, s in zip(rotor_hz, servo_rad)]


@dataclass(frozen=True)
class TurretCommand:
    """What to command a turret: rotor speed (Hz, signed) and servo angle (rad); ``force`` is the
    world force (N) these produce at the yaw used, equal to the request unless ``limited`` says
    why not (None, ``"min_thrust"``, ``"max_thrust"`` or ``"servo_range"``)."""

    rotor_hz: float
    servo_rad: float
    force: Vec2
    limited: str | None = None


def _servo_options(direction: float, model: ThrustModel) -> list[tuple[float, float]]:
    """(servo angle, rotor sign) pairs whose force points along ``direction`` (body, rad)."""
    options = []
    forward = _wrap(direction)
    if model.servo_in_range(forward):
        options.append((forward, 1.0))
    if model.full_circle:
        # Reversing never helps a servo that turns all the way round.
        return options
    if model.reversible:
        backward = _wrap(direction + math.pi)
        if model.servo_in_range(backward):
            options.append((backward, -1.0))
    return options


def _angle_distance(a: float, b: float) -> float:
    return abs(_wrap(a - b))


def turret_command(force_world: Vec2, yaw_rad: float, model: ThrustModel,
                   servo_now_rad: float | None = None) -> TurretCommand:
    """Rotor speed and servo angle that push with ``force_world`` (N, world) at platform yaw
    ``yaw_rad`` (rad), within ``model``'s limits (see the module docstring for what happens at
    each limit). ``servo_now_rad``: the current servo angle, to choose between equivalent
    solutions and to keep the servo still on a zero request (default 0)."""
    s_now = 0.0 if servo_now_rad is None else servo_now_rad
    bx, by = rotate(force_world, -yaw_rad)
    magnitude = math.hypot(bx, by)
    limited: str | None = None
    if magnitude == 0.0:
        servo, sign, along = model.clamp_servo(s_now), 1.0, 0.0
    else:
        direction = math.atan2(by, bx)
        options = _servo_options(direction, model)
        if options:
            servo, sign = min(options, key=lambda o: _angle_distance(o[0], s_now))
            along = magnitude
        else:
            # Out of reach: the servo end whose force direction is nearest to the request, and
            # the request's component along it (the least-squares best force on that line).
            ends = [(model.servo_min_rad, 1.0), (model.servo_max_rad, 1.0)]
            if model.reversible:
                ends += [(model.servo_min_rad, -1.0), (model.servo_max_rad, -1.0)]
            servo, sign = min(ends, key=lambda e: _angle_distance(e[0] + (0.0 if e[1] > 0 else math.pi),
                                                                  direction))
            along = magnitude * math.cos(servo + (0.0 if sign > 0 else math.pi) - direction)
            limited = LIMIT_SERVO_RANGE
            if along < 0.0:
                along = 0.0
    speed = math.sqrt(along / model.k_w)
    if speed > model.speed_max_hz:
        speed = model.speed_max_hz
        limited = limited or LIMIT_MAX_THRUST
    elif speed < model.speed_min_hz:
        speed = model.speed_min_hz
        limited = limited or LIMIT_MIN_THRUST
    rotor = sign * speed
    force = turret_force_world(rotor, servo, yaw_rad, model.k_w)
    return TurretCommand(rotor_hz=rotor, servo_rad=servo, force=force, limited=limited)


def unlimited_inverse(forces_world: Sequence[Vec2], yaw_rad: float, k_w: float,
                      servo_now_rad: Sequence[float]) -> tuple[list[float], list[float]]:
    """Rotor speeds (Hz) and servo angles (rad) of :func:`turret_commands` under
    :meth:`ThrustModel.unlimited` ``(k_w)``, the very same numbers, for every turret.

    The ideal simulated rig asks for these every tick only to report its actuator state; with no
    limits to check, the rotation, the thrust inverse and the angle are all there is, and the
    yaw's sine and cosine serve every turret."""
    c, s = math.cos(-yaw_rad), math.sin(-yaw_rad)
    hypot, sqrt, atan2 = math.hypot, math.sqrt, math.atan2
    rotors: list[float] = []
    servos: list[float] = []
    for (fx, fy), s_now in zip(forces_world, servo_now_rad, strict=True):
        bx, by = c * fx - s * fy, s * fx + c * fy
        magnitude = hypot(bx, by)
        if magnitude == 0.0:  # a zero request keeps the servo where it is
            rotors.append(0.0)
            servos.append(s_now)
        else:
            rotors.append(sqrt(magnitude / k_w))
            servos.append(_wrap(atan2(by, bx)))
    return rotors, servos


def turret_commands(forces_world: Sequence[Vec2], yaw_rad: float, model: ThrustModel,
                    servo_now_rad: Sequence[float] | None = None) -> list[TurretCommand]:
    """:func:`turret_command` for every turret (same order in and out)."""
    now = list(servo_now_rad) if servo_now_rad is not None else [0.0] * len(forces_world)
    if len(now) != len(forces_world):
        raise ValueError(f"{len(forces_world)} forces but {len(now)} servo angles")
    return [turret_command(f, yaw_rad, model, s) for f, s in zip(forces_world, now)]
