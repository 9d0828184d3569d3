"""Physics of the ROSPO platform (sans-I/O): a rigid body on wheels pushed by tilting turrets.

Numbers in, numbers out — no clocks, no I/O; the caller decides the time steps. Used by the
simulated rig (:mod:`hardware.sim.rig`) and by the emulated real rig (emulated Flight-Ctrl,
servo board and Motive drive and observe the same model), so this API is kept stable:

* :class:`PlatformPhysics` ``(params, turret_offsets, profile, seed)``;
  ``command(rotor_cmd_hz, servo_cmd_rad)``, ``step(dt, rotor_cmd_hz=None, servo_cmd_rad=None)``,
  ``step_forces(dt, forces)``, ``stop_rotors()``; state ``pose`` (x, y, ψ), ``velocity``
  (vx, vy, ω), ``rotor_hz``, ``servo_rad``, ``forces``; ``turret_poses(noise=True)``, ``truth()``.
* :class:`PlatformProfile` (``"ideal"``, ``"rospo"``), :func:`platform_params`,
  :func:`body_pose` (a planar pose as a Z-up mocap pose).

Model (the thesis, ch. 3, docs/algorithm.md "ROSPO platform numbers" and "Friction"):

* the platform is a :class:`~hardware.sim.load.RigidLoad` (RK4 step, exact contact kinematics);
  turret i sits at the body-frame offset r_i from the CoM (the load's contact i);
* turret i pushes with ``f_i = R(ψ) k_w w_i |w_i| (cos s_i, sin s_i)`` (:mod:`hardware.forces`),
  w_i the rotor speed (Hz), s_i the servo angle (rad, body frame), ψ the platform yaw;
* rotors follow their commands to first order, ``τ ẇ = w_cmd - w`` (exact discretisation, so any
  step length is fine), commands clamped to the thrust model's speed limits (0 = stopped);
  servos slew towards their commands at a bounded rate, commands clamped to the servo range;
* within a step the forces are held (zero-order hold in the world frame, as RigidLoad wants) at
  their value at the middle of the step — actuator state and yaw advanced by dt/2 — which is
  second-order accurate for the force's time average;
* wheel friction (through RigidLoad's ``external`` hook), on the CoM velocity and the rate:
  ``f = -β v - K tanh(|v|/v_s) v/|v|``, ``τ = -b ω - K_ω tanh(ω/ω_s)``. The tanh is a
  regularised Coulomb term: below ~v_s the body creeps instead of sticking, which keeps RK4
  well-behaved at any tick rate.

Layout: 4 turrets sit at the ROSPO positions (``LoadParams.rospo()``: 5.35 kg, 0.6156 kg·m²,
|z_C| ≈ 18 cm). For another count n, :func:`platform_params` puts n turrets evenly on a circle of
radius :data:`TURRET_RADIUS_M` = 0.4 m about the CoM, turret 1 on the body x axis, with the
ROSPO mass and inertia (so z_C = 0 there).

Mocap view (:meth:`PlatformPhysics.turret_poses`): the platform body at the CoM with yaw ψ, each
turret at its contact point with yaw ψ + s_i, plus white Gaussian noise (profile's σ on x, y and
yaw) drawn from the seeded generator when ``noise`` is true.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, replace

from hardware.forces import ThrustModel, turret_force_world, unlimited_inverse
from hardware.pose_velocity import BodyPose, PlanarPose
from hardware.sim.load import LoadParams, LoadState, RigidLoad, Truth, Vec2

log = logging.getLogger(__name__)

TURRET_RADIUS_M = 0.4
"""Distance of the turrets from the CoM for agent counts other than 4 (m)."""

PROFILE_NAMES = ("ideal", "rospo")


@dataclass(frozen=True)
class WheelFriction:
    """Viscous + regularised Coulomb friction of the wheels.

    viscous β (N·s/m), coulomb K (N), rot_viscous b (N·m·s/rad), rot_coulomb K_ω (N·m);
    v_smooth (m/s), w_smooth (rad/s): speeds below which the Coulomb terms fade out (tanh).
    """

    viscous: float = 0.0
    coulomb: float = 0.0
    rot_viscous: float = 0.0
    rot_coulomb: float = 0.0
    v_smooth: float = 0.005
    w_smooth: float = 0.01

    def wrench(self, state: LoadState) -> tuple[Vec2, float]:
        """Friction force (N, world) on the CoM and torque (N·m) for the state's v_C and ω."""
        vx, vy = state.v_c
        speed = math.hypot(vx, vy)
        fx = -self.viscous * vx
        fy = -self.viscous * vy
        if speed > 0.0 and self.coulomb:
            c = self.coulomb * math.tanh(speed / self.v_smooth) / speed
            fx -= c * vx
            fy -= c * vy
        w = state.omega
        tau = -self.rot_viscous * w
        if self.rot_coulomb:
            tau -= self.rot_coulomb * math.tanh(w / self.w_smooth)
        return (fx, fy), tau


@dataclass(frozen=True)
class PlatformProfile:
    """Everything that differs between an ideal and a realistic platform.

    Physics (used here): thrust model and limits, wheel friction (None = none), rotor time
    constant (s, 0 = instantaneous), servo slew rate (rad/s, inf = instantaneous), mocap noise
    σ (m on x and y, rad on yaw). Sensing schedule (used by the simulated rig and the
    emulators): mocap frame rate (Hz) and latency (s), motor-data rate (Hz), servo feedback rate
    (Hz) — 0 means "exact at every tick" in the ideal profile.
    """

    name: str
    thrust: ThrustModel
    friction: WheelFriction | None
    rotor_time_constant_s: float
    servo_rate_rad_s: float
    mocap_position_noise_m: float
    mocap_yaw_noise_rad: float
    mocap_rate_hz: float = 0.0
    mocap_latency_s: float = 0.0
    motor_data_rate_hz: float = 0.0
    servo_feedback_rate_hz: float = 0.0

    @classmethod
    def ideal(cls) -> PlatformProfile:
        """No friction, instantaneous and unlimited actuators, no sensor noise."""
        return cls(name="ideal", thrust=ThrustModel.unlimited(), friction=None,
                   rotor_time_constant_s=0.0, servo_rate_rad_s=math.inf,
                   mocap_position_noise_m=0.0, mocap_yaw_noise_rad=0.0)

    @classmethod
    def rospo(cls) -> PlatformProfile:
        """Thesis-like platform. Rotational viscous friction 0.2243 N·m·s/rad is the thesis's
        identified value (docs/algorithm.md); the linear viscous (1.0 N·s/m) and Coulomb terms
        (0.5 N, 0.1 N·m: ball-bearing wheels under 52 N of weight) are assumptions of this
        model, large against the excitation's ~1 N but not so large that it cannot move the
        platform. Rotors: 16-90 Hz, reversible (tk3 set-points are signed; with ±90° servos a
        turret needs it to push backwards, which the excitation asks for), τ = 50 ms (the
        emulated Flight-Ctrl's value); servos ±90° at
        5 rad/s; mocap 120 Hz, σ 0.3 mm / 2 mrad, 5 ms latency; motor data 100 Hz (tk3 ``m``
        period 10 ms), servo feedback 50 Hz (the board's default ``F`` period)."""
        return cls(name="rospo", thrust=ThrustModel(reversible=True),
                   friction=WheelFriction(viscous=1.0, coulomb=0.5, rot_viscous=0.2243,
                                          rot_coulomb=0.1),
                   rotor_time_constant_s=0.05, servo_rate_rad_s=5.0,
                   mocap_position_noise_m=0.3e-3, mocap_yaw_noise_rad=2e-3,
                   mocap_rate_hz=120.0, mocap_latency_s=0.005,
                   motor_data_rate_hz=100.0, servo_feedback_rate_hz=50.0)

    @classmethod
    def named(cls, name: str) -> PlatformProfile:
        """The profile called ``name`` (one of :data:`PROFILE_NAMES`); ValueError otherwise."""
        if name == "ideal":
            return cls.ideal()
        if name == "rospo":
            return cls.rospo()
        raise ValueError(f"unknown simulation profile {name!r} (expected one of "
                         f"{', '.join(PROFILE_NAMES)})")


def platform_params(n: int) -> LoadParams:
    """Mass, inertia and turret offsets of a platform with n turrets (see the module docstring)."""
    if n == 4:
        return LoadParams.rospo()
    if n < 2:
        raise ValueError(f"a platform needs at least 2 turrets, got {n}")
    rospo = LoadParams.rospo()
    contacts = tuple((TURRET_RADIUS_M * math.cos(2.0 * math.pi * i / n),
                      TURRET_RADIUS_M * math.sin(2.0 * math.pi * i / n)) for i in range(n))
    return LoadParams(mass=rospo.mass, inertia=rospo.inertia, contacts=contacts)


def body_pose(pose: PlanarPose, z: float = 0.0) -> BodyPose:
    """A floor-plane pose as a Z-up mocap pose: (x, y, z) and the quaternion of a yaw rotation,
    (0, 0, sin ψ/2, cos ψ/2)."""
    half = 0.5 * pose.yaw
    return BodyPose((pose.x, pose.y, z), (0.0, 0.0, math.sin(half), math.cos(half)), True)


@dataclass(frozen=True)
class MocapPoses:
    """What a motion capture sees at time t (s): the platform's pose and every turret's."""

    t: float
    platform: PlanarPose
    turrets: tuple[PlanarPose, ...]


def _first_order(x: float, target: float, dt: float, tau: float) -> float:
    """x after dt (s) of ``τ ẋ = target - x`` (exact for a held target)."""
    if tau <= 0.0:
        return target
    return target + (x - target) * math.exp(-dt / tau)


def _slew(x: float, target: float, dt: float, rate: float) -> float:
    """x moved towards target by at most rate·dt."""
    step = rate * dt
    if abs(target - x) <= step:
        return target
    return x + math.copysign(step, target - x)


class PlatformPhysics:
    """The ROSPO platform: rigid body, wheel friction, turrets with rotor and servo dynamics.

    ``params``: mass and inertia (and, without ``turret_offsets``, the turret offsets as its
    contacts; default: :func:`platform_params` for the number of offsets, else ROSPO);
    ``turret_offsets``: body-frame offsets of the turrets from the CoM (m); ``profile``: a
    :class:`PlatformProfile` or its name; ``seed``: seed of the mocap noise.

    Actuator state (lists, turret order): ``rotor_hz`` (signed Hz), ``servo_rad`` (rad, body
    frame), their clamped commands ``rotor_cmd_hz``, ``servo_cmd_rad``, and ``forces``: the
    world forces (N) held over the last step. Everything starts at rest at the origin with
    rotors stopped and servos at 0.
    """

    def __init__(self, params: LoadParams | None = None, turret_offsets: Sequence[Vec2] | None = None,
                 profile: PlatformProfile | str = "ideal", seed: int = 0) -> None:
        if params is None:
            params = platform_params(len(turret_offsets) if turret_offsets is not None else 4)
        if turret_offsets is not None:
            params = replace(params, contacts=tuple((float(x), float(y)) for x, y in turret_offsets))
        self.profile = PlatformProfile.named(profile) if isinstance(profile, str) else profile
        friction = self.profile.friction
        self.load = RigidLoad(params, external=friction.wrench if friction is not None else None)
        n = params.n
        self.n = n
        self.rotor_hz = [0.0] * n
        self.servo_rad = [0.0] * n
        self.rotor_cmd_hz = [0.0] * n
        self.servo_cmd_rad = [0.0] * n
        self.forces: list[Vec2] = [(0.0, 0.0)] * n
        self._rng = random.Random(seed)

    # --- state ---------------------------------------------------------------------------------

    @property
    def params(self) -> LoadParams:
        return self.load.params

    @property
    def t(self) -> float:
        """Time of the state (s): the sum of the steps, unless the caller sets ``load.t``."""
        return self.load.t

    @property
    def pose(self) -> tuple[float, float, float]:
        """CoM position (m) and yaw ψ (rad, unwrapped), world frame."""
        st = self.load.state
        return st.p_c[0], st.p_c[1], st.theta

    @property
    def velocity(self) -> tuple[float, float, float]:
        """CoM velocity (m/s) and rate ω (rad/s), world frame."""
        st = self.load.state
        return st.v_c[0], st.v_c[1], st.omega

    @property
    def k_w(self) -> float:
        return self.profile.thrust.k_w

    def truth(self) -> Truth:
        """Ground truth now (the load's :class:`~hardware.sim.load.Truth`)."""
        return self.load.truth()

    def turret_forces(self, yaw_rad: float | None = None) -> list[Vec2]:
        """World forces (N) of the turrets in their present actuator state, at the platform's
        yaw or at ``yaw_rad``."""
        yaw = self.load.state.theta if yaw_rad is None else yaw_rad
        k_w = self.k_w
        return [turret_force_world(w, s, yaw, k_w) for w, s in zip(self.rotor_hz, self.servo_rad)]

    def turret_poses(self, noise: bool = True) -> MocapPoses:
        """The platform's and the turrets' floor poses now, noisy (profile σ) unless ``noise`` is
        false. Turret yaw = ψ + servo angle (the turret turns with its servo)."""
        st = self.load.state
        sp = self.profile.mocap_position_noise_m if noise else 0.0
        sy = self.profile.mocap_yaw_noise_rad if noise else 0.0
        gauss = self._rng.gauss

        def seen(x: float, y: float, yaw: float) -> PlanarPose:
            if sp:
                x += gauss(0.0, sp)
                y += gauss(0.0, sp)
            if sy:
                yaw += gauss(0.0, sy)
            return PlanarPose(x, y, yaw)

        platform = seen(st.p_c[0], st.p_c[1], st.theta)
        turrets = tuple(seen(p[0], p[1], st.theta + s)
                        for p, s in zip(self.load.contact_positions(), self.servo_rad))
        return MocapPoses(self.load.t, platform, turrets)

    # --- commands and time ---------------------------------------------------------------------

    def command(self, rotor_cmd_hz: Sequence[float], servo_cmd_rad: Sequence[float]) -> None:
        """Set the actuator commands (Hz signed, rad), clamped to the profile's limits; a rotor
        command of 0 stops that rotor."""
        if len(rotor_cmd_hz) != self.n or len(servo_cmd_rad) != self.n:
            raise ValueError(f"expected {self.n} rotor and servo commands, got "
                             f"{len(rotor_cmd_hz)} and {len(servo_cmd_rad)}")
        thrust = self.profile.thrust
        self.rotor_cmd_hz = [thrust.clamp_speed(float(w)) for w in rotor_cmd_hz]
        self.servo_cmd_rad = [thrust.clamp_servo(float(s)) if math.isfinite(s) else self.servo_cmd_rad[i]
                              for i, s in enumerate(servo_cmd_rad)]

    def stop_rotors(self) -> None:
        """Command every rotor to stop (they spin down with the rotor time constant)."""
        self.rotor_cmd_hz = [0.0] * self.n

    def _advance_actuators(self, dt: float) -> None:
        tau = self.profile.rotor_time_constant_s
        rate = self.profile.servo_rate_rad_s
        self.rotor_hz = [_first_order(w, c, dt, tau) for w, c in zip(self.rotor_hz, self.rotor_cmd_hz)]
        if math.isinf(rate):
            self.servo_rad = list(self.servo_cmd_rad)
        else:
            self.servo_rad = [_slew(s, c, dt, rate) for s, c in zip(self.servo_rad, self.servo_cmd_rad)]

    def step(self, dt: float, rotor_cmd_hz: Sequence[float] | None = None,
             servo_cmd_rad: Sequence[float] | None = None) -> None:
        """Advance by dt (s) under the given commands (or the present ones)."""
        if not dt > 0.0:
            raise ValueError(f"time step must be positive, got {dt}")
        if rotor_cmd_hz is not None or servo_cmd_rad is not None:
            self.command(self.rotor_cmd_hz if rotor_cmd_hz is None else rotor_cmd_hz,
                         self.servo_cmd_rad if servo_cmd_rad is None else servo_cmd_rad)
        half = 0.5 * dt
        self._advance_actuators(half)
        st = self.load.state
        self.forces = self.turret_forces(st.theta + st.omega * half)
        self.load.step(self.forces, dt)
        self._advance_actuators(half)

    def step_forces(self, dt: float, forces: Sequence[Vec2]) -> None:
        """Advance by dt (s) with ideal actuators: the turrets push with exactly these world
        forces (N) over the step, whatever the profile's limits and dynamics. The actuator state
        is set to what the unlimited inverse of :mod:`hardware.forces` gives for them at the
        step's initial yaw, so that ``rotor_hz``/``servo_rad`` stay meaningful."""
        if len(forces) != self.n:
            raise ValueError(f"expected {self.n} forces, got {len(forces)}")
        rotors, servos = unlimited_inverse(forces, self.load.state.theta, self.k_w, self.servo_rad)
        self.rotor_hz[:] = self.rotor_cmd_hz[:] = rotors
        self.servo_rad[:] = self.servo_cmd_rad[:] = servos
        self.forces = list(forces)
        self.load.step(self.forces, dt)
