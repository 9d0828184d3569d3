"""Emulated serial devices of the real rig, and a runner serving them on a pseudo-terminal.

* :class:`FlightCtrlModel` — a MikroKopter Flight-Ctrl with LAAS tk3 firmware (``docs/tk3.md``):
  answers ``?``, streams ``M``/``B``/``I`` at the requested periods with sequence numbers, starts a
  motor on ``g`` (``starting``, then ``spinning`` after a spin-up delay), tracks ``w`` set-points
  with a first-order rotor response, ignores ``w`` until spinning, drops to the lowest speed when
  commands stop (watchdog) and stops after a disarm timeout, stops on ``x``, and lets a test
  inject an emergency or a motor that fails to start. It logs every command letter received
  (``command_counts``), so a test can assert that no ``g`` ever arrived.
* :class:`ServoBoardModel` — the Arduino running ``deploy/arduino/rospo_servo/rospo_servo.ino``,
  the same logic line for line (see :mod:`hardware.rospo.servo_protocol`).

Both are sans-I/O: ``receive(bytes, now)``, ``poll(now) -> bytes``, and attributes the physics can
read (``rotor_speed_hz[motor]``, ``servo_angle_rad[i]``).

:func:`run_on_pty` serves a model on a pseudo-terminal from a thread and returns the slave path
that pyserial opens. Given a ``baud``, it behaves like a device fixed at that rate: while the
port is set to another speed, what crosses the line is noise (never a frame start), so baud
probing is tested for real. ``python -m hardware.rospo.emulated_devices flight-ctrl|servo``
serves one in its own process (what the supervisor and the benchmark use) and prints the path.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import random
import select
import signal
import struct
import sys
import termios
import threading
import time
import tty
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Protocol

from hardware.rospo import servo_protocol as sp
from hardware.rospo import tk3

log = logging.getLogger(__name__)


class DeviceModel(Protocol):
    def receive(self, data: bytes, now: float) -> None: ...

    def poll(self, now: float) -> bytes: ...


# --------------------------------------------------------------------------------------------
# Flight-Ctrl


@dataclass(frozen=True)
class FlightCtrlModelConfig:
    """Emulated Flight-Ctrl. Times in s, speeds in Hz, battery in V."""

    firmware_id: str = "mkfl1.9"
    motors: int = 4
    spin_up_s: float = 0.2
    rotor_time_constant_s: float = 0.05
    max_speed_hz: float = 110.0
    watchdog_s: float = 0.05
    disarm_timeout_s: float = 10.0
    battery_v: float = 16.2
    imu_temperature: bool = False
    failed_starts_to_emergency: int = 4


@dataclass
class _Rotor:
    starting: bool = False
    spinning: bool = False
    emergency: bool = False
    start_t: float = 0.0
    failed_starts: int = 0
    speed_hz: float = 0.0
    target_hz: float = 0.0
    seq: int = 0


_STREAMS = {ord("i"): "I", ord("m"): "M", ord("b"): "B"}
_LOWEST_HZ = tk3.speed_from_half_period(tk3.LOWEST_SPEED_HALF_PERIOD)


class FlightCtrlModel:
    """A Flight-Ctrl with tk3 firmware, as the host sees it over the serial line."""

    def __init__(self, config: FlightCtrlModelConfig | None = None,
                 failing_motors: tuple[int, ...] = ()) -> None:
        self.config = config or FlightCtrlModelConfig()
        self.decoder = tk3.FrameDecoder(name="tk3 frame at emulated Flight-Ctrl")
        self.rejected: Counter[str] = Counter()
        self.command_counts: Counter[str] = Counter()
        self.received: deque[tuple[float, bytes]] = deque(maxlen=20_000)
        self.failing_motors = set(failing_motors)
        self._rotors = {m: _Rotor() for m in range(1, self.config.motors + 1)}
        self._periods_s: dict[str, float] = {"I": 0.0, "M": 0.0, "B": 0.0}
        self._due: dict[str, float] = {"I": math.inf, "M": math.inf, "B": math.inf}
        self._seq: dict[str, int] = {"I": 0, "B": 0}
        self._out = bytearray()
        self._t: float | None = None
        self._last_command_t = -math.inf

    # ---- what the physics and the tests read

    @property
    def rotor_speed_hz(self) -> dict[int, float]:
        """Signed rotor speeds (Hz) per motor id, whatever the ESC reports."""
        return {m: r.speed_hz for m, r in self._rotors.items()}

    def spinning(self, motor: int) -> bool:
        return self._rotors[motor].spinning

    def inject_emergency(self, motor: int) -> None:
        """The ESC flags an emergency (e.g. over-current) and cuts its motor."""
        r = self._rotors[motor]
        r.emergency, r.spinning, r.starting, r.target_hz = True, False, False, 0.0

    # ---- bytes in

    def receive(self, data: bytes, now: float) -> None:
        self._advance(now)
        for payload in self.decoder.feed(data):
            kind = chr(payload[0])
            self.command_counts[kind] += 1
            self.received.append((now, payload))
            self._command(kind, payload, now)

    def _command(self, kind: str, p: bytes, now: float) -> None:
        n = len(p)
        if kind == "?" and n == 1:
            self._send(b"?" + self.config.firmware_id.encode())
        elif kind in "imb" and n == 5:
            stream = _STREAMS[p[0]]
            period = struct.unpack_from(">I", p, 1)[0] * 1e-6
            self._periods_s[stream] = period
            self._due[stream] = now + period if period > 0 else math.inf
        elif kind == "g" and n == 2 and p[1] in self._rotors:
            r = self._rotors[p[1]]
            if not (r.starting or r.spinning or r.emergency):
                r.starting, r.start_t = True, now
                self._send(b"N" + f"motor {p[1]} starting".encode())
        elif kind == "x" and n == 1:
            for r in self._rotors.values():
                self._stop(r)
        elif kind == "x" and n == 2 and p[1] in self._rotors:
            self._stop(self._rotors[p[1]])
        elif kind == "w" and n >= 3 and n % 2 == 1:
            self._last_command_t = now
            for i, (half,) in enumerate(struct.iter_unpack(">h", p[1:]), start=1):
                r = self._rotors.get(i)
                if r is not None and r.spinning:  # the ESC ignores w until spinning
                    w = tk3.speed_from_half_period(half)
                    r.target_hz = math.copysign(min(abs(w), self.config.max_speed_hz), w)
        elif kind == "q" and n >= 3 and n % 2 == 1:
            self._last_command_t = now
            for i, (raw,) in enumerate(struct.iter_unpack(">h", p[1:]), start=1):
                r = self._rotors.get(i)
                if r is not None and r.spinning:
                    r.target_hz = raw / tk3.THROTTLE_FULL_SCALE * self.config.max_speed_hz
        elif kind == "~" and n == 3:
            pass
        else:
            self.rejected["bad_command"] += 1

    @staticmethod
    def _stop(r: _Rotor) -> None:
        r.starting = r.spinning = r.emergency = False
        r.target_hz = 0.0
        r.failed_starts = 0

    # ---- time and bytes out

    def _advance(self, now: float) -> None:
        t0 = self._t
        self._t = now
        if t0 is None or now <= t0:
            return
        cfg = self.config
        alpha = 1.0 - math.exp(-(now - t0) / cfg.rotor_time_constant_s)
        watchdog = now - self._last_command_t > cfg.watchdog_s
        disarm = now - self._last_command_t > cfg.disarm_timeout_s
        for motor, r in self._rotors.items():
            if r.starting and now - r.start_t >= cfg.spin_up_s:
                r.starting = False
                if motor in self.failing_motors:
                    r.failed_starts += 1
                    if r.failed_starts >= cfg.failed_starts_to_emergency:
                        r.emergency = True
                else:
                    r.spinning = True
                    r.speed_hz = r.target_hz = _LOWEST_HZ
                    self._last_command_t = max(self._last_command_t, now)
            if r.spinning and disarm:
                self._send(b"N" + f"motor {motor} disarm timeout".encode())
                self._stop(r)
            elif r.spinning and watchdog:
                r.target_hz = math.copysign(_LOWEST_HZ, r.target_hz or 1.0)
            r.speed_hz += (r.target_hz - r.speed_hz) * alpha

    def poll(self, now: float) -> bytes:
        self._advance(now)
        for stream in ("I", "M", "B"):
            period = self._periods_s[stream]
            if period <= 0:
                continue
            if now >= self._due[stream]:
                self._emit(stream)
                # keep the nominal rate, but do not burst to catch up after a stall
                self._due[stream] = max(self._due[stream] + period, now)
        out, self._out = bytes(self._out), bytearray()
        return out

    def _send(self, payload: bytes) -> None:
        self._out += tk3.encode_frame(payload)

    def _emit(self, stream: str) -> None:
        if stream == "M":
            for motor, r in self._rotors.items():
                self._send(self._motor_payload(motor, r))
            return
        seq = self._seq[stream] = (self._seq[stream] + 1) & 0xFF
        if stream == "B":
            current = sum(self._current_a(r) for r in self._rotors.values())
            mv = int(1000 * (self.config.battery_v - 0.02 * current))
            self._send(struct.pack(">cBH", b"B", seq, max(0, mv)))
        else:
            values = [0, 0, 9810, 0, 0, 0]
            if self.config.imu_temperature:
                self._send(struct.pack(">cB7h", b"I", seq, *values, 2500))
            else:
                self._send(struct.pack(">cB6h", b"I", seq, *values))

    def _current_a(self, r: _Rotor) -> float:
        return 0.2 + 6e-4 * r.speed_hz**2 if r.spinning else 0.0

    def _motor_payload(self, motor: int, r: _Rotor) -> bytes:
        r.seq = (r.seq + 1) & 0xFF
        state = motor
        state |= tk3.STATE_EMERGENCY if r.emergency else 0
        state |= tk3.STATE_SPINNING if r.spinning else 0
        state |= tk3.STATE_STARTING if r.starting else 0
        period = tk3.half_period_us(r.speed_hz) if r.spinning else 0
        pwm = int(tk3.THROTTLE_FULL_SCALE * r.speed_hz / self.config.max_speed_hz)
        pwm = max(-tk3.THROTTLE_FULL_SCALE, min(tk3.THROTTLE_FULL_SCALE, pwm))
        current_ma = min(0xFFFF, int(1000 * self._current_a(r)))
        return struct.pack(">cBBhhH", b"M", r.seq, state, period, pwm, current_ma)


# --------------------------------------------------------------------------------------------
# Arduino servo board (mirrors rospo_servo.ino)


@dataclass(frozen=True)
class ServoBoardModelConfig:
    """Constants compiled into the sketch (same names there, in capitals)."""

    id_text: str = sp.BOARD_ID
    hard_min_cdeg: int = -9000
    hard_max_cdeg: int = 9000
    slew_cdeg_per_s: float = 36000.0
    default_feedback_ms: int = 20
    default_timeout_ms: int = 500


@dataclass
class _ServoChannel:
    min_cdeg: int
    max_cdeg: int
    target_cdeg: int = 0
    position_cdeg: float = 0.0


class ServoBoardModel:
    """The Arduino running rospo_servo.ino: clamped, rate-limited servos, feedback, failsafe."""

    def __init__(self, config: ServoBoardModelConfig | None = None) -> None:
        self.config = cfg = config or ServoBoardModelConfig()
        self.decoder = tk3.FrameDecoder(name="tk3 frame at emulated servo board")
        self.command_counts: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.channels = [_ServoChannel(cfg.hard_min_cdeg, cfg.hard_max_cdeg)
                         for _ in range(sp.SERVOS)]
        self.feedback_ms = cfg.default_feedback_ms
        self.timeout_ms = cfg.default_timeout_ms
        self.failsafe_mode = sp.FailsafeMode.HOLD
        self.failsafe = False
        self.clamped = False
        self.commanded = False
        self.rx_error = False
        self.last_seq = 0
        self._feedback_seq = 0
        self._last_command_t = -math.inf
        self._next_feedback_t = -math.inf
        self._t: float | None = None
        self._out = bytearray()
        self._send(b"N" + b"rospo-servo ready")  # what setup() says after a reset

    @property
    def servo_angle_rad(self) -> list[float]:
        """Angles the servos are driven to now (after rate limiting), rad from neutral."""
        return [math.radians(c.position_cdeg / 100.0) for c in self.channels]

    def receive(self, data: bytes, now: float) -> None:
        self._advance(now)
        before = self._framing_errors()
        for payload in self.decoder.feed(data):
            self.command_counts[chr(payload[0])] += 1
            self._command(payload, now)
        if self._framing_errors() != before:
            self.rx_error = True

    def _framing_errors(self) -> int:
        # as in the sketch, bytes outside frames are not an error
        return sum(n for reason, n in self.decoder.rejected.items() if reason != "outside_frame")

    def _command(self, p: bytes, now: float) -> None:
        cmd = sp.decode_host_command(p)
        if isinstance(cmd, sp.CommandError):
            self.rejected[cmd.reason] += 1
            self.rx_error = True
            if cmd.ack_type is not None:
                self._send(sp.ack_message(cmd.ack_type, cmd.result))
            return
        if isinstance(cmd, sp.Identify):
            self._send(sp.identity_message(self.config.id_text))
        elif isinstance(cmd, sp.SetAngles):
            self.last_seq = cmd.seq
            self.commanded = True
            self.failsafe = False
            self._last_command_t = now
            self.clamped = False
            for ch, want in zip(self.channels, cmd.angles_cdeg, strict=True):
                ch.target_cdeg = min(max(want, ch.min_cdeg), ch.max_cdeg)
                self.clamped |= ch.target_cdeg != want
        elif isinstance(cmd, sp.SetLimits):
            cfg = self.config
            lims = [(max(lo, cfg.hard_min_cdeg), min(hi, cfg.hard_max_cdeg))
                    for lo, hi in cmd.limits_cdeg]
            if any(lo > hi for lo, hi in lims):
                self._send(sp.ack_message("l", sp.AckResult.BAD_VALUE))
                return
            for ch, (lo, hi) in zip(self.channels, lims, strict=True):
                ch.min_cdeg, ch.max_cdeg = lo, hi
                ch.target_cdeg = min(max(ch.target_cdeg, lo), hi)
            self._send(sp.ack_message("l", sp.AckResult.OK))
        elif isinstance(cmd, sp.SetFeedback):
            self.feedback_ms = cmd.period_ms
            self._next_feedback_t = now
            self._send(sp.ack_message("f", sp.AckResult.OK))
        elif isinstance(cmd, sp.SetFailsafe):
            self.timeout_ms, self.failsafe_mode = cmd.timeout_ms, cmd.mode
            self._send(sp.ack_message("t", sp.AckResult.OK))

    def _advance(self, now: float) -> None:
        t0 = self._t
        self._t = now
        if t0 is None or now <= t0:
            return
        if (self.commanded and not self.failsafe and self.timeout_ms > 0
                and (now - self._last_command_t) * 1000.0 > self.timeout_ms):
            self.failsafe = True
            for ch in self.channels:
                if self.failsafe_mode is sp.FailsafeMode.NEUTRAL:
                    ch.target_cdeg = min(max(0, ch.min_cdeg), ch.max_cdeg)
                else:
                    ch.target_cdeg = round(ch.position_cdeg)
        step = self.config.slew_cdeg_per_s * (now - t0)
        for ch in self.channels:
            error = ch.target_cdeg - ch.position_cdeg
            ch.position_cdeg += max(-step, min(step, error))

    def poll(self, now: float) -> bytes:
        self._advance(now)
        if self.feedback_ms > 0 and now >= self._next_feedback_t:
            self._next_feedback_t = max(self._next_feedback_t + self.feedback_ms / 1000.0, now)
            self._feedback_seq = (self._feedback_seq + 1) & 0xFF
            status = 0
            status |= sp.STATUS_FAILSAFE if self.failsafe else 0
            status |= sp.STATUS_CLAMPED if self.clamped else 0
            status |= sp.STATUS_MOVING if any(
                round(c.position_cdeg) != c.target_cdeg for c in self.channels) else 0
            status |= 0 if self.commanded else sp.STATUS_NEVER_COMMANDED
            status |= sp.STATUS_RX_ERROR if self.rx_error else 0
            self.rx_error = False
            self._send(sp.feedback_message(
                self._feedback_seq, status, self.last_seq,
                [c.target_cdeg for c in self.channels],
                [round(c.position_cdeg) for c in self.channels]))
        out, self._out = bytes(self._out), bytearray()
        return out

    def _send(self, payload: bytes) -> None:
        self._out += tk3.encode_frame(payload)


# --------------------------------------------------------------------------------------------
# pseudo-terminal runner


@dataclass
class PtyServer:
    """A model served on a pseudo-terminal by a thread. Hold ``lock`` to read the model."""

    model: DeviceModel
    path: str
    baud: int | None
    lock: threading.Lock = field(default_factory=threading.Lock)
    noise_bytes: int = 0
    _master: int = -1
    _slave: int = -1
    _thread: threading.Thread | None = None
    _stop: threading.Event = field(default_factory=threading.Event)

    def close(self) -> None:
        """Stop serving and close the pseudo-terminal (the host then sees the port vanish)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def hangup(self) -> None:
        """Unplug the device: the host's next read fails (serial loss)."""
        self.close()

    def __enter__(self) -> PtyServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _baud_constant(baud: int) -> int:
    value = getattr(termios, f"B{baud}", None)
    if value is None:
        raise ValueError(f"baud rate {baud} has no termios constant here")
    return value


def run_on_pty(model: DeviceModel, baud: int | None = None, tick_s: float = 0.002,
               seed: int = 0) -> PtyServer:
    """Serve ``model`` on a new pseudo-terminal from a daemon thread; returns the server.

    ``server.path`` is the slave (``/dev/pts/N``) to open with pyserial. With ``baud``, the
    device only understands the port when it is set to that speed; otherwise both directions
    carry noise that never contains ``'^'``. ``tick_s``: the longest the thread sleeps with
    nothing to read, so the model's own streams (motor data at 100 Hz, feedback at 50 Hz) keep
    their rate within it; host bytes wake it at once.
    """
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo or line editing before the host configures the port
    os.set_blocking(master, False)
    server = PtyServer(model=model, path=os.ttyname(slave), baud=baud,
                       _master=master, _slave=slave)
    wanted = _baud_constant(baud) if baud is not None else None
    rng = random.Random(seed)

    def noise(n: int) -> bytes:
        return bytes(rng.choice(_NOISE_BYTES) for _ in range(n))

    def line_ok() -> bool:
        return wanted is None or termios.tcgetattr(master)[5] == wanted

    def serve() -> None:
        pending = bytearray()
        while not server._stop.is_set():
            try:
                readable, _, _ = select.select([master], [master] if pending else [], [], tick_s)
                now = time.monotonic()
                data = os.read(master, 65536) if readable else b""
                # the host's line speed is read only when bytes flow: a syscall on every
                # wake-up was a quarter of the hardware process's time
                ok = line_ok() if data else True
            except BlockingIOError:
                data, ok = b"", True
            except OSError:
                if not server._stop.is_set():
                    log.debug("pty %s closed", server.path)
                return
            with server.lock:
                if data:
                    if not ok:
                        server.noise_bytes += len(data)
                        data = noise(len(data))
                    model.receive(data, now)
                out = model.poll(now)
            try:
                if out:
                    pending += out if (ok if data else line_ok()) else noise(len(out))
                if pending:
                    n = os.write(master, pending)
                    del pending[:n]
            except BlockingIOError:
                pass
            except OSError:
                if not server._stop.is_set():
                    log.debug("pty %s closed", server.path)
                return

    server._thread = threading.Thread(target=serve, name=f"pty-{server.path}", daemon=True)
    server._thread.start()
    return server


_NOISE_BYTES = bytes(b for b in range(256) if b != tk3.FRAME_START)


def main(argv: list[str] | None = None) -> int:
    """``python -m hardware.rospo.emulated_devices flight-ctrl|servo [--baud N]``."""
    parser = argparse.ArgumentParser(description="Serve an emulated rig device on a pty.")
    parser.add_argument("device", choices=["flight-ctrl", "servo"])
    parser.add_argument("--baud", type=int, default=None,
                        help="only answer when the port is set to this rate")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    model: DeviceModel = FlightCtrlModel() if args.device == "flight-ctrl" else ServoBoardModel()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with run_on_pty(model, baud=args.baud) as server:
        print(server.path, flush=True)
        while not done.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
