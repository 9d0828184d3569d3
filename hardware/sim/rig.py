"""The simulated ROSPO rig: the :class:`~hardware.backend.RigBackend` of ``--rig sim``.

Agent ``agents[i]`` owns turret i of a :class:`~hardware.sim.platform.PlatformPhysics` (4 turrets
at the ROSPO positions, or n on a 0.4 m circle). Open loop, the rig excites the platform itself:
:class:`~hardware.sim.excitation.Excitation` gives the desired world force per contact, and
:mod:`hardware.forces` turns it into rotor speeds and servo angles. Closed loop, the agents'
commanded world forces replace the excitation (an agent without a command yet asks for 0 N).

Two profiles (:class:`~hardware.sim.platform.PlatformProfile`):

``ideal`` (default) — the offline load model, exactly: no friction, no actuator limits or lag, no
    noise. The platform is advanced with :meth:`PlatformPhysics.step_forces` (the requested forces
    themselves, no rotor/servo round trip), one RigidLoad step of 1/rate_hz per tick, so a run
    reproduces ``RigidLoad`` + ``Excitation`` (and ``agents.runtime.simulate.simulate_load``) bit for bit.
    Measurement of agent i at tick k: the force applied over [t_k, t_k+1) and the exact
    contact-point velocity at t_k.

``rospo`` — thesis-like friction and actuator dynamics, and the real rig's sensing: mocap frames
    at 120 Hz (σ 0.3 mm, 2 mrad) delivered 5 ms after their capture time, contact velocities from
    :class:`~hardware.pose_velocity.PlanarVelocityTracker` on the turret poses (the real rig's
    code; a 9-frame line fit, so the velocity refers to ~33 ms before the newest frame, see
    :attr:`SimRig.velocity_times`), motor data (rotor speeds) sampled at 100 Hz and servo
    feedback (centi-degrees, as the board reports it) at 50 Hz, both held between samples, and
    the measured force computed from those samples and the latest mocap yaw with
    :func:`hardware.forces.turret_force_world`. The physics is advanced between ticks in pieces
    that end exactly on every sensor sample time. Force commands are inverted at the measured yaw.

Status per tick: ``rotor_hz``, ``servo_rad`` (measured in ``rospo``, the actuator state in
``ideal``), ``battery_v`` (a pack drained slowly by the electronics and the rotors), ``armed``
(always true), ``fault`` (None), ``rig`` = ``"sim"``, plus ``profile`` and ``limited`` (per
turret: why its last command could not give the requested force, or None).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Mapping, Sequence

from hardware.allocation import allocate
from hardware.backend import AgentMeasurement, Command, RigTick, blended, command_parts
from hardware.forces import turret_commands, turret_force_world
from hardware.pose_velocity import PlanarVelocityTracker
from hardware.sim.excitation import Excitation, ExcitationProfile
from hardware.sim.load import LoadParams, Truth, Vec2
from hardware.sim.platform import (
    PROFILE_NAMES,
    MocapPoses,
    PlatformPhysics,
    PlatformProfile,
    body_pose,
    platform_params,
)

log = logging.getLogger(__name__)

BATTERY_START_V = 16.4
BATTERY_EMPTY_V = 13.2
BATTERY_IDLE_DRAIN_V_S = 2e-4
"""Electronics alone (V/s)."""
BATTERY_ROTOR_DRAIN_V_S_HZ3 = 1e-9
"""Per rotor, times |w|³ (aerodynamic power ∝ w³): 4 rotors at 90 Hz empty the pack in ~15 min."""

PLATFORM_BODY = 0
"""Mocap body id of the platform in the simulated rig's tracker (turret i is body i + 1)."""

_EPS_S = 1e-9


class SimRigError(ValueError):
    """A simulated-rig setting that cannot work (one-line message naming it)."""


class _Sampler:
    """A sensor sampling at ``rate_hz`` on the grid j / rate_hz (s)."""

    def __init__(self, rate_hz: float, t0: float) -> None:
        self.rate_hz = rate_hz
        self.j = math.ceil(t0 * rate_hz - 1e-6)

    @property
    def next_t(self) -> float:
        return self.j / self.rate_hz


class SimRig:
    """Simulated rig for agents ``agents`` (see the module docstring).

    ``profile``: ``"ideal"`` or ``"rospo"``; ``rate_hz``: the hardware process's tick rate (the
    ideal profile steps exactly 1/rate_hz per tick); ``seed``: mocap noise; ``excitation``: the
    open-loop motion (default :class:`ExcitationProfile`); ``params``: the platform's mass,
    inertia and turret offsets (default :func:`platform_params` for the number of agents).
    """

    def __init__(self, agents: Sequence[int], profile: str = "ideal", *, rate_hz: float = 500.0,
                 seed: int = 0, excitation: ExcitationProfile | None = None,
                 params: LoadParams | None = None) -> None:
        agents = tuple(agents)
        if len(agents) < 2:
            raise SimRigError(f"the simulated rig needs at least 2 agents, got {len(agents)}")
        if any(type(a) is not int or a < 1 for a in agents) or len(set(agents)) != len(agents):
            raise SimRigError(f"agent ids must be distinct positive integers, got {list(agents)}")
        if profile not in PROFILE_NAMES:
            raise SimRigError(f"unknown simulation profile {profile!r} (expected one of "
                              f"{', '.join(PROFILE_NAMES)})")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise SimRigError(f"tick rate must be a positive number of Hz, got {rate_hz!r}")
        if params is not None and params.n != len(agents):
            raise SimRigError(f"{len(agents)} agents but the platform has {params.n} turrets")
        self.agents: tuple[int, ...] = agents
        self.profile = PlatformProfile.named(profile)
        self.rate_hz = float(rate_hz)
        self._dt = 1.0 / self.rate_hz
        self.physics = PlatformPhysics(params or platform_params(len(agents)), None, self.profile, seed)
        self.excitation = Excitation(excitation or ExcitationProfile())
        n = len(agents)
        self._ideal = profile == "ideal"
        self._k: int | None = None
        self._t = 0.0
        self._forces: list[Vec2] = [(0.0, 0.0)] * n
        self._stopped = False
        self._stop_reasons: list[tuple[float, str]] = []
        self.battery_v = BATTERY_START_V
        self.limited: list[str | None] = [None] * n
        self.limit_counts: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        # rospo sensing
        self.tracker = PlanarVelocityTracker(up_axis="z")
        self._samplers: dict[str, _Sampler] = {}
        self._frames: deque[tuple[float, int, MocapPoses]] = deque()
        self._rotor_meas = [0.0] * n
        self._servo_meas = [0.0] * n
        self._yaw_meas = self.physics.load.state.theta
        self._vel: list[Vec2] = [(0.0, 0.0)] * n
        self.velocity_times: dict[int, float | None] = dict.fromkeys(agents)
        """Per agent, the time (s) the velocity of its last measurement refers to."""

    # --- RigBackend ----------------------------------------------------------------------------

    async def __aenter__(self) -> SimRig:
        return self

    async def __aexit__(self, *exc: object) -> None:
        if not self._stopped:
            await self.stop("closed")

    async def tick(self, k: int, t: float, commands: dict[int, Command] | None) -> RigTick:
        return self.advance(k, t, commands)

    async def stop(self, reason: str) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.physics.stop_rotors()
        self._forces = [(0.0, 0.0)] * len(self.agents)
        self._stop_reasons.append((self._t, reason))
        log.info("simulated rig stopped at t=%.3f s: %s", self._t, reason)

    @property
    def stop_reasons(self) -> list[tuple[float, str]]:
        return list(self._stop_reasons)

    @property
    def stopped(self) -> bool:
        return self._stopped

    # --- the tick ------------------------------------------------------------------------------

    def advance(self, k: int, t: float, commands: Mapping[int, Command] | None = None) -> RigTick:
        """Move the rig to tick k at time t (s) and return its measurements, truth and status
        (the sans-I/O core of :meth:`tick`). Ticks must increase; the first one starts the clock."""
        if self._k is not None and k <= self._k:
            raise ValueError(f"tick {k} does not follow tick {self._k}")
        if self._ideal:
            if self._k is not None:
                for _ in range(k - self._k):
                    self.physics.step_forces(self._dt, self._forces)
                    self._drain(self._dt)
        else:
            if self._k is None:
                self._start_sensing(t)
            self._run_to(t)
        self.physics.load.t = t
        self._k, self._t = k, t

        truth = self.physics.truth()  # one per tick: the excitation's split uses it too
        desired = self._desired(t, commands, truth)
        if commands is not None and not self._ideal:
            desired = self._allocated(desired)
        velocities: Sequence[Vec2]
        if self._ideal:
            self._forces = desired
            forces = desired
            velocities = truth.contact_velocities
            for a in self.agents:
                self.velocity_times[a] = t
            rotor, servo = self.physics.rotor_hz, self.physics.servo_rad
        else:
            self._command(desired)
            k_w = self.profile.thrust.k_w
            forces = [turret_force_world(w, s, self._yaw_meas, k_w)
                      for w, s in zip(self._rotor_meas, self._servo_meas)]
            velocities = self._vel
            rotor, servo = self._rotor_meas, self._servo_meas
        meas = {a: AgentMeasurement(f, v) for a, f, v in zip(self.agents, forces, velocities)}
        return RigTick(k, t, meas, self._truth_message(truth), self._status(rotor, servo))

    def _desired(self, t: float, commands: Mapping[int, Command] | None,
                 truth: Truth) -> list[Vec2]:
        """The world force (N) each turret is asked for: the excitation in open loop; in closed
        loop each agent's command, blended with the excitation by its weight (an agent still
        learning sends weight 0), 0 N for an agent without a valid command."""
        n = len(self.agents)
        if self._stopped:
            return [(0.0, 0.0)] * n
        if commands is None:
            return self.excitation.forces(self.physics.load, t, truth)
        parts: list[tuple[Vec2, float] | None] = []
        for a in self.agents:
            c = commands.get(a)
            if c is None:
                parts.append(None)
                continue
            try:
                parts.append(command_parts(c))
            except ValueError as exc:
                self.rejected["bad command"] += 1
                if self.rejected["bad command"] == 1:
                    log.warning("ignored a force command for agent %s: %s", a, exc)
                parts.append(None)
        excitation = self.excitation.forces(self.physics.load, t, truth) \
            if any(p is not None and p[1] < 1.0 for p in parts) else None
        out: list[Vec2] = []
        for i, p in enumerate(parts):
            if p is None:
                out.append((0.0, 0.0))
            else:
                out.append(blended(p[0], p[1], excitation[i] if excitation is not None else None))
        return out

    def _allocated(self, desired: list[Vec2]) -> list[Vec2]:
        """Closed loop: forces within the turrets' reach with the same net force and moment
        (hardware.allocation: internal forces added); what cannot be delivered is counted."""
        physics = self.physics
        result = allocate(desired, physics.load.contact_positions(), self._yaw_meas,
                          self.profile.thrust)
        if result.saturated:
            self.limit_counts["allocation"] += 1
        return list(result.forces)

    def _command(self, desired: list[Vec2]) -> None:
        physics = self.physics
        cmds = turret_commands(desired, self._yaw_meas, self.profile.thrust, physics.servo_cmd_rad)
        physics.command([c.rotor_hz for c in cmds], [c.servo_rad for c in cmds])
        if self._stopped:
            physics.stop_rotors()
            self.limited = [None] * len(cmds)
            return
        self.limited = [c.limited for c in cmds]
        for c in cmds:
            if c.limited is not None:
                self.limit_counts[c.limited] += 1

    # --- rospo sensing -------------------------------------------------------------------------

    def _start_sensing(self, t0: float) -> None:
        p = self.profile
        self._samplers = {"mocap": _Sampler(p.mocap_rate_hz, t0),
                          "motor": _Sampler(p.motor_data_rate_hz, t0),
                          "servo": _Sampler(p.servo_feedback_rate_hz, t0)}
        self._t = t0
        self.physics.load.t = t0

    def _run_to(self, t: float) -> None:
        """Advance the physics from the last tick to t, stopping on every sensor sample."""
        physics = self.physics
        samplers = self._samplers
        now = self._t
        while True:
            name, sampler = min(samplers.items(), key=lambda item: item[1].next_t)
            te = sampler.next_t
            if te > t + _EPS_S:
                break
            if te > now + _EPS_S:
                physics.step(te - now)
                self._drain(te - now)
                now = te
            physics.load.t = now
            self._sample(name, sampler.j, now)
            sampler.j += 1
        if t > now + _EPS_S:
            physics.step(t - now)
            self._drain(t - now)
        self._deliver_frames(t)

    def _sample(self, name: str, j: int, t: float) -> None:
        physics = self.physics
        if name == "mocap":
            self._frames.append((t + self.profile.mocap_latency_s, j + 1, physics.turret_poses(noise=True)))
        elif name == "motor":
            self._rotor_meas = list(physics.rotor_hz)
        else:
            # The board reports int16 centi-degrees.
            self._servo_meas = [math.radians(round(math.degrees(s) * 100.0) / 100.0)
                                for s in physics.servo_rad]

    def _deliver_frames(self, t: float) -> None:
        frames = self._frames
        while frames and frames[0][0] <= t + _EPS_S:
            _, number, poses = frames.popleft()
            bodies = {PLATFORM_BODY: body_pose(poses.platform)}
            for i, pose in enumerate(poses.turrets):
                bodies[i + 1] = body_pose(pose)
            self.tracker.update(number, poses.t, bodies)
            self._yaw_meas = poses.platform.yaw
            latest = self.tracker.latest
            for i, a in enumerate(self.agents):
                est = latest.get(i + 1)
                if est is not None:
                    self._vel[i] = (est.vx, est.vy)
                    self.velocity_times[a] = est.t

    # --- truth and status ----------------------------------------------------------------------

    def _drain(self, dt: float) -> None:
        load = sum([abs(w) ** 3 for w in self.physics.rotor_hz])
        v = self.battery_v - dt * (BATTERY_IDLE_DRAIN_V_S + BATTERY_ROTOR_DRAIN_V_S_HZ3 * load)
        self.battery_v = max(BATTERY_EMPTY_V, v)

    def _truth_message(self, now: Truth) -> dict[str, object]:
        truth = now.as_message()
        fr = self.profile.friction
        if fr is not None:  # an extension of the truth message: what the oracle feeds forward
            truth["friction"] = [fr.viscous, fr.coulomb, fr.rot_viscous, fr.rot_coulomb]
        return truth

    def _status(self, rotor: Sequence[float], servo: Sequence[float]) -> dict[str, object]:
        return {"rotor_hz": list(rotor), "servo_rad": list(servo), "battery_v": self.battery_v,
                "armed": True, "fault": None, "rig": "sim", "profile": self.profile.name,
                "limited": list(self.limited), "limit_counts": dict(self.limit_counts)}
