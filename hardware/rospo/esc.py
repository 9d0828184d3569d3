"""asyncio driver of the ESC link: pyserial port + :class:`~hardware.rospo.esc_protocol.EscSession`.

Design choice — **all I/O on the event loop, timing from a metronome thread**: the port's file
descriptor is registered with ``loop.add_reader`` (pyserial on POSIX exposes a selectable,
non-blocking fd) and written with ``os.write`` plus ``loop.add_writer`` when the kernel buffer is
full. A reader thread would add a hand-over queue and locking around a session that is not
thread-safe, for no gain: a read is a microsecond syscall. The price is POSIX only (no
``add_reader`` on Windows' proactor loop); the rig's computer (ODROID) runs Linux.

The 1 kHz tick cannot come from ``asyncio.sleep``: epoll waits in whole milliseconds, rounded
up, so any other wake-up just before a deadline pushes the tick ~1 ms late (measured: ~3 % of
periods over 1.5 ms). A small thread sleeps with µs resolution and hands each tick to the loop
with ``call_soon_threadsafe``; the session is still only touched from the loop's thread.

What the driver adds to the sans-I/O session: opening the port (pyserial), baud probing for
``baud="auto"`` (500000, 115200, 2000000, 57600 with the ``?`` handshake), FTDI low-latency mode
where supported, the 1 kHz command tick (lateness recorded in :class:`TickStats`), immediate
writing of stop frames, and serial errors turned into a motor stop (best effort) and a report.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import serial

from hardware.rospo import esc_protocol as ep
from hardware.rospo import tk3
from hardware.ticker import PeriodicThread

log = logging.getLogger(__name__)

PROBE_BAUDS = (500_000, 115_200, 2_000_000, 57_600)
"""Rates tried by ``baud="auto"``, in this order (docs/tk3.md; the LAAS host's supported set)."""


class SerialLinkError(Exception):
    """The serial port could not be opened or was lost."""


class EscStartError(ep.EscError):
    """The motors did not all reach ``spinning`` (emergency, timeout, stop)."""


@dataclass
class TickStats:
    """Intervals between consecutive command ticks; late = more than ``late_after_s``."""

    late_after_s: float = 0.0015
    periods: int = 0
    late: int = 0
    max_interval_s: float = 0.0
    total_s: float = 0.0

    def record(self, interval_s: float) -> None:
        self.periods += 1
        self.total_s += interval_s
        if interval_s > self.late_after_s:
            self.late += 1
        self.max_interval_s = max(self.max_interval_s, interval_s)

    @property
    def late_fraction(self) -> float:
        return self.late / self.periods if self.periods else 0.0

    @property
    def rate_hz(self) -> float:
        return self.periods / self.total_s if self.total_s > 0 else 0.0


class SerialLink:
    """A pyserial port served by the running asyncio loop (non-blocking reads and writes).

    ``on_data(bytes)`` is called from the loop for every read; ``on_lost(reason)`` once, when a
    read or write fails or the port reports end of file. Writes never block: bytes the kernel
    does not take wait in a backlog; a backlog over ``max_backlog`` bytes counts as a lost port.
    """

    def __init__(self, port: str, baud: int, on_data: Callable[[bytes], None],
                 on_lost: Callable[[str], None], *, low_latency: bool = True,
                 max_backlog: int = 65536) -> None:
        self.port = port
        self.baud = baud
        self._on_data = on_data
        self._on_lost = on_lost
        self._low_latency = low_latency
        self._max_backlog = max_backlog
        self._serial: serial.Serial | None = None
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._backlog = bytearray()
        self._losing = False
        self.bytes_in = 0
        self.bytes_out = 0
        self.low_latency_enabled = False

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        """Open and configure the port (8N1 raw, no flow control). Raises SerialLinkError."""
        self._loop = asyncio.get_running_loop()
        try:
            ser = serial.Serial(self.port, baudrate=self.baud, timeout=0, write_timeout=0,
                                exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise SerialLinkError(f"cannot open {self.port} at {self.baud} baud: {e}") from e
        self._serial = ser
        self._fd = ser.fileno()
        if self._low_latency:
            try:
                ser.set_low_latency_mode(True)
                self.low_latency_enabled = True
            except (ValueError, OSError, AttributeError, NotImplementedError) as e:
                # not an FTDI/usb-serial tty (pty, CDC-ACM): nothing to do, and nothing wrong
                log.info("low-latency mode not available on %s: %s", self.port, e)
        self._loop.add_reader(self._fd, self._on_readable)

    def set_baud(self, baud: int) -> None:
        """Switch the line rate and drop whatever was received at the old one."""
        if self._serial is None:
            return
        try:
            self._serial.baudrate = baud
            self._serial.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as e:
            self._lose(f"cannot set {baud} baud: {e}")
            return
        self.baud = baud
        self._backlog.clear()

    def write(self, data: bytes) -> None:
        if not data or self._serial is None:
            return
        if self._backlog:
            self._backlog += data
            if len(self._backlog) > self._max_backlog:
                self._lose(f"output stalled ({len(self._backlog)} bytes not taken by the port)")
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            self._lose(f"write failed: {e}")
            return
        self.bytes_out += n
        if n < len(data):
            self._backlog += data[n:]
            assert self._loop is not None
            self._loop.add_writer(self._fd, self._on_writable)

    async def drain(self, timeout_s: float = 0.5) -> None:
        """Wait (bounded) until the backlog has been handed to the kernel."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self._backlog and self._serial is not None and loop.time() < deadline:
            await asyncio.sleep(0.001)

    def close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        self._backlog.clear()
        self._fd = -1
        with contextlib.suppress(Exception):
            ser.close()

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return
        except OSError as e:
            # EIO is what a vanished USB adapter (or a closed pty master) gives
            reason = "device disconnected" if e.errno == errno.EIO else f"read failed: {e}"
            self._lose(reason)
            return
        if not data:
            self._lose("device disconnected (end of file)")
            return
        self.bytes_in += len(data)
        self._on_data(data)

    def _on_writable(self) -> None:
        try:
            n = os.write(self._fd, self._backlog)
        except BlockingIOError:
            return
        except OSError as e:
            self._lose(f"write failed: {e}")
            return
        self.bytes_out += n
        del self._backlog[:n]
        if not self._backlog and self._loop is not None:
            self._loop.remove_writer(self._fd)

    def write_best_effort(self, data: bytes) -> None:
        """One last write on a port that just failed (e.g. the ``x`` of a stop); errors ignored."""
        if data and self._fd >= 0:
            with contextlib.suppress(OSError):
                self.bytes_out += os.write(self._fd, data)

    def _lose(self, reason: str) -> None:
        if self._serial is None or self._losing:
            return
        self._losing = True
        log.error("serial port %s lost: %s", self.port, reason)
        self._backlog.clear()
        try:
            self._on_lost(reason)  # may still try a last write_best_effort
        finally:
            self.close()
            self._losing = False


class Metronome:
    """Schedules ``callback`` on ``loop`` every ``period_s`` from a `PeriodicThread`; a tick still
    waiting on a busy loop is not queued twice (the loop sees one late tick, not a burst)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, period_s: float,
                 callback: Callable[[], None], name: str = "metronome") -> None:
        self._loop = loop
        self._callback = callback
        self._pending = threading.Event()
        self._thread = PeriodicThread(period_s, time.monotonic(), self._schedule, name=name)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.stop()

    def _schedule(self) -> None:  # on the ticker thread
        if not self._pending.is_set():
            self._pending.set()
            self._loop.call_soon_threadsafe(self._fire)

    def _fire(self) -> None:
        self._pending.clear()
        self._callback()


class EscDriver:
    """The ESC link on a serial port: open, arm, start, set speeds, stop, close.

    ``baud`` is one of :data:`PROBE_BAUDS` or ``"auto"``. ``on_event`` receives every
    :data:`~hardware.rospo.esc_protocol.Event` (called from the event loop). Motor states,
    battery voltage, phase and stop reasons are read from the properties at any time.
    """

    def __init__(self, port: str, baud: int | str = 500_000, config: ep.EscConfig | None = None,
                 *, tick_s: float = 0.001, on_event: Callable[[ep.Event], None] | None = None,
                 low_latency: bool = True, probe_bauds: tuple[int, ...] = PROBE_BAUDS) -> None:
        if baud != "auto" and baud not in PROBE_BAUDS:
            raise ep.EscConfigError(f"esc.baud must be one of {list(PROBE_BAUDS)} or \"auto\", "
                                    f"got {baud!r}")
        self.port = port
        self.config = config or ep.EscConfig()
        self.session = ep.EscSession(self.config)
        self.tick_stats = TickStats()
        self.failure: str | None = None
        self._requested_baud = baud
        self._probe_bauds = probe_bauds
        self._tick_s = tick_s
        self._on_event = on_event
        self._low_latency = low_latency
        self._link: SerialLink | None = None
        self._metronome: Metronome | None = None
        self._last_tick_t: float | None = None
        self._waiters: list[tuple[tuple[type, ...], asyncio.Future[ep.Event]]] = []

    # ---- state

    @property
    def baud(self) -> int | None:
        return self._link.baud if self._link is not None and self._link.is_open else None

    @property
    def phase(self) -> ep.Phase:
        return self.session.phase

    @property
    def armed(self) -> bool:
        return self.session.armed

    @property
    def motors(self) -> dict[int, tk3.MotorData | None]:
        return self.session.motors

    @property
    def battery_v(self) -> float | None:
        return self.session.battery_v

    @property
    def stop_reasons(self) -> list[str]:
        return self.session.stop_reasons

    def frame_age(self, now: float) -> float:
        """Seconds since the Flight-Ctrl's last frame, at loop time ``now`` (inf before any)."""
        return self.session.frame_age(now)

    # ---- life cycle

    async def open(self) -> tk3.FirmwareId:
        """Open the port, find the rate if ``"auto"``, identify, set the streams.

        Raises :class:`SerialLinkError` (port) or :class:`~hardware.rospo.esc_protocol.EscError`
        (no or unsupported reply at every rate tried).
        """
        loop = asyncio.get_running_loop()
        bauds = self._probe_bauds if self._requested_baud == "auto" else (
            int(self._requested_baud),)
        self.failure = None
        self._link = SerialLink(self.port, bauds[0], self._on_data, self._on_lost,
                                low_latency=self._low_latency)
        self._link.open()
        self._last_tick_t = None
        self._metronome = Metronome(loop, self._tick_s, self._on_tick, f"esc-tick-{self.port}")
        self._metronome.start()
        try:
            if len(bauds) > 1:
                probe = replace(self.config, identify_attempts=2, identify_interval_s=0.25)
                found = None
                for baud in bauds:
                    self._link.set_baud(baud)
                    log.info("probing %s at %d baud", self.port, baud)
                    if await self._identify(probe) is not None:
                        found = baud
                        break
                if found is None:
                    raise ep.EscError(f"no tk3 Flight-Ctrl answered on {self.port} at "
                                      f"{', '.join(map(str, bauds))} baud")
                log.info("%s: Flight-Ctrl found at %d baud", self.port, found)
            firmware = await self._identify(self.config)
            if firmware is None:
                raise ep.EscError(f"{self.port} at {self._link.baud} baud: "
                                  f"{self.session.error}")
            return firmware
        except BaseException:
            await self._shutdown()
            raise

    async def _identify(self, config: ep.EscConfig) -> tk3.FirmwareId | None:
        """Run one handshake with a fresh session; None if nothing answered."""
        loop = asyncio.get_running_loop()
        self.session = ep.EscSession(config)
        self.session.connect(loop.time())
        event = await self._wait_for((ep.Identified, ep.IdentifyFailed))
        if isinstance(event, ep.Identified):
            return event.firmware
        if self.session.firmware is not None:  # it answered, with a firmware we refuse
            raise ep.EscError(f"{self.port}: {self.session.error}")
        return None

    def arm(self) -> None:
        """Allow :meth:`start` (call after :meth:`open`: a new session starts disarmed)."""
        self.session.arm()

    async def start(self) -> None:
        """Spin up all motors; returns when all spin. Raises NotArmedError / EscStartError."""
        loop = asyncio.get_running_loop()
        self.session.start(loop.time())
        event = await self._wait_for((ep.Started, ep.StartFailed))
        if isinstance(event, ep.StartFailed):
            raise EscStartError(event.reason)

    def set_speeds(self, speeds_hz: Sequence[float]) -> None:
        """New velocity set-points (Hz, agent order); see ``EscSession.set_speeds``."""
        self.session.set_speeds(speeds_hz, asyncio.get_running_loop().time())

    def stop(self, reason: str) -> None:
        """Stop the motors now (``x`` written before returning, if the port is up)."""
        self.session.stop(reason, asyncio.get_running_loop().time())
        self._write(self.session.take_urgent())
        self._dispatch(self.session.take_events())

    async def close(self, reason: str = "closed") -> None:
        """Exit sequence (lowest speed, ``x``, periods 0), then close the port."""
        loop = asyncio.get_running_loop()
        if self._link is not None and self._link.is_open:
            self._write(self.session.close(loop.time(), reason))
            await self._link.drain()
        self._dispatch(self.session.take_events())
        await self._shutdown()

    async def _shutdown(self) -> None:
        self._stop_ticks()
        if self._link is not None:
            self._link.close()
        self._fail_waiters(SerialLinkError(f"{self.port} closed"))

    # ---- loop plumbing

    def _on_tick(self) -> None:
        if self._metronome is None:
            return  # a tick already scheduled when the driver stopped
        now = asyncio.get_running_loop().time()
        if self._last_tick_t is not None:
            self.tick_stats.record(now - self._last_tick_t)
        self._last_tick_t = now
        self._write(self.session.poll(now))
        self._dispatch(self.session.take_events())

    def _stop_ticks(self) -> None:
        metronome, self._metronome = self._metronome, None
        if metronome is not None:
            metronome.stop()

    def _write(self, data: bytes) -> None:
        if data and self._link is not None:
            self._link.write(data)

    def _on_data(self, data: bytes) -> None:
        now = asyncio.get_running_loop().time()
        events = self.session.receive(data, now)
        self._write(self.session.take_urgent())  # an emergency's x goes out at once
        self._dispatch(events)

    def _on_lost(self, reason: str) -> None:
        loop = asyncio.get_running_loop()
        self.failure = reason
        self.session.serial_lost(reason, loop.time())
        if self._link is not None:
            self._link.write_best_effort(self.session.take_urgent())
        self._dispatch(self.session.take_events())
        self._stop_ticks()
        self._fail_waiters(SerialLinkError(f"{self.port}: {reason}"))

    def _dispatch(self, events: list[ep.Event]) -> None:
        for event in events:
            for kinds, fut in list(self._waiters):
                if isinstance(event, kinds) and not fut.done():
                    fut.set_result(event)
            if self._on_event is not None:
                try:
                    self._on_event(event)
                except Exception:
                    log.exception("ESC event handler failed on %s", event)
        self._waiters = [(k, f) for k, f in self._waiters if not f.done()]

    def _fail_waiters(self, exc: Exception) -> None:
        for _, fut in self._waiters:
            if not fut.done():
                fut.set_exception(exc)
        self._waiters = []

    async def _wait_for(self, kinds: tuple[type, ...]) -> ep.Event:
        if self._link is None or not self._link.is_open:
            raise SerialLinkError(f"{self.port}: {self.failure or 'not open'}")
        fut: asyncio.Future[ep.Event] = asyncio.get_running_loop().create_future()
        self._waiters.append((kinds, fut))
        return await fut
