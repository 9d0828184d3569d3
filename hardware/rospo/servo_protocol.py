"""Our serial protocol to the Arduino that drives the four turret servos, and its host session.

Framing is tk3's (:mod:`hardware.rospo.tk3`): ``'^' payload '$'``, ``^ $ \\ !`` escaped as
``'\\'`` + complement, no checksum, payload <= 64 bytes, first byte = message type, integers
big-endian. Angles are **int16 centi-degrees from the servo's neutral** (0 = 1500 µs pulse),
positive counter-clockwise seen from above; the board's compiled hard limits are ±90°.
The sketch is ``deploy/arduino/rospo_servo/rospo_servo.ino``; 115200 baud, 8N1.

Host -> board

=====  =====================================  ==============================================
type   arguments                              meaning
=====  =====================================  ==============================================
``?``  —                                      identify; reply ``?rospo-servo1.0``
``a``  seq u8, 4 × i16 angle (cdeg)           target angles, servo 1 first; also the
                                              keep-alive of the failsafe. Clamped on the
                                              board to its limits (status ``CLAMPED``)
``l``  4 × (i16 min, i16 max) (cdeg)          soft limits, intersected with the hard limits;
                                              ack ``K l``; min > max -> ``BAD_VALUE``
``f``  u16 period (ms), 0 = off               feedback period (default 20 ms); ack ``K f``
``t``  u16 timeout (ms), u8 mode              failsafe after no ``a`` for timeout (0 = never):
                                              mode 0 hold where it is, 1 go to neutral
                                              (default 500 ms, hold); ack ``K t``
=====  =====================================  ==============================================

Board -> host (lengths include the type byte)

=====  ====  ==================================================================================
type   len   layout
=====  ====  ==================================================================================
``?``  any   ASCII id ``rospo-servo<major>.<minor>`` (major 1 required)
``F``  20    seq u8, status u8, last ``a`` seq u8, 4 × i16 target (cdeg, after clamping),
             4 × i16 position (cdeg: what the board drives now, after rate limiting at 360°/s;
             hobby servos do not report their shaft angle)
``K``  3     acknowledged type (ASCII), result u8: 0 ok, 1 bad length, 2 bad value
``N``  any   info text;   ``E``: error text
=====  ====  ==================================================================================

Status bits of ``F``: ``0x01`` failsafe active, ``0x02`` last target clamped, ``0x04`` moving
(position != target), ``0x08`` never commanded since reset, ``0x10`` a malformed frame was
received since the previous feedback.

The host session (:class:`ServoSession`) is sans-I/O like ``esc_protocol.EscSession``:
identify (``?`` up to 4 times 500 ms apart), configure (``l``, ``f``, ``t``,
re-sent until acknowledged), then ``a`` on every change and at least every 20 ms, feedback
tracking, and silence detection (no ``F`` for 250 ms).
"""

from __future__ import annotations

import enum
import logging
import math
import re
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from hardware.rospo import tk3

log = logging.getLogger(__name__)

SERVOS = 4
BOARD_ID = "rospo-servo1.0"
PROTOCOL_MAJOR = 1

STATUS_FAILSAFE = 0x01
STATUS_CLAMPED = 0x02
STATUS_MOVING = 0x04
STATUS_NEVER_COMMANDED = 0x08
STATUS_RX_ERROR = 0x10

_ANGLES = struct.Struct(">B4h")
_LIMITS = struct.Struct(">8h")
_U16 = struct.Struct(">H")
_FAILSAFE = struct.Struct(">HB")
_FEEDBACK = struct.Struct(">BBB4h4h")


class FailsafeMode(enum.IntEnum):
    HOLD = 0
    NEUTRAL = 1


class AckResult(enum.IntEnum):
    OK = 0
    BAD_LENGTH = 1
    BAD_VALUE = 2


class ServoConfigError(ValueError):
    """A servo configuration value is invalid (one-line message naming it)."""


def rad_to_cdeg(angle_rad: float) -> int:
    """Radians -> int16 centi-degrees, rounded to nearest, saturated to the int16 range."""
    return max(-32768, min(32767, round(math.degrees(angle_rad) * 100.0)))


def cdeg_to_rad(angle_cdeg: float) -> float:
    return math.radians(angle_cdeg / 100.0)


def _check_four(values: Sequence[object], what: str) -> None:
    if len(values) != SERVOS:
        raise ValueError(f"{what}: {len(values)} values, expected {SERVOS}")


# ---------------------------------------------------------------- host -> board payloads


def identify_command() -> bytes:
    return b"?"


def angles_command(seq: int, angles_cdeg: Sequence[int]) -> bytes:
    """``a`` + seq u8 + 4 × i16 target angles (cdeg)."""
    _check_four(angles_cdeg, "angles")
    return b"a" + _ANGLES.pack(seq & 0xFF, *angles_cdeg)


def limits_command(limits_cdeg: Sequence[tuple[int, int]]) -> bytes:
    """``l`` + 4 × (i16 min, i16 max) (cdeg)."""
    _check_four(limits_cdeg, "limits")
    return b"l" + _LIMITS.pack(*(v for pair in limits_cdeg for v in pair))


def feedback_period_command(period_ms: int) -> bytes:
    return b"f" + _U16.pack(period_ms)


def failsafe_command(timeout_ms: int, mode: FailsafeMode) -> bytes:
    return b"t" + _FAILSAFE.pack(timeout_ms, int(mode))


# ---------------------------------------------------------------- board side (sketch, model)


@dataclass(frozen=True, slots=True)
class Identify:
    pass


@dataclass(frozen=True, slots=True)
class SetAngles:
    seq: int
    angles_cdeg: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class SetLimits:
    limits_cdeg: tuple[tuple[int, int], ...]


@dataclass(frozen=True, slots=True)
class SetFeedback:
    period_ms: int


@dataclass(frozen=True, slots=True)
class SetFailsafe:
    timeout_ms: int
    mode: FailsafeMode


@dataclass(frozen=True, slots=True)
class CommandError:
    """A host command the board rejects; ``ack_type`` set when the board acknowledges it."""

    reason: str
    ack_type: str | None = None
    result: AckResult = AckResult.BAD_LENGTH


HostCommand = Identify | SetAngles | SetLimits | SetFeedback | SetFailsafe


def decode_host_command(p: bytes) -> HostCommand | CommandError:
    """What the sketch's ``handle_frame`` does with one payload."""
    kind, n = p[0], len(p)
    if kind == 0x3F:  # '?'
        return Identify() if n == 1 else CommandError("bad_length")
    if kind == 0x61:  # 'a'
        if n != 1 + _ANGLES.size:
            return CommandError("bad_length")
        seq, *angles = _ANGLES.unpack_from(p, 1)
        return SetAngles(seq, tuple(angles))
    if kind == 0x6C:  # 'l'
        if n != 1 + _LIMITS.size:
            return CommandError("bad_length", "l")
        v = _LIMITS.unpack_from(p, 1)
        return SetLimits(tuple((v[2 * i], v[2 * i + 1]) for i in range(SERVOS)))
    if kind == 0x66:  # 'f'
        if n != 3:
            return CommandError("bad_length", "f")
        return SetFeedback(_U16.unpack_from(p, 1)[0])
    if kind == 0x74:  # 't'
        if n != 4:
            return CommandError("bad_length", "t")
        timeout, mode = _FAILSAFE.unpack_from(p, 1)
        if mode not in (0, 1):
            return CommandError("bad_value", "t", AckResult.BAD_VALUE)
        return SetFailsafe(timeout, FailsafeMode(mode))
    return CommandError("unknown_command")


def identity_message(text: str) -> bytes:
    return b"?" + text.encode("ascii")


def feedback_message(seq: int, status: int, command_seq: int, targets_cdeg: Sequence[int],
                     positions_cdeg: Sequence[int]) -> bytes:
    """``F`` payload (20 bytes)."""
    _check_four(targets_cdeg, "targets")
    _check_four(positions_cdeg, "positions")
    return b"F" + _FEEDBACK.pack(seq & 0xFF, status, command_seq & 0xFF, *targets_cdeg,
                                 *positions_cdeg)


def ack_message(command_type: str, result: AckResult) -> bytes:
    return b"K" + command_type.encode("ascii") + bytes((int(result),))


# ---------------------------------------------------------------- board -> host messages


@dataclass(frozen=True, slots=True)
class BoardIdentity:
    text: str
    version: tuple[int, ...]
    supported: bool


@dataclass(frozen=True, slots=True)
class Feedback:
    """``F``: angles in rad from neutral; ``status`` bits as in the module docstring."""

    seq: int
    status: int
    command_seq: int
    target_rad: tuple[float, ...]
    position_rad: tuple[float, ...]

    @property
    def failsafe(self) -> bool:
        return bool(self.status & STATUS_FAILSAFE)

    @property
    def clamped(self) -> bool:
        return bool(self.status & STATUS_CLAMPED)

    @property
    def moving(self) -> bool:
        return bool(self.status & STATUS_MOVING)

    @property
    def never_commanded(self) -> bool:
        return bool(self.status & STATUS_NEVER_COMMANDED)

    @property
    def rx_error(self) -> bool:
        return bool(self.status & STATUS_RX_ERROR)


@dataclass(frozen=True, slots=True)
class Ack:
    command_type: str
    result: AckResult


@dataclass(frozen=True, slots=True)
class BoardText:
    level: str
    text: str


BoardMessage = BoardIdentity | Feedback | Ack | BoardText

_ID_RE = re.compile(r"^rospo-servo(\d+)\.(\d+)")


def parse_board_id(text: str) -> BoardIdentity:
    m = _ID_RE.match(text)
    if m is None:
        return BoardIdentity(text, (), False)
    version = (int(m.group(1)), int(m.group(2)))
    return BoardIdentity(text, version, version[0] == PROTOCOL_MAJOR)


class BoardMessageDecoder:
    """Board -> host: ``feed(bytes) -> [BoardMessage, ...]``.

    Rejections (``rejected``; framing ones in ``frames.rejected``): ``unknown_type``,
    ``bad_length``, ``bad_ack`` (unknown result code), ``duplicate`` (feedback seq repeated).
    """

    def __init__(self) -> None:
        self.frames = tk3.FrameDecoder(name="tk3 frame from servo board")
        self.sequences = tk3.SequenceTracker()
        self._rejections = tk3.RejectionLog(log, "servo board message")

    @property
    def rejected(self) -> Counter[str]:
        return self._rejections.counts

    def feed(self, data: bytes) -> list[BoardMessage]:
        out: list[BoardMessage] = []
        for payload in self.frames.feed(data):
            msg = self.decode(payload)
            if msg is not None:
                out.append(msg)
        return out

    def decode(self, p: bytes) -> BoardMessage | None:
        kind, n = p[0], len(p)
        if kind == 0x46:  # 'F'
            if n != 1 + _FEEDBACK.size:
                return self._reject("bad_length", f"F of {n} bytes, expected 20")
            seq, status, cseq, *v = _FEEDBACK.unpack_from(p, 1)
            if not self.sequences.observe("F", seq):
                return self._reject("duplicate", f"F seq {seq}")
            return Feedback(seq, status, cseq, tuple(cdeg_to_rad(a) for a in v[:SERVOS]),
                            tuple(cdeg_to_rad(a) for a in v[SERVOS:]))
        if kind == 0x4B:  # 'K'
            if n != 3:
                return self._reject("bad_length", f"K of {n} bytes, expected 3")
            if p[2] not in AckResult._value2member_map_:
                return self._reject("bad_ack", f"result {p[2]}")
            return Ack(chr(p[1]), AckResult(p[2]))
        if kind == 0x3F:  # '?'
            return parse_board_id(p[1:].decode("ascii", errors="replace"))
        if kind in (0x4E, 0x45):  # 'N', 'E'
            return BoardText(chr(kind), p[1:].decode("ascii", errors="replace"))
        return self._reject("unknown_type", f"type byte 0x{kind:02x}")

    def _reject(self, reason: str, detail: str) -> None:
        self._rejections.add(reason, detail)
        return None


# ---------------------------------------------------------------- host session


@dataclass(frozen=True)
class ServoConfig:
    """Host policy of the servo link. Angles in rad (from neutral), times in s unless ``_ms``."""

    limits_rad: tuple[tuple[float, float], ...] = ((-math.pi / 2, math.pi / 2),) * SERVOS
    command_period_s: float = 0.02
    feedback_period_ms: int = 20
    failsafe_timeout_ms: int = 500
    failsafe_mode: FailsafeMode = FailsafeMode.HOLD
    # An Arduino resets when its port opens (DTR) and its bootloader waits 1.5-2 s before the
    # sketch answers: identify for 4 s, not 2.
    identify_attempts: int = 8
    identify_interval_s: float = 0.5
    config_attempts: int = 4
    config_resend_s: float = 0.25
    silence_timeout_s: float = 0.25

    def __post_init__(self) -> None:
        try:
            limits = tuple(tuple(float(v) for v in pair) for pair in self.limits_rad)
        except (TypeError, ValueError):
            limits = ()
        if len(limits) != SERVOS or any(len(p) != 2 for p in limits):
            raise ServoConfigError(f"servo.limits must be {SERVOS} [min, max] pairs (rad), "
                                   f"got {self.limits_rad!r}")
        for i, (lo, hi) in enumerate(limits, start=1):
            if not (math.isfinite(lo) and math.isfinite(hi) and -math.pi <= lo < hi <= math.pi):
                raise ServoConfigError(f"servo {i} limits [{lo}, {hi}] rad: need "
                                       f"-pi <= min < max <= pi")
        object.__setattr__(self, "limits_rad", limits)
        for name in ("command_period_s", "identify_interval_s", "config_resend_s",
                     "silence_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ServoConfigError(f"{name} must be a positive number of seconds, "
                                       f"got {value!r}")
        for name in ("feedback_period_ms", "failsafe_timeout_ms"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 0 <= value <= 0xFFFF):
                raise ServoConfigError(f"{name} must be an integer in 0..65535, got {value!r}")
        for name in ("identify_attempts", "config_attempts"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ServoConfigError(f"{name} must be >= 1")


class ServoPhase(enum.Enum):
    CLOSED = "closed"
    IDENTIFYING = "identifying"
    CONFIGURING = "configuring"
    READY = "ready"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class ServoIdentified:
    identity: BoardIdentity


@dataclass(frozen=True, slots=True)
class ServoLinkFailed:
    reason: str


@dataclass(frozen=True, slots=True)
class ServoConfigured:
    pass


@dataclass(frozen=True, slots=True)
class FeedbackUpdate:
    feedback: Feedback


@dataclass(frozen=True, slots=True)
class LinkSilent:
    age_s: float


@dataclass(frozen=True, slots=True)
class LinkRestored:
    pass


ServoEvent = (ServoIdentified | ServoLinkFailed | ServoConfigured | FeedbackUpdate | LinkSilent
              | LinkRestored)


class ServoSession:
    """Host side of the servo link (sans-I/O): ``poll(now) -> bytes``, ``receive(bytes, now)``."""

    def __init__(self, config: ServoConfig | None = None) -> None:
        self.config = config or ServoConfig()
        self.decoder = BoardMessageDecoder()
        self.phase = ServoPhase.CLOSED
        self.identity: BoardIdentity | None = None
        self.error: str | None = None
        self.feedback: Feedback | None = None
        self.link_ok = False
        self.sent: Counter[str] = Counter()
        self.clamped_setpoints = 0
        self._setpoint_rejections = tk3.RejectionLog(log, "servo set-point")
        self._events: list[ServoEvent] = []
        self._attempts = 0
        self._next_t = math.inf
        self._unacked: dict[str, bytes] = {}
        self._angles_cdeg: list[int] | None = None
        self._changed = False
        self._seq = 0
        self._last_a_t = -math.inf
        self._last_feedback_t = -math.inf

    @property
    def rejected_setpoints(self) -> Counter[str]:
        return self._setpoint_rejections.counts

    def take_events(self) -> list[ServoEvent]:
        events, self._events = self._events, []
        return events

    def feedback_age(self, now: float) -> float:
        """Seconds since the last feedback (or the end of configuring) at ``now``; inf before."""
        return now - self._last_feedback_t

    def connect(self, now: float) -> None:
        self.phase = ServoPhase.IDENTIFYING
        self.error = None
        self._attempts = 0
        self._next_t = now
        self.decoder.frames.reset()

    def set_angles(self, angles_rad: Sequence[float], now: float) -> None:
        """New target angles (rad from neutral, servo 1 first), clamped to ``limits_rad``."""
        try:
            values = [float(a) for a in angles_rad]
        except (TypeError, ValueError):
            self._setpoint_rejections.add("not_numbers")
            return
        if len(values) != SERVOS:
            self._setpoint_rejections.add("wrong_count", f"{len(values)} angles")
            return
        if not all(math.isfinite(a) for a in values):
            self._setpoint_rejections.add("not_finite", repr(values))
            return
        clamped = [min(max(a, lo), hi)
                   for a, (lo, hi) in zip(values, self.config.limits_rad, strict=True)]
        if clamped != values:
            self.clamped_setpoints += 1
        cdeg = [rad_to_cdeg(a) for a in clamped]
        if cdeg != self._angles_cdeg:
            self._angles_cdeg = cdeg
            self._changed = True

    def receive(self, data: bytes, now: float) -> list[ServoEvent]:
        for msg in self.decoder.feed(data):
            if isinstance(msg, Feedback):
                self.feedback = msg
                self._last_feedback_t = now
                if not self.link_ok and self.phase is ServoPhase.READY:
                    self.link_ok = True
                    self._events.append(LinkRestored())
                self._events.append(FeedbackUpdate(msg))
            elif isinstance(msg, BoardIdentity):
                self._on_identity(msg, now)
            elif isinstance(msg, Ack):
                self._on_ack(msg, now)
            else:
                level = logging.ERROR if msg.level == "E" else logging.INFO
                log.log(level, "servo board: %s", msg.text)
        return self.take_events()

    def _on_identity(self, ident: BoardIdentity, now: float) -> None:
        if self.phase is not ServoPhase.IDENTIFYING:
            return
        if not ident.supported:
            self._fail(f"unsupported servo board id {ident.text!r} (need rospo-servo1.x)")
            return
        log.info("servo board identified: %s", ident.text)
        self.identity = ident
        self._events.append(ServoIdentified(ident))
        cfg = self.config
        self._unacked = {
            "l": limits_command([(rad_to_cdeg(lo), rad_to_cdeg(hi)) for lo, hi in cfg.limits_rad]),
            "f": feedback_period_command(cfg.feedback_period_ms),
            "t": failsafe_command(cfg.failsafe_timeout_ms, cfg.failsafe_mode),
        }
        self.phase = ServoPhase.CONFIGURING
        self._attempts = 0
        self._next_t = now

    def _on_ack(self, ack: Ack, now: float) -> None:
        if self.phase is not ServoPhase.CONFIGURING or ack.command_type not in self._unacked:
            return
        if ack.result is not AckResult.OK:
            self._fail(f"servo board refused '{ack.command_type}': {ack.result.name.lower()}")
            return
        del self._unacked[ack.command_type]
        if not self._unacked:
            self.phase = ServoPhase.READY
            self.link_ok = True
            self._last_feedback_t = max(self._last_feedback_t, now)
            self._events.append(ServoConfigured())

    def _fail(self, reason: str) -> None:
        log.error("servo link failed: %s", reason)
        self.phase = ServoPhase.FAILED
        self.error = reason
        self.link_ok = False
        self._events.append(ServoLinkFailed(reason))

    def serial_lost(self, reason: str) -> None:
        self._fail(f"serial lost: {reason}")
        self.phase = ServoPhase.CLOSED

    def poll(self, now: float) -> bytes:
        out = bytearray()
        cfg = self.config
        if self.phase is ServoPhase.IDENTIFYING and now >= self._next_t:
            if self._attempts >= cfg.identify_attempts:
                self._fail(f"no reply to identify ('?') after {cfg.identify_attempts} attempts")
            else:
                self._attempts += 1
                out += self._frame(identify_command())
                self._next_t = now + cfg.identify_interval_s
        elif self.phase is ServoPhase.CONFIGURING and now >= self._next_t:
            if self._attempts >= cfg.config_attempts:
                self._fail(f"servo board did not acknowledge {sorted(self._unacked)}")
            else:
                self._attempts += 1
                for payload in self._unacked.values():
                    out += self._frame(payload)
                self._next_t = now + cfg.config_resend_s
        elif self.phase is ServoPhase.READY:
            if (self._angles_cdeg is not None
                    and (self._changed or now - self._last_a_t >= cfg.command_period_s)):
                self._seq = (self._seq + 1) & 0xFF
                out += self._frame(angles_command(self._seq, self._angles_cdeg))
                self._changed = False
                self._last_a_t = now
            age = now - self._last_feedback_t
            if cfg.feedback_period_ms and self.link_ok and age > cfg.silence_timeout_s:
                log.warning("no feedback from the servo board for %.2f s", age)
                self.link_ok = False
                self._events.append(LinkSilent(age))
        return bytes(out)

    def _frame(self, payload: bytes) -> bytes:
        self.sent[chr(payload[0])] += 1
        return tk3.encode_frame(payload)
