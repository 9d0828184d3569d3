"""The real ROSPO rig as a :class:`~hardware.backend.RigBackend` (``--rig rospo``).

It drives three links on the hardware process's event loop — the ESC link
(:class:`~hardware.rospo.esc.EscDriver`, tk3, its own 1 kHz command tick), the servo link
(:class:`~hardware.rospo.servo.ServoDriver`) and the NatNet client
(:class:`~hardware.rospo.mocap.MocapClient`) — and turns what they report into one
:class:`~hardware.backend.RigTick` per tick (docs/design.md, "The real rig"):

* **force** of agent i: the *measured* rotor speed w (ESC motor data, Hz) and servo angle s
  (servo feedback, rad from neutral), ``f = k_w w |w| (cos a, sin a)`` with
  ``a = ψ + zero_offset_i + s`` (``hardware/forces.py``; ψ the platform yaw from mocap,
  ``zero_offset_i`` the body-frame direction of turret i at servo neutral);
* **velocity** of agent i's contact point: turret i's rigid body through
  :class:`~hardware.pose_velocity.PlanarVelocityTracker` (the smoothing of the simulated rig);
  without a turret body (``turrets = []``) or while it is untracked, the platform body's velocity
  at the turret's configured offset. The line fits describe the bodies ~33 ms before their newest
  frame; :func:`~hardware.pose_velocity.predict_rigid` carries them, and the yaw ψ used for the
  forces, to the tick (frame time + Motive's reported latency + time since the frame arrived),
  so forces and velocities refer to the same instant;
* **truth**: against an emulated rig, the emulated platform's own physics; on the real rig the
  mocap-derived state (predicted pose and rates, the CoM at ``com_offset_m``, contacts from the
  turret bodies), mass and inertia from the configuration; None while the platform is untracked;
* **status**: rotor_hz, servo_rad, battery_v, armed, fault, rig = "rospo" (+ phase, tracked).

Commands (closed loop, agent id -> world force in N) become rotor speeds and servo angles through
the inverse in ``hardware/forces.py``, clamped to the speed limits (ceiling ``max_speed_hz``) and
the servo calibration limits. ``commands`` holds each agent's latest command, as the hardware
process keeps them (``hardware/process.py``: one new tuple per received command message): an
entry that is the *same object* as at the previous tick is nothing new from that agent, a new
object (even with an equal value) is a new command, a missing entry keeps the previous one.

Open loop (``commands`` None) the rig excites the platform itself with
:class:`~hardware.rospo.excitation.PushingExcitation` (its clock starts with the first armed
tick): the ROSPO turrets push within ±90° of a tangential neutral, all the same way round, so
they can spin the platform up but never brake it. ω_d therefore only rises (spin-up, then
pulses with coasts between them, to ``omega_max``), tracked by ``τ = J (ω̇_d + k_ω (ω_d - ω))``
on the *mocap-derived* state; each turret pushes sideways at the end of its range with a slowly
varying strength, plus weak station keeping on the CoM; and
:func:`~hardware.rospo.excitation.allocate_pushing_forces` splits (F, τ) with every turret's
tangential push ≥ 0. Without ``arm`` nothing is computed and nothing moves.

Safety (docs/design.md; every stop is kept with its rig time in :attr:`RospoRig.stop_reasons`):

* the motors spin only with ``arm`` — without it :meth:`EscDriver.arm` is never called, and the
  ESC session then never produces a ``g``; the servos are not commanded either;
* motors start only once every agent has a command and the platform is tracked;
* a command older than ``command_timeout_s`` (the *oldest* agent's): the ESC session ramps the
  speeds down over ``ramp_down_s`` and stops (the set-point's time handed to the session is that
  of the oldest command, so the timeout counts from when the agent fell silent);
* an ESC emergency flag, a motor that stops spinning, motor data that stops, ESC or servo serial
  loss; while the motors run, servo feedback silence or the platform untracked for longer than
  ``mocap_timeout_s``: motors stopped at once (``x``), and the first stop reason is the status
  ``fault`` (which ends the run, ``hardware/process.py``);
* :meth:`RospoRig.stop` sends ``x`` before anything else, may be called any number of times, and
  every stop is final for the run (the ESC session disarms; a new run needs ``--arm`` again);
* a timeout stop (servo feedback, mocap frames, motor data, set-points) says who missed the
  deadline (:mod:`hardware.rospo.deadlines`): the device — with the emulated rig process's pid,
  whether it was scheduled, stopped or gone — or our own loop, from its lateness and its CPU
  waits. Our side is kept from starving the checks: a tick that the hardware process runs
  behind its schedule (catching up back to back) first lets the loop read what the devices
  sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import os
import threading
from collections import Counter
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from hardware import forces
from hardware.allocation import allocate
from hardware.backend import AgentMeasurement, CommandError, RigTick, Vec2, blended, command_parts
from hardware.pose_velocity import (
    PlanarPose,
    PlanarVelocityTracker,
    planar_pose,
    point_velocity,
    predict_rigid,
)
from hardware.realtime import enter_realtime, leave_realtime
from hardware.rospo import esc_protocol as ep
from hardware.rospo import servo_protocol as sp
from hardware.rospo import tk3
from hardware.rospo.config import RigConfig, RigConfigError, load_rig_config
from hardware.rospo.deadlines import CpuWaitProbe, LoopWatch, who_missed
from hardware.rospo.esc import EscDriver, SerialLinkError
from hardware.rospo.excitation import (
    PushingExcitation,
    allocate_pushing_forces,
    pushing_sense,
    sideways,
)
from hardware.rospo.mocap import MocapClient, MocapError
from hardware.rospo.mocap_frames import RigidBodyFrame
from hardware.rospo.natnet import ModelDefinitions
from hardware.rospo.servo import ServoDriver, ServoLinkError

if TYPE_CHECKING:
    from hardware.rospo.emulated_process import EmulatedRigProcess
    from hardware.rospo.emulated_rig import EmulatedRig

log = logging.getLogger(__name__)

RIG_NAME = "rospo"

STALE_NO_MOTOR_DATA = "no_motor_data"
STALE_NO_SERVO_FEEDBACK = "no_servo_feedback"
STALE_NO_YAW = "no_platform_yaw"
STALE_NO_VELOCITY = "no_velocity"
VELOCITY_FROM_PLATFORM = "velocity_from_platform"

CATCH_UP_S = 0.005
"""A tick this far behind its schedule first lets the event loop serve the devices' I/O."""


class RigStartError(RuntimeError):
    """A rig device could not be opened or did not answer (one-line message)."""


class RigOptions(Protocol):
    """What the backend reads of the hardware process's ``HardwareOptions``."""

    arm: bool
    agents: tuple[int, ...]


@dataclass(frozen=True)
class _Resolved:
    platform: int
    turrets: tuple[int | None, ...]


class RospoRig:
    """The ``RigBackend`` of the real rig. Build it with :meth:`from_config`."""

    def __init__(self, config: RigConfig, agents: Sequence[int], *, arm: bool = False,
                 emulated: EmulatedRig | EmulatedRigProcess | None = None) -> None:
        agents = tuple(agents)
        if len(agents) != config.n_agents:
            raise RigConfigError(f"{config.source}: [esc] motors: {config.n_agents} motors for "
                                 f"{len(agents)} agents {list(agents)}")
        self.agents = agents
        self.config = config
        self.arm_requested = bool(arm)
        self._emulated = emulated
        self._owns_emulated = False
        self.realtime: str | None = None  # what enter_realtime did, if it was asked to
        p = config.platform
        self.models = tuple(
            forces.ThrustModel(k_w=p.thrust_coefficient, speed_min_hz=p.speed_limits_hz[0],
                               speed_max_hz=config.safety.max_speed_hz,
                               servo_min_rad=lo, servo_max_rad=hi, reversible=False)
            for lo, hi in config.servo.limits_rad)
        self.tracker = PlanarVelocityTracker(up_axis=config.mocap.up_axis)
        self.esc: EscDriver | None = None
        self.servo: ServoDriver | None = None
        self.mocap: MocapClient | None = None
        self.stale: Counter[str] = Counter()
        self._rejections = tk3.RejectionLog(log, "rig command")
        self.limited_commands: Counter[str] = Counter()
        self._bodies: _Resolved | None = None
        self._stops: list[tuple[float, str]] = []
        self._halted = False
        self._own_stop: str | None = None
        self._t = 0.0
        self._t_loop: float | None = None
        self._platform_pose: PlanarPose | None = None
        self._platform_seen: float = -math.inf
        self._frame_clock: tuple[float, float] | None = None  # (frames' time, loop time) of a frame
        self._frame_seen: float = -math.inf  # loop time of the last frame, tracked or not
        # Who missed a deadline at a safety stop (hardware.rospo.deadlines): this loop's own
        # ticks, and the CPU waits of the thread that runs it (set when the rig is entered).
        self._looks = LoopWatch()
        self._loop_cpu: CpuWaitProbe | None = None
        self._agents_command = False  # the last tick's commands came from agents (closed loop)
        self._punctual: float | None = None  # loop time - rig time of the most punctual tick
        self._setpoint_source: tuple[int, float] | None = None  # oldest agent, its command's time
        # predictions of the current tick, per body: the forces, each contact velocity and the
        # truth all ask for the platform's; dropped with every new loop time and every frame
        self._predictions: dict[int | None, tuple[Vec2, Vec2, float] | None] = {}
        self._predictions_at: float | None = None
        self._command_f: dict[int, Vec2] = {}
        self._command_w: dict[int, float] = {}  # each command's weight against the excitation
        self._blend_f: dict[int, Vec2] | None = None  # this tick's excitation, while blending
        self._command_t: dict[int, float] = {}
        self._command_obj: dict[int, object] = {}
        self._last_meas: dict[int, AgentMeasurement] = {
            a: AgentMeasurement((0.0, 0.0), (0.0, 0.0)) for a in agents}
        self._start_task: asyncio.Task[None] | None = None
        self._opened = False
        # the sense the turrets at neutral turn the platform: the only one they can drive
        body_arms = [(x - p.com_offset_m[0], y - p.com_offset_m[1]) for x, y in p.turret_offsets_m]
        body_neutral = [(math.cos(z), math.sin(z)) for z in config.servo.zero_offsets_rad]
        self.excitation_profile = PushingExcitation(
            omega0=pushing_sense(body_arms, body_neutral) * PushingExcitation.omega0)
        self._excitation_home: Vec2 = (0.0, 0.0)
        self._excitation_t0: float | None = None

    @classmethod
    def from_config(cls, path: str | Path, opts: RigOptions, *,
                    emulated: EmulatedRig | None = None) -> RospoRig:
        """The backend for the rig file ``path`` (``--rig-config``) and the hardware options
        (``opts.arm``, ``opts.agents``). With ``[emulate] enabled = true`` and no ``emulated``
        handle given, the backend starts the emulated rig itself when entered, and stops it on
        exit. Raises :class:`~hardware.rospo.config.RigConfigError`."""
        return cls(load_rig_config(path), opts.agents, arm=opts.arm, emulated=emulated)

    # ------------------------------------------------------------------ state

    @property
    def stop_reasons(self) -> list[tuple[float, str]]:
        """(rig time s, reason) of every stop: ours, and the ESC session's own."""
        return list(self._stops)

    @property
    def rejected_commands(self) -> Counter[str]:
        """Commands refused, by reason (unknown_agent, not_a_vector, not_finite, bad_weight)."""
        return self._rejections.counts

    @property
    def emulated(self) -> EmulatedRig | EmulatedRigProcess | None:
        """The emulated rig the backend runs against (its own or the one given), if any."""
        return self._emulated

    @property
    def halted(self) -> bool:
        """True after any stop: the motors stay stopped for the rest of the run."""
        return self._halted

    @property
    def motors_active(self) -> bool:
        return self.esc is not None and self.esc.phase in (
            ep.Phase.STARTING, ep.Phase.RUNNING, ep.Phase.RAMPING_DOWN)

    def rig_time(self, loop_now: float | None = None) -> float:
        """Rig time (s) at loop time ``loop_now``: the last tick's time plus the time since."""
        if self._t_loop is None:
            return self._t
        if loop_now is None:
            loop_now = asyncio.get_running_loop().time()
        return self._t + max(0.0, loop_now - self._t_loop)

    def platform_age_s(self, loop_now: float) -> float:
        """Seconds since the platform was last seen tracked (inf if never)."""
        return loop_now - self._platform_seen

    # ------------------------------------------------------------------ life cycle

    async def __aenter__(self) -> RospoRig:
        cfg = self.config
        try:
            if cfg.needs_emulated_devices():
                if self._emulated is None:
                    from hardware.rospo.emulated_process import start_emulated_process

                    self._emulated = await asyncio.to_thread(start_emulated_process, cfg)
                    self._owns_emulated = True
                cfg = self.config = self._emulated.config
            if cfg.esc.realtime_priority:
                # after the emulator child (it must not inherit it: it sets its own, one below,
                # emulated_process), before the ESC driver's threads (they must)
                self.realtime = enter_realtime(cfg.esc.realtime_priority)
            await self._open_devices(cfg)
        except BaseException:
            await self._close_all()
            raise
        self._opened = True
        self._loop_cpu = CpuWaitProbe(os.getpid(), tids=(threading.get_native_id(),))
        if self.arm_requested:
            assert self.esc is not None
            self.esc.arm()
        log.info("rospo rig ready: ESC %s, servos %s, Motive %s:%d, platform body %s; %s",
                 cfg.esc.port, cfg.servo.port, cfg.mocap.server, cfg.mocap.command_port,
                 self._bodies.platform if self._bodies else "?",
                 "ARMED" if self.arm_requested else "not armed (the motors will not spin)")
        return self

    async def _open_devices(self, cfg: RigConfig) -> None:
        esc = EscDriver(cfg.esc.port, cfg.esc.baud, cfg.esc_config(), on_event=self._on_esc_event)
        self.esc = esc
        try:
            firmware = await esc.open()
        except (SerialLinkError, ep.EscError) as exc:
            raise RigStartError(f"ESC link: {exc}") from None
        log.info("Flight-Ctrl %s on %s at %s baud", firmware.text, cfg.esc.port, esc.baud)

        servo = ServoDriver(cfg.servo.port, cfg.servo.baud, cfg.servo_config())
        self.servo = servo
        try:
            identity = await servo.open()
        except ServoLinkError as exc:
            raise RigStartError(f"servo link: {exc}") from None
        log.info("servo board %s on %s", identity.text, cfg.servo.port)

        client = MocapClient(cfg.mocap_config(), on_frame=self._on_frame,
                             on_models=self._on_models)
        self.mocap = client
        try:
            await client.start()
            self._bodies = self._resolve(client)
        except MocapError as exc:
            raise RigStartError(f"motion capture: {exc}") from None

    def _resolve(self, client: MocapClient) -> _Resolved:
        m = self.config.mocap
        turrets = tuple(client.resolve(b) for b in m.turrets) or (None,) * len(self.agents)
        return _Resolved(client.resolve(m.platform), turrets)

    async def __aexit__(self, *exc: object) -> None:
        if self.motors_active:
            await self.stop("rig closed")
        await self._close_all()

    async def _close_all(self) -> None:
        """Close the links, the ESC first (its exit sequence: lowest speed, x, periods 0)."""
        self._opened = False
        task, self._start_task = self._start_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        closers: list[tuple[str, Callable[[], Awaitable[None]]]] = []
        if self.esc is not None:
            closers.append(("ESC link", functools.partial(self.esc.close, "rig closed")))
        if self.servo is not None:
            closers.append(("servo link", self.servo.close))
        if self.mocap is not None:
            closers.append(("motion capture", self.mocap.close))
        if self._emulated is not None and self._owns_emulated:
            closers.append(("emulated rig", functools.partial(asyncio.to_thread,
                                                              self._emulated.close)))
        for name, close in closers:
            try:
                await close()
            except Exception:  # one failing close must not leave the others open
                log.exception("closing the %s failed", name)
        if self.realtime is not None and self.realtime.startswith("SCHED_FIFO"):
            leave_realtime()

    async def stop(self, reason: str) -> None:
        """Stop the motors now (``x`` written before anything else) and keep ``reason``."""
        self._halt(reason)

    def _halt(self, reason: str) -> None:
        self._halted = True
        esc = self.esc
        if esc is not None:
            self._own_stop = reason
            try:
                esc.stop(reason)
            finally:
                self._own_stop = None
        self._stops.append((self.rig_time(), reason))
        log.warning("rospo rig stop at t=%.3f s: %s", self._stops[-1][0], reason)

    # ------------------------------------------------------------------ events from the links

    def _on_esc_event(self, event: ep.Event) -> None:
        if isinstance(event, ep.Stopped) and event.reason != self._own_stop:
            # the ESC session stopped by itself (emergency, stale set-point, serial loss, ...)
            self._halted = True
            reason = self._explain_esc_stop(event.reason)
            self._stops.append((self.rig_time(), reason))
            log.warning("rospo rig: ESC stopped the motors: %s", reason)

    def _explain_esc_stop(self, reason: str) -> str:
        """The ESC session's stop reason, with who missed the deadline when it was a timeout:
        the Flight-Ctrl (motor data) or whoever's command was the oldest (set-point)."""
        try:
            now = asyncio.get_running_loop().time()
        except RuntimeError:
            return reason
        if reason.startswith("no motor data"):
            limit = self.config.safety.telemetry_timeout_s
            return f"{reason}: {self._who_missed('Flight-Ctrl', limit, now)}"
        if reason.startswith("command timeout") and self._setpoint_source is not None:
            # the set-point went stale command_timeout_s before the ramp down ended in this stop
            safety = self.config.safety
            window = safety.command_timeout_s + safety.ramp_down_s
            gap = self._looks.longest_gap(now, window)
            if gap >= 0.5 * safety.command_timeout_s:
                return (f"{reason}: our own loop did not look in time: the rig loop was "
                        f"{gap:.2f} s late (hardware process pid {os.getpid()})")
            agent, at = self._setpoint_source
            loop = f"the rig loop was on time (late by {1e3 * gap:.0f} ms at most)"
            if not self._agents_command:
                return f"{reason}: the excitation fell silent {now - at:.2f} s ago; {loop}"
            # silent, or late: the hardware process hands on a command more than 0.1 s old as
            # one unchanging 0 N, which is nothing new here
            return (f"{reason}: agent {agent} sent no fresh command for {now - at:.2f} s "
                    f"(silent, or late by more than 0.1 s); {loop}")
        return reason

    def _who_missed(self, device: str, limit_s: float, now: float) -> str:
        """hardware.rospo.deadlines.who_missed with what this backend knows."""
        gap = self._looks.longest_gap(now, limit_s)
        loop_wait = None
        if gap >= 0.5 * limit_s and self._loop_cpu is not None:
            loop_wait = self._loop_cpu.waited_s(now, limit_s)
        emulated = self._emulated
        health = getattr(emulated, "health", None)
        try:
            report = health(now, limit_s) if health is not None else None
        except Exception:  # a description must never turn a stop into a crash
            log.debug("emulated rig health unavailable", exc_info=True)
            report = None
        in_process = emulated is not None and health is None
        peer: tuple[str, float] | None = None
        if device == "servo board" and self.esc is not None:
            peer = ("Flight-Ctrl", self.esc.frame_age(now))
        elif device == "Flight-Ctrl" and self.servo is not None:
            peer = ("servo board", self.servo.feedback_age(now))
        return who_missed(device, limit_s, loop_gap_s=gap, loop_wait_s=loop_wait,
                          hardware_pid=os.getpid(), emulator=report, in_process=in_process,
                          serial_peer=peer)

    def _on_models(self, models: ModelDefinitions) -> None:
        if self.mocap is None:
            return
        try:
            self._bodies = self._resolve(self.mocap)
        except MocapError as exc:
            log.error("mocap models changed: %s (keeping the previous rigid-body ids)", exc)

    def _on_frame(self, frame: RigidBodyFrame) -> None:
        bodies = self._bodies
        if bodies is None:
            return
        latency = frame.latency_s if frame.latency_s is not None and 0.0 <= frame.latency_s < 0.1 else 0.0
        self._frame_clock = (frame.time_s + latency, frame.received_at)
        self._frame_seen = frame.received_at
        self._predictions_at = None
        ours = {bodies.platform, *(b for b in bodies.turrets if b is not None)}
        poses = {i: p for i, p in frame.bodies.items() if i in ours}
        self.tracker.update(frame.frame_number, frame.time_s, poses, frame.models_changed)
        pose = poses.get(bodies.platform)
        planar = planar_pose(pose, self.config.mocap.up_axis) if pose is not None else None
        if planar is not None:
            self._platform_pose = planar
            self._platform_seen = frame.received_at

    # ------------------------------------------------------------------ the tick

    async def tick(self, k: int, t: float, commands: dict[int, Vec2] | None) -> RigTick:
        loop = asyncio.get_running_loop()
        loop_now = loop.time()
        behind = self._behind(loop_now, t)
        if behind > CATCH_UP_S:
            # The hardware process catches up late ticks back to back, never returning to the
            # loop: the devices' bytes and Motive's frames would wait unread behind them, and
            # the safety checks below take the devices for silent. Let the loop serve its I/O
            # first (two turns: in the first, this task runs again before the I/O callbacks).
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            loop_now = loop.time()
        self._t, self._t_loop = t, loop_now
        self._looks.look(loop_now, behind)
        self._agents_command = commands is not None
        if self._opened:
            self._sample_cpu(loop_now)
            self._check_safety(loop_now)
        exciting = self._opened and commands is None and self.arm_requested and not self._halted
        # Against an emulated rig the truth is its physics (exact; None until the emulator
        # process's first datagram), else the mocap state, computed once per tick for the
        # excitation and the truth.
        emulated = self._emulated
        exact = emulated.truth_at(loop_now) if emulated is not None and not emulated.closed \
            else None
        blending = self._opened and commands is not None and self.arm_requested and \
            not self._halted and any(w < 1.0 for w in self._command_w.values())
        mocap = self._mocap_state(loop_now) if exciting or blending or exact is None else None
        if exciting:
            commands = self._excitation(t, mocap)
        # Agents still learning (weight < 1) leave their turret (partly) to the excitation.
        self._blend_f = self._excitation(t, mocap) if blending else None
        if self._opened and commands is not None:
            self._take_commands(commands, loop_now)
            self._drive(loop_now)
        meas = {a: self._measure(i, a, loop_now) for i, a in enumerate(self.agents)}
        truth = exact.as_message() if exact is not None else mocap
        return RigTick(k, t, meas, truth, self._status(loop_now))

    def _behind(self, loop_now: float, t: float) -> float:
        """How far this tick is behind its schedule (s): loop time minus rig time against the
        smallest difference seen, i.e. the most punctual tick."""
        offset = loop_now - t
        if self._punctual is None or offset < self._punctual:
            self._punctual = offset
        return offset - self._punctual

    def _sample_cpu(self, loop_now: float) -> None:
        if self._loop_cpu is not None:
            self._loop_cpu.sample(loop_now)
        sample = getattr(self._emulated, "sample", None)
        if sample is not None:
            sample(loop_now)

    def _check_safety(self, loop_now: float) -> None:
        if self._halted:
            return  # stopped for good; the ESC session repeats x while a motor still spins
        reason = self._fault(loop_now)
        if reason is not None:
            self._halt(reason)

    def _fault(self, loop_now: float) -> str | None:
        """Why the motors must stop now, or None."""
        esc, servo = self.esc, self.servo
        if esc is not None and esc.failure is not None:
            return f"ESC link lost: {esc.failure}"
        if servo is not None and servo.failure is not None:
            return f"servo link lost: {servo.failure}"
        if not (self.motors_active or self._start_task is not None):
            return None  # a silent servo board or a lost platform only matter while motors run
        if servo is not None and not servo.link_ok:
            limit = self.config.safety.servo_timeout_s
            return (f"servo link silent (no feedback) for {servo.feedback_age(loop_now):.2f} s "
                    f"(> {limit:g} s): {self._who_missed('servo board', limit, loop_now)}")
        age = self.platform_age_s(loop_now)
        limit = self.config.safety.mocap_timeout_s
        if not math.isfinite(age):
            return "mocap: platform never tracked"
        if age > limit:
            untracked = f"mocap: platform untracked for {age:.2f} s (> {limit:g} s)"
            frames_age = loop_now - self._frame_seen
            if frames_age <= 0.5 * limit:
                # frames flow: Motive itself says the platform is not tracked (occlusion, out
                # of the volume), nobody was late
                return (f"{untracked}: Motive's frames say it is not tracked (last frame "
                        f"{1e3 * frames_age:.0f} ms ago)")
            return (f"{untracked}, no frame for {frames_age:.2f} s: "
                    f"{self._who_missed('Motive', limit, loop_now)}")
        return None

    def _excitation(self, t: float, truth: Mapping[str, object] | None
                    ) -> dict[int, Vec2] | None:
        """Open-loop forces (N, world) from the excitation and the mocap state ``truth``."""
        if truth is None:
            return None
        p_c: list[float] = truth["p_c"]  # type: ignore[assignment]
        if self._excitation_t0 is None:
            self._excitation_t0 = t
            self._excitation_home = (p_c[0], p_c[1])
        p = self.excitation_profile
        s = t - self._excitation_t0
        w_d, dw_d = p.rate(s)
        m, J = self.config.platform.mass_kg, self.config.platform.inertia_kg_m2
        v_c: list[float] = truth["v_c"]  # type: ignore[assignment]
        omega: float = truth["omega"]  # type: ignore[assignment]
        theta: float = truth["theta"]  # type: ignore[assignment]
        z_c: list[float] = truth["z_c"]  # type: ignore[assignment]
        z: list[list[float]] = truth["z"]  # type: ignore[assignment]
        arms = [(zi[0] + z_c[0], zi[1] + z_c[1]) for zi in z]
        neutral = [(math.cos(theta + zero), math.sin(theta + zero))
                   for zero in self.config.servo.zero_offsets_rad]
        push = p.push(s, len(arms))
        e = sideways(arms, neutral)
        home = self._excitation_home
        F = (sum(a * d[0] for a, d in zip(push, e)) - m * (p.k_v * v_c[0] + p.k_p * (p_c[0] - home[0])),
             sum(a * d[1] for a, d in zip(push, e)) - m * (p.k_v * v_c[1] + p.k_p * (p_c[1] - home[1])))
        tau = J * (dw_d + p.k_omega * (w_d - omega))
        forces_world = allocate_pushing_forces(F, tau, arms, neutral, push)
        return dict(zip(self.agents, forces_world, strict=True))

    def _take_commands(self, commands: Mapping[int, Vec2], loop_now: float) -> None:
        for agent, value in commands.items():
            if value is self._command_obj.get(agent):
                continue  # the object passed last tick: no new command from this agent
            self._command_obj[agent] = value
            if agent not in self._last_meas:
                self._rejections.add("unknown_agent", repr(agent))
                continue
            try:
                f, weight = command_parts(value)
            except CommandError as exc:
                self._rejections.add(exc.reason, f"agent {agent}: {exc}")
                continue
            self._command_f[agent] = f
            self._command_w[agent] = weight
            self._command_t[agent] = loop_now

    def _drive(self, loop_now: float) -> None:
        if not self.arm_requested or self._halted or len(self._command_f) < len(self.agents):
            return
        esc, servo = self.esc, self.servo
        assert esc is not None and servo is not None
        yaw = self._yaw_now(loop_now)
        if yaw is None or self.platform_age_s(loop_now) > self.config.safety.mocap_timeout_s:
            return  # no heading, no direction: nothing is commanded (and nothing starts)
        speeds, angles = self._inverse(yaw)
        channels = self.config.servo.channels
        servo_angles = [0.0] * sp.SERVOS
        for channel, angle in zip(channels, angles, strict=True):
            servo_angles[channel - 1] = angle
        servo.set_angles(servo_angles)
        if esc.phase is ep.Phase.IDLE and self._start_task is None:
            if servo.feedback is None or not servo.link_ok:
                return  # motors start once the servo board's feedback flows, as mocap does
            self._start_task = asyncio.get_running_loop().create_task(self._start_motors())
        if esc.phase in (ep.Phase.STARTING, ep.Phase.RUNNING):
            agent = min(self.agents, key=self._command_t.__getitem__)
            oldest = self._command_t[agent]
            # the session's set-point age is the oldest agent's command age: a silent agent
            # makes the whole rig ramp down command_timeout_s after its last command (kept: a
            # command timeout names it, as it was when the ramp down froze the set-points)
            self._setpoint_source = (agent, oldest)
            esc.session.set_speeds(speeds, oldest)

    def _inverse(self, yaw: float) -> tuple[list[float], list[float]]:
        """Rotor speeds and servo angles for the agents' forces (blended with the excitation by
        their weights), spread within the turrets' reach by internal forces first
        (hardware.allocation)."""
        servo = self.servo
        feedback = servo.feedback if servo is not None else None
        blend = self._blend_f
        wanted = [blended(self._command_f[a], self._command_w.get(a, 1.0),
                          blend.get(a) if blend else None) for a in self.agents]
        c, s = math.cos(yaw), math.sin(yaw)
        positions = [(c * x - s * y, s * x + c * y)
                     for x, y in self.config.platform.turret_offsets_m]
        zeros = self.config.servo.zero_offsets_rad
        allocation = allocate(wanted, positions, yaw, self.models, offsets=zeros)
        if allocation.saturated:
            self.limited_commands["allocation"] += 1
        speeds: list[float] = []
        angles: list[float] = []
        for i, f in enumerate(allocation.forces):
            channel = self.config.servo.channels[i]
            now = feedback.position_rad[channel - 1] if feedback is not None else 0.0
            command = forces.turret_command(f, yaw + zeros[i], self.models[i], now)
            if command.limited is not None:
                self.limited_commands[command.limited] += 1
            speeds.append(command.rotor_hz)
            angles.append(command.servo_rad)
        return speeds, angles

    async def _start_motors(self) -> None:
        esc = self.esc
        assert esc is not None
        try:
            await esc.start()
            log.info("rospo rig: all motors spinning")
        except (ep.EscError, SerialLinkError) as exc:
            # the ESC session has already stopped and recorded why (Stopped event)
            log.error("rospo rig: motor start failed: %s", exc)
            self._halted = True
        finally:
            self._start_task = None

    # ------------------------------------------------------------------ measurements

    def _rotor_hz(self, i: int) -> float | None:
        if self.esc is None:
            return None
        data = self.esc.motors.get(self.config.esc.motors[i])
        return None if data is None else data.speed_hz

    def _servo_rad(self, i: int) -> float | None:
        feedback = self.servo.feedback if self.servo is not None else None
        if feedback is None:
            return None
        return feedback.position_rad[self.config.servo.channels[i] - 1]

    def _frames_now(self, loop_now: float) -> float | None:
        """The frames' time base (s) at loop time ``loop_now``: the last frame's capture time
        plus Motive's own latency plus the time since it arrived."""
        if self._frame_clock is None:
            return None
        frame_t, received = self._frame_clock
        return frame_t + max(0.0, loop_now - received)

    def _predicted(self, turret: int | None, loop_now: float
                   ) -> tuple[Vec2, Vec2, float] | None:
        """(position, velocity, platform yaw) now of a turret body (the platform's origin for
        None), the line fits carried forward to the tick (pose_velocity.predict_rigid)."""
        if self._predictions_at != loop_now:
            self._predictions_at = loop_now
            self._predictions.clear()
        if turret not in self._predictions:
            self._predictions[turret] = self._predict(turret, loop_now)
        return self._predictions[turret]

    def _predict(self, turret: int | None, loop_now: float
                 ) -> tuple[Vec2, Vec2, float] | None:
        bodies = self._bodies
        t_now = self._frames_now(loop_now)
        if bodies is None or t_now is None:
            return None
        platform = self.tracker.latest.get(bodies.platform)
        if platform is None:
            return None
        point = self.tracker.latest.get(turret) if turret is not None else None
        if turret is not None and point is None:
            return None
        # never further ahead than a frame gap the safety checks allow
        t_now = min(t_now, platform.t_latest + self.config.safety.mocap_timeout_s)
        return predict_rigid(platform, point, t_now)

    def _yaw_now(self, loop_now: float) -> float | None:
        predicted = self._predicted(None, loop_now)
        if predicted is not None:
            return predicted[2]
        return self._platform_pose.yaw if self._platform_pose is not None else None

    def _measure(self, i: int, agent: int, loop_now: float) -> AgentMeasurement:
        last = self._last_meas[agent]
        f = last.f
        w, s = self._rotor_hz(i), self._servo_rad(i)
        yaw = self._yaw_now(loop_now)
        if w is None:
            self.stale[STALE_NO_MOTOR_DATA] += 1
        elif s is None:
            self.stale[STALE_NO_SERVO_FEEDBACK] += 1
        elif yaw is None:
            self.stale[STALE_NO_YAW] += 1
        else:
            f = forces.turret_force_world(w, s, yaw + self.config.servo.zero_offsets_rad[i],
                                          self.config.platform.thrust_coefficient)
        vel = self._contact_velocity(i, loop_now)
        if vel is None:
            self.stale[STALE_NO_VELOCITY] += 1
            vel = last.vel
        meas = AgentMeasurement(f, vel)
        self._last_meas[agent] = meas
        return meas

    def _contact_velocity(self, i: int, loop_now: float) -> Vec2 | None:
        bodies = self._bodies
        if bodies is None:
            return None
        turret = bodies.turrets[i]
        if turret is not None:
            predicted = self._predicted(turret, loop_now)
            if predicted is not None:
                return predicted[1]
        predicted = self._predicted(None, loop_now)
        if predicted is None:
            return None
        if turret is not None:
            self.stale[VELOCITY_FROM_PLATFORM] += 1
        platform = self.tracker.latest[bodies.platform]
        (vx, vy), yaw = predicted[1], predicted[2]
        return point_velocity(vx, vy, platform.omega, yaw, self.config.platform.turret_offsets_m[i])

    def _mocap_state(self, loop_now: float) -> dict[str, object] | None:
        """The load's state now, from the line fits carried forward to the tick."""
        bodies = self._bodies
        origin = self._predicted(None, loop_now)
        if origin is None or bodies is None:
            return None
        platform = self.tracker.latest[bodies.platform]
        (ox, oy), (vx, vy), yaw = origin
        p = self.config.platform
        c, s = math.cos(yaw), math.sin(yaw)

        def body_to_world(r: Vec2) -> Vec2:
            return ox + c * r[0] - s * r[1], oy + s * r[0] + c * r[1]

        p_c = body_to_world(p.com_offset_m)
        v_c = point_velocity(vx, vy, platform.omega, yaw, p.com_offset_m)
        contacts = []
        for i, turret in enumerate(bodies.turrets):
            predicted = self._predicted(turret, loop_now) if turret is not None else None
            contacts.append(predicted[0] if predicted is not None
                            else body_to_world(p.turret_offsets_m[i]))
        n = len(contacts)
        g = (sum(q[0] for q in contacts) / n, sum(q[1] for q in contacts) / n)
        return {
            "p_c": [p_c[0], p_c[1]],
            "theta": math.remainder(yaw, 2.0 * math.pi),
            "v_c": [v_c[0], v_c[1]],
            "omega": platform.omega,
            "contacts": [[q[0], q[1]] for q in contacts],
            "m": p.mass_kg,
            "J": p.inertia_kg_m2,
            "z_c": [g[0] - p_c[0], g[1] - p_c[1]],
            "z": [[q[0] - g[0], q[1] - g[1]] for q in contacts],
        }

    def _status(self, loop_now: float) -> dict[str, object]:
        rotor = [self._rotor_hz(i) for i in range(len(self.agents))]
        servo = [self._servo_rad(i) for i in range(len(self.agents))]
        tracked = self.platform_age_s(loop_now) <= self.config.safety.mocap_timeout_s
        # a fault ends the run (hardware/process.py): only a stop is one, not "not tracked yet"
        fault = self._stops[0][1] if self._stops else None
        esc = self.esc
        return {
            "rotor_hz": [w or 0.0 for w in rotor],
            "servo_rad": [a or 0.0 for a in servo],
            "battery_v": esc.battery_v if esc is not None else None,
            "armed": bool(esc is not None and esc.armed),
            "fault": fault,
            "rig": RIG_NAME,
            "phase": esc.phase.value if esc is not None else "closed",
            "tracked": tracked,
            "realtime": self.realtime,
            # the 1 kHz command metronome: periods, late ones (> 1.5 ms), the longest (ms)
            "esc_commands": ({"periods": esc.tick_stats.periods, "late": esc.tick_stats.late,
                              "max_ms": 1e3 * esc.tick_stats.max_interval_s}
                             if esc is not None else None),
        }
