"""An emulated ROSPO rig: fake Flight-Ctrl and Arduino on pseudo-terminals, a fake Motive on UDP.

For everyone without the rig: the real backend (:class:`~hardware.rospo.rig.RospoRig`) with its
real drivers runs against

* an emulated Flight-Ctrl (:class:`~hardware.rospo.emulated_devices.FlightCtrlModel`: tk3, motor
  data at the period the host asks for — 100 Hz by default, 50–100 Hz on the real one) and an
  emulated servo board (:class:`~hardware.rospo.emulated_devices.ServoBoardModel`, feedback at
  50 Hz), each served on its own pseudo-terminal;
* an emulated Motive (:class:`~hardware.rospo.emulated_motive.EmulatedMotive`) streaming NatNet
  on loopback at ``mocap_rate_hz`` (120 Hz) with Gaussian pose noise (``position_noise_m``,
  ``orientation_noise_deg``) in the configured up axis and NatNet version;
* all driven by the frictionless platform (:class:`~hardware.sim.platform.PlatformPhysics`,
  profile ``ideal``, the configuration's mass, inertia and geometry): the rotor speeds the fake
  Flight-Ctrl spins at and the servo angles the fake Arduino drives go into the physics (the
  actuator dynamics are the device models' own: rotor time constant 50 ms, servo slew 360°/s);
  the physics' platform and turret poses go out through the fake Motive.

How the endpoints are resolved (``deploy/rig/emulated.toml``): ``port = "emulated"`` in
``[esc]`` and ``[servo]`` is replaced by the pty path (``/dev/pts/N``) of that device, and
``command_port = 0`` in ``[mocap]`` by the UDP port the fake Motive bound on ``server``
(which must be a local address, normally 127.0.0.1). A port given explicitly is used as is
(a fixed UDP port, or a pty path is refused: the devices always get new ptys).
:attr:`EmulatedRig.config` is the configuration with those values filled in.

Use from Python: ``rig = start_emulated_rig(config)`` (threads of the calling process: one per
pty, one for Motive and the physics; returns when everything listens), ``rig.config`` for the
backend, ``rig.close()`` — what the tests do, to reach into the device models. From a shell::

    python -m hardware.rospo.emulated_rig --config deploy/rig/emulated.toml [--write-config F]
        [--truth-to HOST:PORT] [--exit-with-parent] [--priority N]

prints the endpoints (and writes the resolved configuration for another process, e.g.
``agents hardware --rig rospo --rig-config F``), then runs until SIGINT/SIGTERM. This is how
:class:`~hardware.rospo.rig.RospoRig` runs it when its configuration still says "emulated"
(`hardware.rospo.emulated_process`), with the exact truth sent back over loopback UDP
(`hardware.rospo.truth_link`). ``--priority N`` gives every thread of the process the scheduling
separate hardware would have (:func:`hardware.realtime.device_priority`: ``SCHED_FIFO`` N, else
nice -10, else normal, quietly): real devices never wait for the host's CPU, and an emulator
starved by the host's ordinary processes (agents, router, a busy loop) stops answering for
tenths of a second — which the rig's safety timeouts then rightly take for a dead device.

The physics steps at 1 kHz of wall-clock time (exactly to each frame's time, so the poses carry
no timing jitter of their own; behind time, in at most :data:`MAX_SUBSTEPS` longer steps);
motor data, servo feedback and frames flow on their own clocks.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from hardware.forces import ThrustModel
from hardware.realtime import MAX_PRIORITY, device_priority
from hardware.rospo.config import (
    EMULATED_PORT,
    RigConfig,
    RigConfigError,
    load_rig_config,
)
from hardware.rospo.config_toml import rig_config_to_toml
from hardware.rospo.emulated_devices import (
    FlightCtrlModel,
    FlightCtrlModelConfig,
    PtyServer,
    ServoBoardModel,
    run_on_pty,
)
from hardware.rospo.emulated_motive import EmulatedMotive, EmulatorConfig
from hardware.rospo.truth_link import encode_truth
from hardware.sim.load import LoadParams, Truth
from hardware.sim.platform import PlatformPhysics, PlatformProfile

log = logging.getLogger(__name__)

PHYSICS_STEP_S = 0.001
"""Physics step (s) while on time; the loop also steps exactly to every frame time."""

MAX_SUBSTEPS = 10
"""At most this many steps per advance: a rig thread that fell behind (a loaded machine) catches
up in longer RK4 steps instead of a burst of 1 ms ones, which would hold the GIL and starve the
drivers' I/O threads into falling further behind."""

START_TIMEOUT_S = 5.0


class EmulatedRigError(RuntimeError):
    """The emulated rig could not start (one-line message)."""


@dataclass(frozen=True)
class Endpoints:
    """Where the emulated devices listen."""

    esc_port: str
    servo_port: str
    mocap_host: str
    mocap_port: int

    def describe(self, config: RigConfig) -> list[str]:
        m = config.mocap
        version = ".".join(map(str, config.emulate.natnet_version[:2]))
        return [f"esc: {self.esc_port} ({config.esc.baud} baud, motors {list(config.esc.motors)})",
                f"servo: {self.servo_port} ({config.servo.baud} baud)",
                f"mocap: {self.mocap_host}:{self.mocap_port} (NatNet {version}, "
                f"{config.emulate.mocap_rate_hz:g} Hz, {m.up_axis.upper()}-up, {m.mode})"]


def rigid_bodies(config: RigConfig) -> tuple[int, tuple[int, ...], dict[int, str]]:
    """Streaming ids of the platform and the turrets, and the id -> name map Motive serves.

    Bodies named in the configuration get the lowest ids not used by a numeric reference;
    bodies given by id get a name (``platform``, ``turret<i>``)."""
    m = config.mocap
    refs = [m.platform, *m.turrets]
    used = {r for r in refs if isinstance(r, int)}
    free = (i for i in range(1, 10_000) if i not in used)
    ids: list[int] = []
    names: dict[int, str] = {}
    for index, ref in enumerate(refs):
        default = "platform" if index == 0 else f"turret{index}"
        body = ref if isinstance(ref, int) else next(free)
        ids.append(body)
        names[body] = ref if isinstance(ref, str) else default
    return ids[0], tuple(ids[1:]), names


def _quat_yaw(yaw: float) -> tuple[float, float, float, float]:
    """Z-up quaternion (qx, qy, qz, qw) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


@dataclass
class _Visibility:
    """Which bodies the fake Motive currently sees (tests hide the platform)."""

    hidden: set[int] = field(default_factory=set)


class EmulatedRig:
    """Emulated Flight-Ctrl, servo board and Motive around one simulated platform.

    Build with :func:`start_emulated_rig`. ``flight_ctrl`` / ``servo_board`` are the device
    models (hold ``esc_server.lock`` / ``servo_server.lock`` to read or poke them), ``physics``
    the platform (hold :attr:`lock`), ``motive`` the fake server (owned by the rig's thread).
    """

    def __init__(self, config: RigConfig) -> None:
        if not config.emulate.enabled:
            raise EmulatedRigError(f"{config.source}: [emulate] enabled is false: "
                                   f"nothing to emulate")
        for section, port in (("esc", config.esc.port), ("servo", config.servo.port)):
            if port != EMULATED_PORT:
                raise EmulatedRigError(f"{config.source}: [{section}] port must be "
                                       f"{EMULATED_PORT!r} for the emulated rig, got {port!r}")
        self.requested = config
        p = config.platform
        com = p.com_offset_m
        offsets = tuple((x - com[0], y - com[1]) for x, y in p.turret_offsets_m)
        params = LoadParams(mass=p.mass_kg, inertia=p.inertia_kg_m2, contacts=offsets)
        # frictionless, actuators as the device models drive them (no second lag), no noise of
        # its own (the fake Motive adds it), the configured thrust coefficient
        profile = dataclasses.replace(PlatformProfile.ideal(),
                                      thrust=ThrustModel.unlimited(p.thrust_coefficient))
        self.physics = PlatformPhysics(params, offsets, profile, config.emulate.seed)
        self._physics_t0: float | None = None  # monotonic time of physics time 0
        self.lock = threading.Lock()
        self.flight_ctrl = FlightCtrlModel(FlightCtrlModelConfig(motors=max(config.esc.motors)))
        self.servo_board = ServoBoardModel()
        self.platform_id, self.turret_ids, self.body_names = rigid_bodies(config)
        self.visibility = _Visibility()
        self.esc_server: PtyServer | None = None
        self.servo_server: PtyServer | None = None
        self.motive: EmulatedMotive | None = None
        self.endpoints: Endpoints | None = None
        self.config: RigConfig = config
        self.physics_steps = 0
        self.frames = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._closed = False

    # ---------------------------------------------------------------- what tests and tools read

    def truth(self) -> Truth:
        with self.lock:
            return self.physics.truth()

    def snapshot(self) -> tuple[float | None, Truth]:
        """The physics' latest state and the ``time.monotonic()`` instant it describes (None
        before the physics started)."""
        with self.lock:
            truth = self.physics.truth()
            origin = self._physics_t0
        return (None if origin is None else origin + truth.t), truth

    def truth_at(self, when: float) -> Truth:
        """The platform's state at ``time.monotonic()`` instant ``when``: the physics runs
        behind the clock by up to a step (and a busy thread), so its latest state is carried
        to that instant (:meth:`Truth.advanced`)."""
        at, truth = self.snapshot()
        return truth if at is None else truth.advanced(when - at)

    def platform_yaw(self) -> float:
        with self.lock:
            return self.physics.pose[2]

    def rotor_speeds_hz(self) -> dict[int, float]:
        """Rotor speed per ESC motor id (Hz), as the fake Flight-Ctrl spins them."""
        assert self.esc_server is not None
        with self.esc_server.lock:
            return self.flight_ctrl.rotor_speed_hz

    def servo_angles_rad(self) -> list[float]:
        """Servo angles of channels 1-4 (rad from neutral), as the fake board drives them."""
        assert self.servo_server is not None
        with self.servo_server.lock:
            return self.servo_board.servo_angle_rad

    @property
    def closed(self) -> bool:
        return self._closed

    def hide(self, body: int, hidden: bool = True) -> None:
        """Make Motive lose (or find again) a rigid body: its frames say "not tracked"."""
        with self.lock:
            if hidden:
                self.visibility.hidden.add(body)
            else:
                self.visibility.hidden.discard(body)

    # ---------------------------------------------------------------- life cycle

    def start(self) -> EmulatedRig:
        cfg = self.requested
        esc_baud = cfg.esc.baud if isinstance(cfg.esc.baud, int) else 500_000
        try:
            self.esc_server = run_on_pty(self.flight_ctrl, baud=esc_baud, seed=cfg.emulate.seed)
            self.servo_server = run_on_pty(self.servo_board, baud=cfg.servo.baud,
                                           seed=cfg.emulate.seed + 1)
        except (OSError, ValueError) as exc:
            self.close()
            raise EmulatedRigError(f"cannot open a pseudo-terminal for the emulated devices: "
                                   f"{exc}") from None
        self._thread = threading.Thread(target=self._thread_main, name="emulated-rig",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            self.close()
            raise EmulatedRigError("the emulated Motive did not start within "
                                   f"{START_TIMEOUT_S:g} s")
        if self._error is not None:
            error = self._error
            self.close()
            raise EmulatedRigError(f"emulated Motive on {cfg.mocap.server}:"
                                   f"{cfg.mocap.command_port}: {error}") from None
        assert self.motive is not None
        host, port = self.motive.command_address
        self.endpoints = Endpoints(self.esc_server.path, self.servo_server.path, host, port)
        self.config = cfg.with_endpoints(self.esc_server.path, self.servo_server.path, host, port)
        log.info("emulated rig up: %s", "; ".join(self.endpoints.describe(self.config)))
        return self

    def close(self) -> None:
        """Stop Motive and the physics, close the ptys (idempotent)."""
        if self._closed:
            return
        self._closed = True
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        for server in (self.esc_server, self.servo_server):
            if server is not None:
                server.close()

    def __enter__(self) -> EmulatedRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- the rig's thread

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start(); the thread must not die silently
            if not self._ready.is_set():
                self._error = exc
                self._ready.set()
            else:
                log.exception("emulated rig stopped on an error")

    async def _main(self) -> None:
        cfg = self.requested
        e = cfg.emulate
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        motive = EmulatedMotive(
            EmulatorConfig(
                host=cfg.mocap.server,
                command_port=cfg.mocap.command_port,
                natnet_version=tuple(e.natnet_version),  # type: ignore[arg-type]
                clock_frequency_hz=10_000_000,
                # no stream task of its own: frames are emitted below, each right after the
                # physics reached its time (the rate is set once started, see below)
                rate_hz=None,
                rigid_bodies=self.body_names,
                up_axis=cfg.mocap.up_axis,
                position_noise_m=e.position_noise_m,
                orientation_noise_rad=e.orientation_noise_rad,
                seed=e.seed,
                multicast_group=cfg.mocap.multicast_group if cfg.mocap.mode == "multicast" else None,
                multicast_port=cfg.mocap.data_port,
                multicast_interface=(cfg.mocap.interface if cfg.mocap.interface != "0.0.0.0"
                                     else "127.0.0.1"),
            ),
            self._poses,
        )
        try:
            await motive.start()
        except OSError as exc:
            raise EmulatedRigError(exc.strerror or str(exc)) from None
        # frame k carries the time k / rate_hz (and "FrameRate" answers it) from now on
        motive.config.rate_hz = e.mocap_rate_hz
        self.motive = motive
        self._ready.set()
        try:
            await self._run_physics(motive, e.mocap_rate_hz)
        finally:
            await motive.close()

    async def _run_physics(self, motive: EmulatedMotive, rate_hz: float) -> None:
        """Step the physics to wall-clock time; at every frame time emit one frame."""
        assert self._stop is not None
        loop = asyncio.get_running_loop()
        frame_period = 1.0 / rate_hz
        t0 = loop.time()
        with self.lock:
            self._physics_t0 = t0  # the loop's clock is time.monotonic(), as every loop's here
        t_phys = 0.0
        frame = 0
        while not self._stop.is_set():
            now = loop.time() - t0
            next_frame_t = frame * frame_period
            target = min(now, next_frame_t)
            if target > t_phys:
                self._advance(target - t_phys)
                t_phys = target
            if t_phys >= next_frame_t:
                motive.emit_frame()
                self.frames += 1
                frame += 1
                continue  # a late frame is followed at once by the next one if it is due too
            wait = min(PHYSICS_STEP_S, next_frame_t - now)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stop.wait(), max(wait, 0.0))

    def _advance(self, dt: float) -> None:
        """Advance the physics by dt (s) under the devices' present rotor speeds and servo angles."""
        cfg = self.requested
        assert self.esc_server is not None and self.servo_server is not None
        with self.esc_server.lock:
            speeds = self.flight_ctrl.rotor_speed_hz
        with self.servo_server.lock:
            angles = self.servo_board.servo_angle_rad
        rotor = [speeds.get(m, 0.0) for m in cfg.esc.motors]
        servo = [cfg.servo.zero_offsets_rad[i] + angles[ch - 1]
                 for i, ch in enumerate(cfg.servo.channels)]
        steps = min(MAX_SUBSTEPS, max(1, math.ceil(dt / PHYSICS_STEP_S - 1e-9)))
        with self.lock:
            for _ in range(steps):
                self.physics.step(dt / steps, rotor, servo)
            self.physics_steps += steps

    def _poses(self, t: float) -> Mapping[int, tuple]:
        """The fake Motive's pose callback: platform rigid body (at its configured origin, the
        CoM being at ``com_offset_m`` from it) and turrets (yaw: platform yaw + servo), Z-up."""
        p = self.requested.platform
        with self.lock:
            x, y, yaw = self.physics.pose
            contacts = self.physics.load.contact_positions()
            servo = list(self.physics.servo_rad)
            hidden = set(self.visibility.hidden)
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy = p.com_offset_m
        origin = (x - (c * cx - s * cy), y - (s * cx + c * cy))
        out: dict[int, tuple] = {
            self.platform_id: (origin[0], origin[1], 0.1, *_quat_yaw(yaw),
                               self.platform_id not in hidden)}
        for body, (px, py), angle in zip(self.turret_ids, contacts, servo):
            out[body] = (px, py, 0.15, *_quat_yaw(yaw + angle), body not in hidden)
        return out


def start_emulated_rig(config: RigConfig) -> EmulatedRig:
    """Start the emulated devices for ``config`` (``[emulate] enabled = true``, ports
    "emulated"); returns when they listen. Raises :class:`EmulatedRigError`."""
    return EmulatedRig(config).start()


# -------------------------------------------------------------------------------- command line

TRUTH_PERIOD_S = 0.002
"""Truth snapshots to another process every 2 ms: the receiver carries the newest to its tick's
instant (:meth:`Truth.advanced`, exact for rates, first order over at most ~2 ms for positions)."""


def _udp_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class _TruthSender:
    """The emulated platform's state as truth datagrams (best effort: a full socket buffer or
    an absent receiver loses a snapshot, the next one supersedes it)."""

    def __init__(self, rig: EmulatedRig, address: tuple[str, int]) -> None:
        self._rig = rig
        self._address = address
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.failed = 0

    def send(self) -> None:
        at, truth = self._rig.snapshot()
        if at is None:
            return
        try:
            self._sock.sendto(encode_truth(at, truth), self._address)
        except OSError as exc:
            self.failed += 1
            if self.failed == 1:
                log.warning("truth datagram to %s:%d not sent: %s", *self._address, exc)


def main(argv: list[str] | None = None) -> int:
    """``python -m hardware.rospo.emulated_rig --config FILE [--write-config OUT]``."""
    parser = argparse.ArgumentParser(
        prog="python -m hardware.rospo.emulated_rig",
        description="Serve an emulated ROSPO rig (Flight-Ctrl and servo board on ptys, Motive on "
                    "UDP) until interrupted.")
    parser.add_argument("--config", required=True, help="rig TOML with [emulate] enabled = true")
    parser.add_argument("--write-config", metavar="OUT",
                        help="write the configuration with the resolved endpoints to OUT")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: run until interrupted)")
    parser.add_argument("--truth-to", metavar="HOST:PORT", type=_udp_address,
                        help="send the platform's exact state, every 2 ms, as UDP datagrams "
                             "(hardware/rospo/truth_link.py) to HOST:PORT")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one is gone")
    parser.add_argument("--priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority (1-99) for the devices' threads, as separate "
                             "hardware would have; 0 = only a lower nice value; either only "
                             "where permitted (default: neither)")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    if args.priority is not None and not 0 <= args.priority <= MAX_PRIORITY:
        parser.error(f"--priority must be 0-{MAX_PRIORITY}, got {args.priority}")
    parent = os.getppid()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        config = load_rig_config(args.config)
        rig = start_emulated_rig(config)
    except (RigConfigError, EmulatedRigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: done.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert rig.endpoints is not None
        # after start: every device thread exists now (threads made later inherit it)
        scheduling = device_priority(args.priority) if args.priority is not None else None
        print("emulated rig ready", flush=True)
        for line in rig.endpoints.describe(rig.config):
            print(line, flush=True)
        if scheduling is not None:
            print(f"scheduling: {scheduling}", flush=True)
        if args.write_config:
            try:
                with open(args.write_config, "w", encoding="utf-8") as f:
                    f.write(rig_config_to_toml(rig.config))
            except OSError as exc:
                print(f"error: cannot write {args.write_config}: {exc.strerror or exc}",
                      file=sys.stderr)
                return 2
            print(f"config: {args.write_config}", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        sender = _TruthSender(rig, args.truth_to) if args.truth_to else None
        while not done.wait(TRUTH_PERIOD_S if sender else 0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
            if args.exit_with_parent and os.getppid() != parent:
                log.warning("the parent process is gone: stopping")
                break
            if sender is not None:
                sender.send()
    finally:
        rig.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("emulated rig stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
