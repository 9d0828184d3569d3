"""Asyncio NatNet client: rigid-body frames from OptiTrack Motive.

A thin driver around the sans-I/O codec :mod:`hardware.rospo.natnet` (``docs/natnet.md``):

- unicast: NAT_CONNECT to ``server:command_port`` from the command socket; frames arrive on that
  socket (and are also accepted on ``data_port`` when it can be bound); NAT_KEEPALIVE is sent
  every ``keepalive_interval_s``;
- multicast: ``data_port`` bound with SO_REUSEADDR, the group joined on ``interface``;
  commands still go from the separate command socket;
- handshake: CONNECT until SERVERINFO (which gives the NatNet version that decides the frame
  layout and the clock frequency), then REQUEST_MODELDEF for the rigid-body names; the
  definitions are requested again whenever a frame says the tracked models changed;
- each accepted frame becomes a :class:`RigidBodyFrame` (frame number, frame time in seconds
  on the server's own time base, ``{id: BodyPose}``) handed to a callback and/or an asyncio
  queue. Frame-number gaps, duplicates and restarts are counted in :class:`MocapStats`;
  malformed datagrams are counted per :class:`~hardware.rospo.natnet.NatNetError` reason and
  dropped, and the client carries on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from hardware.rospo import natnet
from hardware.rospo.mocap_frames import RigidBodyFrame, rigid_body_frame
from hardware.rospo.natnet import (
    EchoResponse,
    FrameOfData,
    ModelDefinitions,
    NatNetError,
    Response,
    ServerInfo,
    UnrecognizedRequest,
)

log = logging.getLogger(__name__)

MIN_RECEIVE_BUFFER = 64 * 1024
"""Frames can exceed the MTU (IP fragments): receive buffers must hold a whole 64 KiB datagram."""

RESTART_WINDOW_FRAMES = 240
"""A frame number this far (2 s at 120 Hz) or more below the last is a restarted sequence (e.g.
Motive restarted or looping a take), not a late packet."""


class MocapError(RuntimeError):
    """The motion-capture client cannot run: sockets cannot be opened, or no server answers."""


class MocapConfigError(ValueError):
    """A ``[mocap]`` setting is invalid (one-line message naming it)."""


@dataclass(frozen=True)
class MocapConfig:
    """Where and how to reach Motive. ``interface`` is the local address facing Motive (bind
    address and, in multicast, the interface joining the group). ``data_port`` None listens
    for frames on the command socket only (unicast); 0 binds a free port."""

    server: str = "127.0.0.1"
    mode: Literal["unicast", "multicast"] = "unicast"
    command_port: int = 1510
    data_port: int | None = 1511
    multicast_group: str = "239.255.42.99"
    interface: str = "0.0.0.0"
    local_command_port: int = 0
    keepalive_interval_s: float = 1.0
    handshake_timeout_s: float = 1.0
    handshake_attempts: int = 3
    modeldef_interval_s: float = 1.0
    time_base: Literal["mid_exposure", "timestamp"] = "mid_exposure"
    nominal_rate_hz: float = 120.0
    receive_buffer_bytes: int = 1 << 20
    natnet_version: tuple[int, ...] | None = None
    app_name: str = "rospo-agents"

    def __post_init__(self) -> None:
        if self.mode not in ("unicast", "multicast"):
            raise MocapConfigError(
                f"mocap mode must be 'unicast' or 'multicast', not {self.mode!r}"
            )
        for name in ("command_port", "data_port", "local_command_port"):
            port = getattr(self, name)
            if port is not None and not 0 <= port <= 65535:
                raise MocapConfigError(f"mocap {name} {port} is not a UDP port")
        if self.mode == "multicast" and not self.data_port:
            raise MocapConfigError("mocap multicast mode needs a data_port")
        if self.time_base not in ("mid_exposure", "timestamp"):
            raise MocapConfigError(
                f"mocap time_base must be mid_exposure or timestamp: {self.time_base!r}"
            )
        if not self.keepalive_interval_s > 0 or not self.handshake_timeout_s > 0:
            raise MocapConfigError("mocap keepalive and handshake intervals must be > 0 s")
        if self.handshake_attempts < 1:
            raise MocapConfigError("mocap handshake_attempts must be >= 1")
        if not self.nominal_rate_hz > 0:
            raise MocapConfigError("mocap nominal_rate_hz must be > 0")


@dataclass
class MocapStats:
    """Counters of the client (read them; the client only ever increments)."""

    datagrams: int = 0
    frames: int = 0
    gaps: int = 0
    missed_frames: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    restarts: int = 0
    before_handshake: int = 0
    modeldef_requests: int = 0
    modeldefs: int = 0
    keepalives: int = 0
    queue_overflows: int = 0
    callback_errors: int = 0
    socket_errors: int = 0
    rejected: Counter[str] = field(default_factory=Counter)


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, client: MocapClient, name: str) -> None:
        self.client = client
        self.name = name

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.client._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable etc. (e.g. Motive not started yet): not fatal
        self.client.stats.socket_errors += 1
        log.debug("mocap %s socket error: %s", self.name, exc)


def _udp_socket(bind: tuple[str, int], receive_buffer: int, reuse: bool) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        if reuse:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(
            socket.SOL_SOCKET, socket.SO_RCVBUF, max(receive_buffer, MIN_RECEIVE_BUFFER)
        )
        sock.bind(bind)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


class MocapClient:
    """NatNet client on the running asyncio loop.

    ``on_frame`` (called in the loop, must not block) and/or ``queue`` (when full, the oldest
    frame is dropped and counted) receive every accepted :class:`RigidBodyFrame`.
    Use ``async with MocapClient(cfg, queue=q) as client:`` or ``await start()`` / ``close()``.
    """

    def __init__(
        self,
        config: MocapConfig,
        on_frame: Callable[[RigidBodyFrame], None] | None = None,
        queue: asyncio.Queue[RigidBodyFrame] | None = None,
        on_models: Callable[[ModelDefinitions], None] | None = None,
    ) -> None:
        self.config = config
        self.on_frame = on_frame
        self.queue = queue
        self.on_models = on_models
        self.stats = MocapStats()
        self.server_info: ServerInfo | None = None
        self.version: tuple[int, ...] | None = None
        self.models: ModelDefinitions | None = None
        self.last_frame: RigidBodyFrame | None = None
        self._command: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._server = (config.server, config.command_port)
        self._server_info_event = asyncio.Event()
        self._models_event = asyncio.Event()
        self._keepalive_task: asyncio.Task[None] | None = None
        self._last_frame_number: int | None = None
        self._last_modeldef_request = -math.inf
        self._deferred_models: asyncio.TimerHandle | None = None
        self._request_lock = asyncio.Lock()
        self._pending_response: asyncio.Future[Response | UnrecognizedRequest] | None = None
        self._pending_echo: dict[int, asyncio.Future[EchoResponse]] = {}

    # -- properties ------------------------------------------------------------------------

    @property
    def clock_frequency_hz(self) -> int | None:
        return self.server_info.clock_frequency_hz if self.server_info else None

    @property
    def rigid_body_ids(self) -> dict[str, int]:
        """Rigid-body name -> id, from the latest MODELDEF (empty before one arrived)."""
        return self.models.rigid_body_ids if self.models else {}

    @property
    def local_command_address(self) -> tuple[str, int]:
        if self._command is None:
            raise MocapError("mocap client is not started")
        return self._command.get_extra_info("sockname")[:2]

    @property
    def local_data_address(self) -> tuple[str, int] | None:
        return self._data.get_extra_info("sockname")[:2] if self._data else None

    def resolve(self, body: int | str) -> int:
        """A rigid body's streaming id from its id or its Motive name."""
        if isinstance(body, int):
            return body
        try:
            return self.rigid_body_ids[body]
        except KeyError:
            known = ", ".join(sorted(self.rigid_body_ids)) or "none yet"
            raise MocapError(f"no rigid body named {body!r} in Motive (known: {known})") from None

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> MocapClient:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def start(self, wait_for_models: bool = True) -> ServerInfo:
        """Open the sockets, handshake (SERVERINFO), request the model definitions (and wait for
        them if ``wait_for_models``; a server that never sends them only costs a warning)."""
        loop = asyncio.get_running_loop()
        cfg = self.config
        try:
            sock = _udp_socket(
                (cfg.interface, cfg.local_command_port), cfg.receive_buffer_bytes, reuse=False
            )
        except OSError as exc:
            raise MocapError(
                f"cannot bind the mocap command socket on {cfg.interface}:{cfg.local_command_port}:"
                f" {exc.strerror or exc}"
            ) from None
        self._command, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self, "command"), sock=sock
        )
        try:
            await self._open_data_socket(loop)
            info = await self._handshake()
            self._keepalive_task = asyncio.create_task(self._keepalive())
            if wait_for_models:
                try:
                    await self.wait_for_models(cfg.handshake_timeout_s * cfg.handshake_attempts)
                except MocapError as exc:
                    log.warning("%s; rigid bodies can only be named by id", exc)
            return info
        except BaseException:
            await self.close()
            raise

    async def _open_data_socket(self, loop: asyncio.AbstractEventLoop) -> None:
        cfg = self.config
        if cfg.data_port is None:
            return
        if cfg.mode == "multicast":
            try:
                sock = _udp_socket(("", cfg.data_port), cfg.receive_buffer_bytes, reuse=True)
                membership = socket.inet_aton(cfg.multicast_group) + socket.inet_aton(
                    "0.0.0.0" if cfg.interface in ("", "0.0.0.0") else cfg.interface
                )
                try:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
                except OSError:
                    sock.close()
                    raise
            except OSError as exc:
                raise MocapError(
                    f"cannot join mocap multicast {cfg.multicast_group}:{cfg.data_port} on "
                    f"{cfg.interface}: {exc.strerror or exc}"
                ) from None
        else:
            try:
                sock = _udp_socket((cfg.interface, cfg.data_port), cfg.receive_buffer_bytes, True)
            except OSError as exc:
                # Unicast frames come back on the command socket anyway.
                log.warning(
                    "mocap data port %s:%s unavailable (%s); frames only on the command socket",
                    cfg.interface,
                    cfg.data_port,
                    exc.strerror or exc,
                )
                return
        self._data, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self, "data"), sock=sock
        )

    async def _handshake(self) -> ServerInfo:
        cfg = self.config
        connect = natnet.build_connect(cfg.app_name)
        for attempt in range(1, cfg.handshake_attempts + 1):
            self._send(connect)
            try:
                await asyncio.wait_for(self._server_info_event.wait(), cfg.handshake_timeout_s)
            except asyncio.TimeoutError:
                log.info("no SERVERINFO from %s:%s (attempt %d)", *self._server, attempt)
                continue
            assert self.server_info is not None
            return self.server_info
        raise MocapError(
            f"no answer from Motive at {cfg.server}:{cfg.command_port} after "
            f"{cfg.handshake_attempts} CONNECT attempts"
        )

    async def close(self) -> None:
        """Stop the keepalives and close the sockets (idempotent)."""
        if self._deferred_models is not None:
            self._deferred_models.cancel()
            self._deferred_models = None
        if self._keepalive_task is not None:
            self._keepalive_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._keepalive_task
            self._keepalive_task = None
        for transport in (self._command, self._data):
            if transport is not None:
                transport.close()
        self._command = self._data = None
        for fut in [self._pending_response, *self._pending_echo.values()]:
            if fut is not None and not fut.done():
                fut.cancel()
        self._pending_echo.clear()

    async def _keepalive(self) -> None:
        keepalive = natnet.build_keepalive()
        while True:
            await asyncio.sleep(self.config.keepalive_interval_s)
            if self.config.mode == "unicast":
                self._send(keepalive)
                self.stats.keepalives += 1

    # -- requests --------------------------------------------------------------------------

    def _send(self, packet: bytes) -> None:
        if self._command is None:
            raise MocapError("mocap client is not started")
        self._command.sendto(packet, self._server)

    def request_models(self) -> None:
        """Send REQUEST_MODELDEF (the reply updates :attr:`models`)."""
        self._last_modeldef_request = asyncio.get_running_loop().time()
        self.stats.modeldef_requests += 1
        self._send(natnet.build_request_modeldef())

    def _models_changed(self) -> None:
        """Re-request the definitions, at most once per ``modeldef_interval_s``: Motive may flag
        several frames in a row, and a change flagged just after a request must not be lost."""
        if self._deferred_models is not None or self._command is None:
            return
        loop = asyncio.get_running_loop()
        delay = self._last_modeldef_request + self.config.modeldef_interval_s - loop.time()
        if delay <= 0:
            self.request_models()
            return

        def deferred() -> None:
            self._deferred_models = None
            if self._command is not None:
                self.request_models()

        self._deferred_models = loop.call_later(delay, deferred)

    async def wait_for_models(self, timeout: float) -> ModelDefinitions:
        """Request the model definitions until they arrive or ``timeout`` (s) passes."""
        self._models_event.clear()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            self.request_models()
            remaining = deadline - loop.time()
            if remaining <= 0:
                break
            try:
                await asyncio.wait_for(
                    self._models_event.wait(), min(self.config.handshake_timeout_s, remaining)
                )
            except asyncio.TimeoutError:
                continue
            assert self.models is not None
            return self.models
        raise MocapError(f"no model definitions from Motive within {timeout:g} s")

    async def request(self, command: str, timeout: float = 1.0) -> Response | UnrecognizedRequest:
        """Send a NAT_REQUEST command string and wait for its RESPONSE (requests are
        answered in order, so they are sent one at a time)."""
        async with self._request_lock:
            fut: asyncio.Future[Response | UnrecognizedRequest] = (
                asyncio.get_running_loop().create_future()
            )
            self._pending_response = fut
            self._send(natnet.build_request(command))
            try:
                return await asyncio.wait_for(fut, timeout)
            except asyncio.TimeoutError:
                raise MocapError(f"no response to mocap request {command!r}") from None
            finally:
                self._pending_response = None

    async def echo(self, timeout: float = 1.0) -> tuple[float, EchoResponse, float]:
        """Clock sync: ``(sent, response, received)`` with local ``time.monotonic()`` seconds
        around the server's tick stamp."""
        stamp = time.monotonic_ns()
        fut: asyncio.Future[EchoResponse] = asyncio.get_running_loop().create_future()
        self._pending_echo[stamp] = fut
        sent = stamp / 1e9
        self._send(natnet.build_echo_request(stamp))
        try:
            response = await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            raise MocapError("no echo response from Motive") from None
        finally:
            self._pending_echo.pop(stamp, None)
        return sent, response, time.monotonic()

    # -- receiving -------------------------------------------------------------------------

    def _reject(self, reason: str, detail: object, addr: tuple) -> None:
        self.stats.rejected[reason] += 1
        # Log the first of each reason loudly, then quietly: a flood must not flood the log.
        level = logging.WARNING if self.stats.rejected[reason] == 1 else logging.DEBUG
        log.log(level, "mocap datagram from %s rejected (%s): %s", addr, reason, detail)

    def _on_datagram(self, data: bytes, addr: tuple) -> None:
        self.stats.datagrams += 1
        version = self.version
        if version is None and len(data) >= 2:
            mid = int.from_bytes(data[:2], "little")
            if mid in (natnet.MessageId.FRAMEOFDATA, natnet.MessageId.MODELDEF):
                # Multicast frames flow before our handshake: not malformed, just early.
                self.stats.before_handshake += 1
                return
        try:
            message = natnet.parse_packet(data, version)
        except NatNetError as exc:
            self._reject(exc.reason, exc.detail, addr)
            return
        try:
            self._dispatch(message, addr)
        except Exception:
            # Our own bug must not kill the receiver; count it and go on.
            self.stats.callback_errors += 1
            log.exception("mocap: error handling %s", type(message).__name__)

    def _dispatch(self, message: natnet.Message, addr: tuple) -> None:
        if isinstance(message, FrameOfData):
            self._on_frame(message)
        elif isinstance(message, ServerInfo):
            if self.server_info is None:
                log.info(
                    "Motive %s %s, NatNet %s, clock %s Hz",
                    message.app_name,
                    ".".join(map(str, message.app_version)),
                    ".".join(map(str, message.natnet_version)),
                    message.clock_frequency_hz,
                )
            self.server_info = message
            self.version = self.config.natnet_version or message.natnet_version
            self._server_info_event.set()
        elif isinstance(message, ModelDefinitions):
            self.models = message
            self.stats.modeldefs += 1
            if not message.complete:
                log.warning(
                    "mocap model definitions only partly understood (NatNet %s)", self.version
                )
            log.info("mocap rigid bodies: %s", message.rigid_body_ids)
            self._models_event.set()
            if self.on_models is not None:
                self.on_models(message)
        elif isinstance(message, (Response, UnrecognizedRequest)):
            fut = self._pending_response
            if fut is not None and not fut.done():
                fut.set_result(message)
        elif isinstance(message, EchoResponse):
            fut_echo = self._pending_echo.get(message.client_stamp)
            if fut_echo is not None and not fut_echo.done():
                fut_echo.set_result(message)
        elif isinstance(message, natnet.MessageString):
            log.info("Motive says: %s", message.text)
        else:
            self._reject("unexpected_message", type(message).__name__, addr)

    def _sequence(self, frame_number: int) -> tuple[bool, int, bool]:
        """(accept, missed frames before it, restarted) for a frame number."""
        last = self._last_frame_number
        if last is None:
            return True, 0, False
        if frame_number == last:
            self.stats.duplicates += 1
            return False, 0, False
        if last - RESTART_WINDOW_FRAMES < frame_number < last:
            self.stats.out_of_order += 1
            return False, 0, False
        if frame_number < last:
            self.stats.restarts += 1
            return True, 0, True
        missed = frame_number - last - 1
        if missed:
            self.stats.gaps += 1
            self.stats.missed_frames += missed
        return True, missed, False

    def _on_frame(self, frame: FrameOfData) -> None:
        accept, missed, restarted = self._sequence(frame.frame_number)
        if not accept:
            return
        self._last_frame_number = frame.frame_number
        self.stats.frames += 1
        loop = asyncio.get_running_loop()
        cfg = self.config
        event = rigid_body_frame(
            frame,
            self.clock_frequency_hz,
            cfg.time_base,
            cfg.nominal_rate_hz,
            missed_frames=missed,
            restarted=restarted,
            received_at=loop.time(),
        )
        self.last_frame = event
        if event.models_changed:
            self._models_changed()
        if self.on_frame is not None:
            try:
                self.on_frame(event)
            except Exception:
                self.stats.callback_errors += 1
                log.exception("mocap frame callback failed")
        if self.queue is not None:
            try:
                self.queue.put_nowait(event)
            except asyncio.QueueFull:
                # A slow consumer gets the freshest frames, not a growing backlog.
                self.stats.queue_overflows += 1
                with contextlib.suppress(asyncio.QueueEmpty):
                    self.queue.get_nowait()
                self.queue.put_nowait(event)
