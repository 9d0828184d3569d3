"""asyncio driver of the servo link: a pyserial port + a ``servo_protocol.ServoSession``.

Same loop design as :mod:`hardware.rospo.esc` (it reuses its ``SerialLink``):
reads via ``loop.add_reader``, non-blocking writes, a poll tick (5 ms: the
session sends ``a`` on change and every 20 ms at least, the board answers at 50 Hz).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence

from hardware.rospo import servo_protocol as sp
from hardware.rospo.esc import SerialLink, SerialLinkError

log = logging.getLogger(__name__)


class ServoLinkError(Exception):
    """The servo board did not answer, refused its configuration, or the port failed."""


class ServoDriver:
    """The Arduino servo board on a serial port: open, set angles, read feedback, close."""

    def __init__(self, port: str, baud: int = 115_200, config: sp.ServoConfig | None = None,
                 *, tick_s: float = 0.005,
                 on_event: Callable[[sp.ServoEvent], None] | None = None) -> None:
        self.port = port
        self.baud = baud
        self.config = config or sp.ServoConfig()
        self.session = sp.ServoSession(self.config)
        self.failure: str | None = None
        self._tick_s = tick_s
        self._on_event = on_event
        self._link: SerialLink | None = None
        self._tick_task: asyncio.Task[None] | None = None
        self._ready: asyncio.Future[None] | None = None

    @property
    def feedback(self) -> sp.Feedback | None:
        return self.session.feedback

    @property
    def link_ok(self) -> bool:
        return self.session.link_ok

    def feedback_age(self, now: float) -> float:
        """Seconds since the board's last feedback, at loop time ``now`` (inf before any)."""
        return self.session.feedback_age(now)

    async def open(self) -> sp.BoardIdentity:
        """Open the port, identify the board and configure it. Raises ServoLinkError."""
        loop = asyncio.get_running_loop()
        self._link = SerialLink(self.port, self.baud, self._on_data, self._on_lost,
                                low_latency=False)
        try:
            self._link.open()
        except SerialLinkError as e:
            raise ServoLinkError(str(e)) from e
        self._ready = loop.create_future()
        self.session.connect(loop.time())
        self._tick_task = loop.create_task(self._tick_loop(), name=f"servo-tick-{self.port}")
        try:
            await self._ready
        except BaseException:
            await self.close()
            raise
        assert self.session.identity is not None
        return self.session.identity

    def set_angles(self, angles_rad: Sequence[float]) -> None:
        self.session.set_angles(angles_rad, asyncio.get_running_loop().time())

    async def close(self) -> None:
        task, self._tick_task = self._tick_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._link is not None:
            self._link.close()
        self._settle(ServoLinkError(f"{self.port} closed"))

    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if self._link is not None:
                self._link.write(self.session.poll(loop.time()))
            self._dispatch(self.session.take_events())
            await asyncio.sleep(self._tick_s)

    def _on_data(self, data: bytes) -> None:
        self._dispatch(self.session.receive(data, asyncio.get_running_loop().time()))

    def _on_lost(self, reason: str) -> None:
        self.failure = reason
        self.session.serial_lost(reason)
        self._dispatch(self.session.take_events())
        if self._tick_task is not None:
            self._tick_task.cancel()
            self._tick_task = None

    def _dispatch(self, events: list[sp.ServoEvent]) -> None:
        for event in events:
            if isinstance(event, sp.ServoConfigured):
                self._settle(None)
            elif isinstance(event, sp.ServoLinkFailed):
                self._settle(ServoLinkError(f"{self.port}: {event.reason}"))
            if self._on_event is not None:
                try:
                    self._on_event(event)
                except Exception:
                    log.exception("servo event handler failed on %s", event)

    def _settle(self, exc: Exception | None) -> None:
        fut = self._ready
        if fut is None or fut.done():
            return
        if exc is None:
            fut.set_result(None)
        else:
            fut.set_exception(exc)
