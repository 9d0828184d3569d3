"""A fake OptiTrack Motive NatNet server on asyncio UDP, for tests and emulated rigs.

It answers CONNECT / DISCOVERY with SERVERINFO (chosen NatNet version and clock frequency),
REQUEST_MODELDEF with the rigid-body definitions, ECHO requests with its tick clock,
REQUEST "FrameRate", and streams FRAMEOFDATA at ``rate_hz`` to every unicast client that
connected (or, with ``multicast_group`` set, to that group instead), built by the codec of
:mod:`hardware.rospo.natnet` in the chosen version.

Poses come from ``poses(t) -> {id: (x, y, z, qx, qy, qz, qw, tracked)}`` in a **Z-up** world
(x, y on the floor, t in s on the emulator's frame time base). With ``up_axis="y"`` they are
sent the way a Y-up Motive would: X = x, Y = z, Z = -y and q' = q_M q q_M* with q_M the -90°
rotation about x, so the floor mapping of :mod:`hardware.pose_velocity` is exercised.
Optional Gaussian position / orientation noise and randomly dropped or untracked frames are
drawn from a seeded generator.

Frame k (from 0) has time ``t = k / rate_hz`` (or / 120 when streaming is manual): its
timestamp, its mid-exposure stamp ``tick0 + t * clock_frequency_hz``, and data-received /
transmit stamps 0.5 ms / 5.4 ms after that (the latency seen in the real capture).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import socket
import struct
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from hardware.rospo import natnet
from hardware.rospo.natnet import (
    FrameOfData,
    ModelDefinitions,
    NatNetError,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
)

log = logging.getLogger(__name__)

PoseTuple = Sequence[float | bool]
PoseCallback = Callable[[float], Mapping[int, PoseTuple]]

_Y_UP = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
"""q_M: the -90° rotation about x taking Z-up coordinates to Y-up ones (x, z, -y)."""

TICK0 = 1_000_000_000
"""Mid-exposure stamp of frame 0, so that stamps are never zero."""


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product a ⊗ b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def z_up_to_y_up(
    position: Sequence[float], orientation: Sequence[float]
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """A Z-up pose expressed in Motive's default Y-up world: (x, z, -y), q_M q q_M*."""
    x, y, z = position
    conj = (-_Y_UP[0], -_Y_UP[1], -_Y_UP[2], _Y_UP[3])
    q = _quat_mul(_quat_mul(_Y_UP, tuple(orientation)), conj)
    return (x, z, -y), q


def static_poses(poses: Mapping[int, PoseTuple]) -> PoseCallback:
    """A pose callback returning the same poses at every time."""
    fixed = dict(poses)
    return lambda t: fixed


@dataclass
class EmulatorConfig:
    """The fake server's behaviour. ``command_port`` 0 picks a free port (see
    :attr:`EmulatedMotive.command_address`); ``rate_hz`` None streams nothing by itself (frames
    only by :meth:`EmulatedMotive.emit_frame`)."""

    host: str = "127.0.0.1"
    command_port: int = 0
    natnet_version: tuple[int, int, int, int] = (3, 1, 0, 0)
    app_name: str = "Motive"
    app_version: tuple[int, int, int, int] = (2, 3, 0, 0)
    clock_frequency_hz: int = 10_000_000
    rate_hz: float | None = 120.0
    rigid_bodies: Mapping[int, str] = field(default_factory=lambda: {1: "platform"})
    up_axis: Literal["y", "z"] = "z"
    position_noise_m: float = 0.0
    orientation_noise_rad: float = 0.0
    drop_probability: float = 0.0
    untracked_probability: float = 0.0
    seed: int = 0
    multicast_group: str | None = None
    multicast_port: int = 1511
    multicast_interface: str = "127.0.0.1"
    client_timeout_s: float | None = 10.0
    start_frame: int = 1

    def __post_init__(self) -> None:
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"up_axis must be 'y' or 'z', not {self.up_axis!r}")
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0 or None, not {self.rate_hz}")
        for name in ("drop_probability", "untracked_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")


class _ServerEndpoint(asyncio.DatagramProtocol):
    def __init__(self, server: EmulatedMotive) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.server._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("emulated Motive socket error: %s", exc)


class EmulatedMotive:
    """The fake Motive. ``async with EmulatedMotive(cfg, poses) as motive:`` or start/close."""

    def __init__(self, config: EmulatorConfig | None = None, poses: PoseCallback | None = None):
        self.config = config or EmulatorConfig()
        self.poses: PoseCallback = poses or static_poses(
            {i: (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, True) for i in self.config.rigid_bodies}
        )
        self.version = self.config.natnet_version
        self.rigid_bodies: dict[int, str] = dict(self.config.rigid_bodies)
        self.clients: dict[tuple, float] = {}
        self.rejected: Counter[str] = Counter()
        self.requests: Counter[str] = Counter()
        self.frames_sent = 0
        self.frames_dropped = 0
        self.pose_errors = 0
        self._rng = random.Random(self.config.seed)
        self._index = 0
        self._models_changed = False
        self._last_sent: dict[int, tuple[tuple[float, float, float], tuple[float, ...]]] = {}
        self._last_packet: bytes | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._multicast: socket.socket | None = None
        self._stream_task: asyncio.Task[None] | None = None

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> EmulatedMotive:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        cfg = self.config
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _ServerEndpoint(self), local_addr=(cfg.host, cfg.command_port)
        )
        if cfg.multicast_group:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(
                socket.IPPROTO_IP,
                socket.IP_MULTICAST_IF,
                socket.inet_aton(cfg.multicast_interface),
            )
            sock.setblocking(False)
            self._multicast = sock
        if cfg.rate_hz is not None:
            self._stream_task = asyncio.create_task(self._stream(cfg.rate_hz))

    async def close(self) -> None:
        if self._stream_task is not None:
            self._stream_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._stream_task
            self._stream_task = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._multicast is not None:
            self._multicast.close()
            self._multicast = None

    @property
    def command_address(self) -> tuple[str, int]:
        if self._transport is None:
            raise RuntimeError("emulated Motive is not started")
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def frame_period_s(self) -> float:
        return 1.0 / (self.config.rate_hz or 120.0)

    @property
    def next_frame_number(self) -> int:
        return self.config.start_frame + self._index

    # -- models ----------------------------------------------------------------------------

    def server_info(self) -> ServerInfo:
        cfg = self.config
        return ServerInfo(
            cfg.app_name,
            cfg.app_version,
            cfg.natnet_version,
            clock_frequency_hz=cfg.clock_frequency_hz,
            data_port=cfg.multicast_port,
            multicast=cfg.multicast_group is not None,
            multicast_address=cfg.multicast_group or "239.255.42.99",
        )

    def model_definitions(self) -> ModelDefinitions:
        return ModelDefinitions(
            tuple(
                RigidBodyDescription(name, rid) for rid, name in sorted(self.rigid_bodies.items())
            )
        )

    def set_rigid_bodies(self, rigid_bodies: Mapping[int, str]) -> None:
        """Replace the rigid-body definitions; the next frame says "tracked models changed"."""
        self.rigid_bodies = dict(rigid_bodies)
        self._models_changed = True

    # -- frames ----------------------------------------------------------------------------

    def _noisy(
        self, position: tuple[float, float, float], q: tuple[float, ...]
    ) -> tuple[tuple[float, float, float], tuple[float, ...]]:
        cfg = self.config
        if cfg.position_noise_m > 0:
            g = self._rng.gauss
            s = cfg.position_noise_m
            position = (position[0] + g(0, s), position[1] + g(0, s), position[2] + g(0, s))
        if cfg.orientation_noise_rad > 0:
            s = cfg.orientation_noise_rad
            half = [0.5 * self._rng.gauss(0, s) for _ in range(3)]
            w = math.sqrt(max(0.0, 1.0 - sum(h * h for h in half)))
            q = _quat_mul((half[0], half[1], half[2], w), q)
        return position, q

    def make_frame(self) -> tuple[FrameOfData, bool]:
        """Build the next frame (advancing the frame counter); ``(frame, dropped)``."""
        cfg = self.config
        index = self._index
        self._index += 1
        t = index * self.frame_period_s
        bodies = []
        for rid, value in sorted(self.poses(t).items()):
            x, y, z, qx, qy, qz, qw = (float(v) for v in value[:7])
            tracked = bool(value[7]) if len(value) > 7 else True
            if (
                tracked
                and cfg.untracked_probability
                and (self._rng.random() < cfg.untracked_probability)
            ):
                tracked = False
            if tracked:
                position: tuple[float, float, float] = (x, y, z)
                q: tuple[float, ...] = (qx, qy, qz, qw)
                if cfg.up_axis == "y":
                    position, q = z_up_to_y_up(position, q)
                position, q = self._noisy(position, q)
                self._last_sent[rid] = (position, q)
            else:
                # Motive repeats the last solved pose of a lost body, flagged invalid.
                position, q = self._last_sent.get(rid, ((x, y, z), (qx, qy, qz, qw)))
            bodies.append(
                RigidBody(
                    rid,
                    position,
                    (q[0], q[1], q[2], q[3]),
                    mean_error=0.0002 if tracked else 0.0,
                    params=natnet.RIGID_BODY_TRACKING_VALID if tracked else 0,
                )
            )
        mid = TICK0 + round(t * cfg.clock_frequency_hz)
        params = natnet.FRAME_MODELS_CHANGED if self._models_changed else 0
        self._models_changed = False
        frame = FrameOfData(
            frame_number=cfg.start_frame + index,
            rigid_bodies=tuple(bodies),
            timestamp=t,
            stamp_camera_mid_exposure=mid,
            stamp_data_received=mid + round(0.0005 * cfg.clock_frequency_hz),
            stamp_transmit=mid + round(0.0054 * cfg.clock_frequency_hz),
            params=params,
        )
        dropped = bool(cfg.drop_probability) and self._rng.random() < cfg.drop_probability
        return frame, dropped

    def emit_frame(self, drop: bool = False) -> FrameOfData:
        """Build the next frame and send it to every client (unless ``drop`` or the random
        drop says otherwise: then only the frame number advances)."""
        frame, dropped = self.make_frame()
        if drop or dropped:
            self.frames_dropped += 1
            return frame
        packet = natnet.build_frame_of_data(frame, self.version)
        self._last_packet = packet
        self.send_to_clients(packet)
        self.frames_sent += 1
        return frame

    def send_to_clients(self, packet: bytes) -> None:
        """Send a datagram where frames go: the multicast group, else every live client."""
        cfg = self.config
        if self._multicast is not None and cfg.multicast_group:
            try:
                self._multicast.sendto(packet, (cfg.multicast_group, cfg.multicast_port))
            except OSError as exc:
                log.debug("emulated Motive multicast send failed: %s", exc)
            return
        if self._transport is None:
            return
        now = asyncio.get_running_loop().time()
        for addr, seen in list(self.clients.items()):
            if cfg.client_timeout_s is not None and now - seen > cfg.client_timeout_s:
                log.info("emulated Motive: client %s timed out", addr)
                del self.clients[addr]
                continue
            self._transport.sendto(packet, addr)

    async def _stream(self, rate_hz: float) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / rate_hz
        next_at = loop.time()
        while True:
            try:
                self.emit_frame()
            except Exception:
                # A broken pose callback must not silently end the stream; say so once.
                self.pose_errors += 1
                if self.pose_errors == 1:
                    log.exception("emulated Motive: the pose callback failed")
            next_at += period
            delay = next_at - loop.time()
            if delay < -5 * period:
                # Far behind (a stalled loop): keep the rate instead of bursting to catch up.
                next_at = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    # -- commands --------------------------------------------------------------------------

    def _reply(self, packet: bytes, addr: tuple) -> None:
        if self._transport is not None:
            self._transport.sendto(packet, addr)

    def _on_datagram(self, data: bytes, addr: tuple) -> None:
        try:
            message = natnet.parse_packet(data, self.version)
        except NatNetError as exc:
            self.rejected[exc.reason] += 1
            log.debug("emulated Motive: rejected datagram from %s: %s", addr, exc)
            return
        loop = asyncio.get_running_loop()
        name = type(message).__name__
        self.requests[name] += 1
        if isinstance(message, (natnet.Connect, natnet.Discovery)):
            if isinstance(message, natnet.Connect):
                self.clients[addr] = loop.time()
            self._reply(natnet.build_server_info(self.server_info()), addr)
        elif isinstance(message, natnet.KeepAlive):
            if addr in self.clients:
                self.clients[addr] = loop.time()
        elif isinstance(message, natnet.RequestModelDef):
            self._reply(
                natnet.build_model_definitions(self.model_definitions(), self.version), addr
            )
        elif isinstance(message, natnet.EchoRequest):
            ticks = TICK0 + round(loop.time() * self.config.clock_frequency_hz)
            self._reply(natnet.build_echo_response(message.client_stamp, ticks), addr)
        elif isinstance(message, natnet.Request):
            if message.command == "FrameRate":
                rate = float(self.config.rate_hz or 120.0)
                self._reply(natnet.build_response(struct.pack("<f", rate)), addr)
            else:
                self._reply(natnet.build_unrecognized_request(), addr)
        elif isinstance(message, natnet.RequestFrameOfData):
            if self._last_packet is not None:
                self._reply(self._last_packet, addr)
        elif isinstance(message, natnet.Disconnect):
            self.clients.pop(addr, None)
        else:
            self.rejected["unexpected_message"] += 1
