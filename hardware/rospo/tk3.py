"""Sans-I/O codec of the tk3 serial protocol (host <-> MikroKopter Flight-Ctrl, LAAS firmware).

Implements the facts of ``docs/tk3.md``:

* framing ``'^' payload '$'``, the bytes ``^ $ \\ !`` escaped as ``'\\'`` + bitwise complement,
  ``'!'`` aborts a frame, a new ``'^'`` restarts one, bytes outside frames are ignored, a payload
  over 64 bytes is dropped (:func:`encode_frame`, :class:`FrameDecoder`);
* the payloads of every host -> Flight-Ctrl command (``*_command`` functions; they return the
  payload, frame it with :func:`encode_frame`);
* the decoding of every Flight-Ctrl -> host message into frozen dataclasses, with per-stream
  sequence tracking (:class:`MessageDecoder`, :class:`SequenceTracker`);
* the firmware id check (``?mkfl1.9``, version >= 1.8) (:func:`parse_firmware_id`).

Nothing here touches a clock, a file descriptor or a thread: bytes in, bytes/messages out.
Malformed input never raises: it is dropped and counted by reason (``rejected`` counters).
Integers on the wire are big-endian.
"""

from __future__ import annotations

import logging
import math
import re
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

log = logging.getLogger(__name__)

FRAME_START = 0x5E  # '^'
FRAME_END = 0x24  # '$'
ESCAPE = 0x5C  # '\'
ABORT = 0x21  # '!'
MAX_PAYLOAD = 64
"""Longest payload a receiver accepts (docs/tk3.md; the reference decoder's buffer)."""

LOWEST_SPEED_HALF_PERIOD = 32767
"""Half-period (µs) that means "lowest speed" to the ESC."""
LOWEST_SPEED_THRESHOLD_HZ = 1e6 / 65535
"""Below this |speed| (≈ 15.26 Hz) the half-period does not fit an int16: lowest speed is sent."""
THROTTLE_FULL_SCALE = 1023
MAX_MOTORS = 8

_SPECIALS = frozenset((FRAME_START, FRAME_END, ESCAPE, ABORT))
_SPECIAL_RE = re.compile(rb"[\^$\\!]")


class RejectionLog:
    """Counts rejected inputs by reason and logs them without flooding the log.

    The first rejection of each reason and then every power-of-two count is logged at WARNING,
    the others at DEBUG: a broken link at 1 kHz stays visible without writing 1000 lines a second.
    """

    def __init__(self, logger: logging.Logger, what: str) -> None:
        self.counts: Counter[str] = Counter()
        self._log = logger
        self._what = what

    def add(self, reason: str, detail: str = "", n: int = 1) -> None:
        before = self.counts[reason]
        self.counts[reason] = after = before + n
        # a power of two crossed in (before, after]: log at warning
        level = logging.WARNING if (after.bit_length() != before.bit_length()) else logging.DEBUG
        if self._log.isEnabledFor(level):
            self._log.log(level, "%s rejected: %s%s (%d so far)", self._what, reason,
                          f" ({detail})" if detail else "", after)


# --------------------------------------------------------------------------------------------
# framing


def escape_payload(payload: bytes) -> bytes:
    """Escape ``^ $ \\ !`` as ``'\\'`` + the byte's bitwise complement (docs/tk3.md, Framing)."""
    if not any(b in _SPECIALS for b in payload):
        return bytes(payload)
    out = bytearray()
    for b in payload:
        if b in _SPECIALS:
            out.append(ESCAPE)
            out.append(~b & 0xFF)
        else:
            out.append(b)
    return bytes(out)


def encode_frame(payload: bytes) -> bytes:
    """Frame one payload: ``'^' escaped(payload) '$'``.

    Raises ``ValueError`` for an empty payload or one over :data:`MAX_PAYLOAD` bytes, which the
    receiver would drop: only our own code builds payloads, so that is a programming error.
    """
    if not payload:
        raise ValueError("tk3 payload must not be empty")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"tk3 payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return b"^" + escape_payload(payload) + b"$"


class FrameDecoder:
    """Incremental tk3 deframer: ``feed(bytes) -> [payload, ...]``.

    Follows the reference decoder (rotorcraft-genom3 ``mk_recv_msg``) with two stricter rules,
    because frames carry no checksum and the escape is the only integrity check left:
    a frame ending right after ``'\\'`` (``dangling_escape``) or holding ``'\\' '\\'``
    (``bad_escape``) is dropped instead of passed on.

    Rejection reasons (``rejected`` counter): ``aborted`` ('!' inside a frame), ``restarted``
    ('^' inside a non-empty frame), ``oversized`` (payload over ``max_payload``), ``empty``
    (``^$``), ``dangling_escape``, ``bad_escape``, ``outside_frame`` (counts bytes, not frames).
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD, name: str = "tk3 frame") -> None:
        self.max_payload = max_payload
        self.frames = 0
        self._rejections = RejectionLog(log, name)
        self._in_frame = False
        self._escape = False
        self._dropping = False  # inside a frame already rejected: swallow it to its end
        self._buf = bytearray()

    @property
    def rejected(self) -> Counter[str]:
        return self._rejections.counts

    def reset(self) -> None:
        """Forget any partial frame (e.g. after reopening the port at another baud rate)."""
        self._in_frame = self._escape = self._dropping = False
        self._buf.clear()

    def feed(self, data: bytes) -> list[bytes]:
        """Consume ``data`` (any split of the byte stream) and return the complete payloads."""
        out: list[bytes] = []
        i, n = 0, len(data)
        while i < n:
            if not self._in_frame:
                j = data.find(b"^", i)
                if j < 0:
                    self._rejections.add("outside_frame", n=n - i)
                    break
                if j > i:
                    self._rejections.add("outside_frame", n=j - i)
                self._begin()
                i = j + 1
                continue
            m = _SPECIAL_RE.search(data, i)
            end = m.start() if m else n
            if end > i:
                self._append(data[i:end])
            if m is None:
                break
            self._special(data[end], out)
            i = end + 1
        return out

    def _begin(self) -> None:
        self._in_frame = True
        self._escape = self._dropping = False
        self._buf.clear()

    def _append(self, chunk: bytes) -> None:
        if self._dropping:
            return
        if self._escape:
            chunk = bytes((~chunk[0] & 0xFF,)) + chunk[1:]
            self._escape = False
        if len(self._buf) + len(chunk) > self.max_payload:
            self._rejections.add("oversized", f"over {self.max_payload} bytes")
            self._dropping = True
            self._buf.clear()
            return
        self._buf += chunk

    def _special(self, c: int, out: list[bytes]) -> None:
        if c == FRAME_START:
            if not self._dropping and (self._buf or self._escape):
                self._rejections.add("restarted", f"{len(self._buf)} bytes lost")
            self._begin()
        elif c == ABORT:
            if not self._dropping:
                self._rejections.add("aborted")
            self._in_frame = False
        elif c == FRAME_END:
            if self._dropping:
                pass
            elif self._escape:
                self._rejections.add("dangling_escape")
            elif not self._buf:
                self._rejections.add("empty")
            else:
                self.frames += 1
                out.append(bytes(self._buf))
            self._in_frame = False
        elif not self._dropping:  # ESCAPE
            if self._escape:
                self._rejections.add("bad_escape")
                self._dropping = True
            else:
                self._escape = True


# --------------------------------------------------------------------------------------------
# host -> Flight-Ctrl commands (payloads; frame them with encode_frame)


class Stream(Enum):
    """Periodic Flight-Ctrl streams and the command letter that sets their period."""

    IMU = "i"
    MOTOR = "m"
    BATTERY = "b"


def identify_command() -> bytes:
    """``?``: ask for the firmware id (reply ``?`` + ASCII id)."""
    return b"?"


def period_command(stream: Stream, period_us: int) -> bytes:
    """``i``/``m``/``b`` + u32 period in µs (0 switches the stream off)."""
    if not 0 <= period_us <= 0xFFFFFFFF:
        raise ValueError(f"stream period {period_us} µs out of u32 range")
    return stream.value.encode() + struct.pack(">I", int(period_us))


def _check_motor(motor: int) -> int:
    if not 1 <= motor <= MAX_MOTORS:
        raise ValueError(f"motor id {motor} not in 1..{MAX_MOTORS}")
    return motor


def start_command(motor: int) -> bytes:
    """``g`` + u8 motor id (1-based): spin up that motor."""
    return b"g" + bytes((_check_motor(motor),))


def stop_command(motor: int | None = None) -> bytes:
    """``x`` stops all motors; ``x`` + u8 id stops one."""
    return b"x" if motor is None else b"x" + bytes((_check_motor(motor),))


def half_period_us(speed_hz: float) -> int:
    """Velocity set-point of one motor as the ESC wants it: signed half-period in µs.

    ``p = 1e6/2/w`` (w in Hz = rev/s), truncated toward zero; ``|w| < 1e6/65535`` gives
    ``copysign(32767, w)`` (lowest speed). Same expression as the LAAS host, including the sign of
    ``-0.0``. Raises ``ValueError`` for a non-finite speed or one too high to encode (> 500 kHz).
    """
    if not math.isfinite(speed_hz):
        raise ValueError(f"speed {speed_hz!r} Hz is not finite")
    if abs(speed_hz) < LOWEST_SPEED_THRESHOLD_HZ:
        return int(math.copysign(LOWEST_SPEED_HALF_PERIOD, speed_hz))
    p = int(1e6 / 2 / speed_hz)
    if p == 0:
        raise ValueError(f"speed {speed_hz} Hz too high for a half-period in µs")
    return p


def speed_from_half_period(period_us: int) -> float:
    """Inverse of :func:`half_period_us` as the Flight-Ctrl reports it: ``1e6/2/p`` Hz, 0 for 0."""
    return 1e6 / 2 / period_us if period_us else 0.0


def velocity_command(speeds_hz: Sequence[float]) -> bytes:
    """``w`` + N × int16 half-periods (µs), motor 1 first (see :func:`half_period_us`)."""
    if not 1 <= len(speeds_hz) <= MAX_MOTORS:
        raise ValueError(f"{len(speeds_hz)} velocity set-points, expected 1..{MAX_MOTORS}")
    return b"w" + struct.pack(f">{len(speeds_hz)}h", *(half_period_us(w) for w in speeds_hz))


def throttle_command(percent: Sequence[float]) -> bytes:
    """``q`` + N × int16 open-loop throttle: ``percent × 1023/100`` truncated, clipped to ±1023."""
    if not 1 <= len(percent) <= MAX_MOTORS:
        raise ValueError(f"{len(percent)} throttle values, expected 1..{MAX_MOTORS}")
    raw = []
    for p in percent:
        if not math.isfinite(p):
            raise ValueError(f"throttle {p!r} % is not finite")
        raw.append(max(-THROTTLE_FULL_SCALE,
                       min(THROTTLE_FULL_SCALE, int(p * THROTTLE_FULL_SCALE / 100))))
    return b"q" + struct.pack(f">{len(raw)}h", *raw)


def beep_command(frequency_hz: int) -> bytes:
    """``~`` + u16 frequency in Hz."""
    if not 0 <= frequency_hz <= 0xFFFF:
        raise ValueError(f"beep frequency {frequency_hz} Hz out of u16 range")
    return b"~" + struct.pack(">H", int(frequency_hz))


# --------------------------------------------------------------------------------------------
# Flight-Ctrl -> host messages

STATE_EMERGENCY = 0x80
STATE_SPINNING = 0x20
STATE_STARTING = 0x10
STATE_MOTOR_ID = 0x0F


@dataclass(frozen=True, slots=True)
class MotorData:
    """``M``: one motor's state. speed in Hz (0 unless spinning), throttle in %, current in A."""

    seq: int
    motor: int
    emergency: bool
    spinning: bool
    starting: bool
    period_us: int
    speed_hz: float
    throttle_pct: float
    current_a: float


@dataclass(frozen=True, slots=True)
class Battery:
    """``B``: battery voltage in V."""

    seq: int
    voltage_v: float


@dataclass(frozen=True, slots=True)
class Imu:
    """``I``: accelerations (m/s²) and angular rates (rad/s), board frame.

    ``temperature_raw`` is the optional int16 of the 16-byte variant, passed on unscaled
    (its unit is not documented in docs/tk3.md).
    """

    seq: int
    accel: tuple[float, float, float]
    gyro: tuple[float, float, float]
    temperature_raw: int | None = None


@dataclass(frozen=True, slots=True)
class ClockRate:
    """``T``: an ESC's clock rate report (logged only)."""

    motor: int
    rate: int


@dataclass(frozen=True, slots=True)
class FirmwareId:
    """A parsed firmware id such as ``mkfl1.9``. ``family`` is ``None`` when unrecognised."""

    text: str
    family: str | None
    version: tuple[int, ...]
    supported: bool

    def describe(self) -> str:
        if self.family is None:
            return f"unsupported device id {self.text!r}"
        if not self.supported:
            need = ".".join(map(str, FIRMWARE_MIN_VERSION[self.family]))
            return f"firmware {self.text!r} too old, {self.family} >= {need} required"
        return f"firmware {self.text!r}"


@dataclass(frozen=True, slots=True)
class Identity:
    """``?``: the reply to identify."""

    firmware: FirmwareId


@dataclass(frozen=True, slots=True)
class Text:
    """``N`` info / ``A`` warning / ``E`` error text from the Flight-Ctrl."""

    level: str
    text: str


Message = MotorData | Battery | Imu | ClockRate | Identity | Text

FIRMWARE_MIN_VERSION: dict[str, tuple[int, ...]] = {
    "mkbl": (1, 8),
    "mkfl": (1, 8),
    "flymu": (1, 8),
    "chimera": (1, 0),
}
"""Device families speaking tk3 and the oldest firmware accepted (as the LAAS host)."""

_FIRMWARE_RE = re.compile(r"^.?(mkbl|mkfl|flymu|chimera)(\d+(?:\.\d+)*)")


def parse_firmware_id(text: str) -> FirmwareId:
    """Parse an id like ``mkfl1.9`` and check the minimum version (``mkfl`` >= 1.8).

    Versions compare as integer tuples, so ``1.10`` is newer than ``1.9`` (the C host's
    ``%lf`` would read it as 1.1). One leading character is tolerated, as the C host does for
    ``mkbl`` ids.
    """
    m = _FIRMWARE_RE.match(text)
    if m is None:
        return FirmwareId(text=text, family=None, version=(), supported=False)
    family = m.group(1)
    version = tuple(int(part) for part in m.group(2).split("."))
    return FirmwareId(text=text, family=family, version=version,
                      supported=version >= FIRMWARE_MIN_VERSION[family])


class SequenceTracker:
    """Per-stream u8 sequence numbers: a repeated seq is a duplicate, a jump is loss."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.received: Counter[str] = Counter()
        self.duplicates: Counter[str] = Counter()
        self.lost: Counter[str] = Counter()

    def observe(self, stream: str, seq: int) -> bool:
        """Record ``seq`` on ``stream``; False for a duplicate (the caller drops it)."""
        last = self.last.get(stream)
        if last is not None:
            if seq == last:
                self.duplicates[stream] += 1
                return False
            gap = (seq - last - 1) & 0xFF
            if gap:
                self.lost[stream] += gap
        self.last[stream] = seq
        self.received[stream] += 1
        return True


_I16 = struct.Struct(">h")
_MOTOR = struct.Struct(">BBhhH")
_BATTERY = struct.Struct(">BH")
_IMU = struct.Struct(">B6h")
_IMU_T = struct.Struct(">B7h")
_TEXT_LEVELS = frozenset(b"NAE")


class MessageDecoder:
    """Flight-Ctrl -> host: ``feed(bytes) -> [Message, ...]`` (framing, decoding, sequences).

    Rejection reasons (``rejected``; framing ones are in ``frames.rejected``): ``unknown_type``,
    ``bad_length`` (length includes the type byte, docs/tk3.md table), ``bad_motor_id``,
    ``duplicate`` (same seq as the previous message of that stream; dropped as the C host does).
    """

    def __init__(self) -> None:
        self.frames = FrameDecoder(name="tk3 frame from Flight-Ctrl")
        self.sequences = SequenceTracker()
        self._rejections = RejectionLog(log, "tk3 message")

    @property
    def rejected(self) -> Counter[str]:
        return self._rejections.counts

    def feed(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        for payload in self.frames.feed(data):
            msg = self.decode(payload)
            if msg is not None:
                out.append(msg)
        return out

    def decode(self, payload: bytes) -> Message | None:
        """Decode one payload; ``None`` (and a counted reason) if it is not acceptable."""
        kind = payload[0]
        n = len(payload)
        if kind == 0x4D:  # 'M'
            if n != 9:
                return self._reject("bad_length", f"M of {n} bytes, expected 9")
            seq, state, period, pwm, current_ma = _MOTOR.unpack_from(payload, 1)
            motor = state & STATE_MOTOR_ID
            if not 1 <= motor <= MAX_MOTORS:
                return self._reject("bad_motor_id", f"M for motor {motor}")
            if not self.sequences.observe(f"M{motor}", seq):
                return self._reject("duplicate", f"M{motor} seq {seq}")
            spinning = bool(state & STATE_SPINNING)
            return MotorData(
                seq=seq, motor=motor, emergency=bool(state & STATE_EMERGENCY),
                spinning=spinning, starting=bool(state & STATE_STARTING), period_us=period,
                speed_hz=speed_from_half_period(period) if spinning else 0.0,
                throttle_pct=pwm * 100.0 / THROTTLE_FULL_SCALE, current_a=current_ma / 1000.0)
        if kind == 0x42:  # 'B'
            if n != 4:
                return self._reject("bad_length", f"B of {n} bytes, expected 4")
            seq, mv = _BATTERY.unpack_from(payload, 1)
            if not self.sequences.observe("B", seq):
                return self._reject("duplicate", f"B seq {seq}")
            return Battery(seq=seq, voltage_v=mv / 1000.0)
        if kind == 0x49:  # 'I'
            if n == 14:
                seq, *v = _IMU.unpack_from(payload, 1)
                temperature = None
            elif n == 16:
                seq, *v, temperature = _IMU_T.unpack_from(payload, 1)
            else:
                return self._reject("bad_length", f"I of {n} bytes, expected 14 or 16")
            if not self.sequences.observe("I", seq):
                return self._reject("duplicate", f"I seq {seq}")
            return Imu(seq=seq, accel=(v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0),
                       gyro=(v[3] / 1000.0, v[4] / 1000.0, v[5] / 1000.0),
                       temperature_raw=temperature)
        if kind == 0x54:  # 'T'
            if n != 3:
                return self._reject("bad_length", f"T of {n} bytes, expected 3")
            if not 1 <= payload[1] <= MAX_MOTORS:
                return self._reject("bad_motor_id", f"T for motor {payload[1]}")
            return ClockRate(motor=payload[1], rate=payload[2])
        if kind == 0x3F:  # '?'
            text = payload[1:].decode("ascii", errors="replace")
            return Identity(firmware=parse_firmware_id(text))
        if kind in _TEXT_LEVELS:
            return Text(level=chr(kind), text=payload[1:].decode("ascii", errors="replace"))
        return self._reject("unknown_type", f"type byte 0x{kind:02x}")

    def _reject(self, reason: str, detail: str) -> None:
        self._rejections.add(reason, detail)
        return None
