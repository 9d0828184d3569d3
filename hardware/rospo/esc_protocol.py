"""Sans-I/O host side of a Flight-Ctrl session over tk3 (identify, streams, start, run, stop).

The session is a state machine without clocks or I/O: every method takes ``now`` (seconds, any
monotonic origin); :meth:`EscSession.poll` returns the bytes to write, :meth:`EscSession.receive`
consumes bytes read and returns :class:`Event` objects. Policies are those of ``docs/tk3.md``
("Starting, running, stopping") and the safety rules of docs/design.md (real rig):

* identify: ``?`` sent up to 4 times 500 ms apart; the reply must be a supported firmware;
* stream periods sent once identified, and re-sent after 500 ms without any frame;
* start: ``g<id>`` re-sent every ~100 ms to motors not yet ``starting``; success when all
  report ``spinning``; failure on ``emergency`` or a timeout. **No ``g`` is ever sent unless
  :meth:`EscSession.arm` was called** — and every stop disarms;
* running: ``w`` every poll; set-points clamped to the speed limits; commanded speeds ramp up over
  ~3 s; a set-point older than ``command_timeout_s`` ramps the speeds down, then stops;
* any emergency flag, a motor that stops spinning, motor data that stops coming, a serial loss
  reported by the driver or :meth:`EscSession.stop` sends ``x`` first; every stop keeps its
  reason; while stopped, ``x`` is repeated as long as a motor still reports spinning;
* exit (:meth:`EscSession.close`): lowest speed, ``x``, all stream periods 0.

Phases::

    CLOSED --connect--> IDENTIFYING --id ok--> IDLE --start (armed)--> STARTING --all spinning-->
    RUNNING --stale set-point--> RAMPING_DOWN --> IDLE;   any stop --> IDLE;   id fails --> FAILED
"""

from __future__ import annotations

import enum
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

from hardware.rospo import tk3

log = logging.getLogger(__name__)


class EscError(Exception):
    """Misuse of the session (start without arm, start before identify)."""


class NotArmedError(EscError):
    """``start`` called without ``arm``: the motors must not spin."""


class EscConfigError(ValueError):
    """An ESC configuration value is invalid (one-line message naming it)."""


@dataclass(frozen=True)
class EscConfig:
    """Host policy of the ESC link. Times in s, stream periods in µs, speeds in Hz (rev/s).

    ``motors[i]`` is the ESC motor id (1-based) driving agent ``i+1``.
    ``imu_period_us`` defaults to 0: the planar rig does not use the Flight-Ctrl IMU, and at
    115200 baud a 1 kHz IMU stream does not fit beside the 1 kHz commands.
    """

    motors: tuple[int, ...] = (1, 2, 3, 4)
    speed_limits_hz: tuple[float, float] = (16.0, 90.0)
    allow_reverse: bool = False
    command_timeout_s: float = 0.5
    imu_period_us: int = 0
    motor_period_us: int = 10_000
    battery_period_us: int = 1_000_000
    identify_attempts: int = 4
    identify_interval_s: float = 0.5
    start_resend_s: float = 0.1
    start_timeout_s: float = 5.0
    ramp_up_s: float = 3.0
    ramp_down_s: float = 1.0
    silence_timeout_s: float = 0.5
    telemetry_timeout_s: float = 1.0
    stop_resend_s: float = 0.1

    def __post_init__(self) -> None:
        motors = tuple(self.motors)
        object.__setattr__(self, "motors", motors)
        if not motors or len(set(motors)) != len(motors) or any(
                not isinstance(m, int) or not 1 <= m <= tk3.MAX_MOTORS for m in motors):
            raise EscConfigError(f"esc.motors must be distinct ids in 1..{tk3.MAX_MOTORS}, "
                                 f"got {list(self.motors)}")
        lo, hi = self.speed_limits_hz
        if not (math.isfinite(lo) and math.isfinite(hi)
                and tk3.LOWEST_SPEED_THRESHOLD_HZ <= lo < hi <= 500.0):
            raise EscConfigError(f"platform.speed_limits_hz must be [low, high] with "
                                 f"{tk3.LOWEST_SPEED_THRESHOLD_HZ:.2f} <= low < high <= 500, "
                                 f"got {list(self.speed_limits_hz)}")
        for name in ("command_timeout_s", "identify_interval_s", "start_resend_s",
                     "start_timeout_s", "ramp_up_s", "ramp_down_s", "silence_timeout_s",
                     "telemetry_timeout_s", "stop_resend_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise EscConfigError(f"{name} must be a positive number of seconds, got {value!r}")
        for name in ("imu_period_us", "motor_period_us", "battery_period_us"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 0 <= value <= 0xFFFFFFFF):
                raise EscConfigError(f"{name} must be an integer number of µs >= 0, got {value!r}")
        if not (isinstance(self.identify_attempts, int) and self.identify_attempts >= 1):
            raise EscConfigError(f"identify_attempts must be >= 1, got {self.identify_attempts!r}")

    @property
    def lowest_speed_hz(self) -> float:
        return float(self.speed_limits_hz[0])


class Phase(enum.Enum):
    CLOSED = "closed"
    IDENTIFYING = "identifying"
    IDLE = "idle"
    STARTING = "starting"
    RUNNING = "running"
    RAMPING_DOWN = "ramping_down"
    FAILED = "failed"


_ACTIVE = frozenset((Phase.STARTING, Phase.RUNNING, Phase.RAMPING_DOWN))


@dataclass(frozen=True, slots=True)
class Identified:
    firmware: tk3.FirmwareId


@dataclass(frozen=True, slots=True)
class IdentifyFailed:
    reason: str


@dataclass(frozen=True, slots=True)
class Started:
    """All motors report spinning."""


@dataclass(frozen=True, slots=True)
class StartFailed:
    reason: str


@dataclass(frozen=True, slots=True)
class Stopped:
    reason: str


@dataclass(frozen=True, slots=True)
class MotorUpdate:
    data: tk3.MotorData


@dataclass(frozen=True, slots=True)
class BatteryUpdate:
    voltage_v: float


@dataclass(frozen=True, slots=True)
class ImuUpdate:
    imu: tk3.Imu


Event = (Identified | IdentifyFailed | Started | StartFailed | Stopped | MotorUpdate
         | BatteryUpdate | ImuUpdate)


@dataclass(frozen=True, slots=True)
class StopRecord:
    t: float
    reason: str


@dataclass
class _MotorTrack:
    data: tk3.MotorData | None = None
    t: float = -math.inf
    next_start_t: float = -math.inf


@dataclass
class _Ramp:
    t0: float
    from_hz: list[float] = field(default_factory=list)


class EscSession:
    """Host side of one Flight-Ctrl session. See the module docstring for the policies."""

    def __init__(self, config: EscConfig | None = None) -> None:
        self.config = config or EscConfig()
        self.decoder = tk3.MessageDecoder()
        self.phase = Phase.CLOSED
        self.firmware: tk3.FirmwareId | None = None
        self.error: str | None = None
        self.battery_v: float | None = None
        self.imu: tk3.Imu | None = None
        self.stops: list[StopRecord] = []
        self.sent: Counter[str] = Counter()  # frames written, by command letter
        self.period_resends = 0
        self.refused_starts = 0
        self.clamped_setpoints = 0
        self._setpoint_rejections = tk3.RejectionLog(log, "ESC set-point")
        self._armed = False
        self._motors = {m: _MotorTrack() for m in self.config.motors}
        n = len(self.config.motors)
        self._target_hz = [self.config.lowest_speed_hz] * n
        self._commanded_hz = [self.config.lowest_speed_hz] * n
        self._events: list[Event] = []
        self._urgent = bytearray()
        self._attempts = 0
        self._next_identify_t = math.inf
        self._phase_t = 0.0
        self._last_frame_t = -math.inf
        self._last_periods_t = -math.inf
        self._periods_due = False
        self._last_x_t = -math.inf
        self._last_setpoint_t = -math.inf
        self._ramp: _Ramp | None = None
        self._w_len = max(self.config.motors)

    # ---------------------------------------------------------------- state for callers

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def motors(self) -> dict[int, tk3.MotorData | None]:
        """Latest motor data per ESC motor id (``None`` before the first report)."""
        return {m: track.data for m, track in self._motors.items()}

    @property
    def commanded_hz(self) -> list[float]:
        """Speeds (signed, Hz) last put in a ``w`` frame, in agent order."""
        return list(self._commanded_hz)

    @property
    def stop_reasons(self) -> list[str]:
        return [s.reason for s in self.stops]

    def frame_age(self, now: float) -> float:
        """Seconds since the last frame from the Flight-Ctrl at ``now`` (inf before any)."""
        return now - self._last_frame_t

    @property
    def rejected_setpoints(self) -> Counter[str]:
        return self._setpoint_rejections.counts

    def take_events(self) -> list[Event]:
        """Events produced since the last call (also returned by :meth:`receive`)."""
        events, self._events = self._events, []
        return events

    def take_urgent(self) -> bytes:
        """The ``x`` of a stop not yet written, for a driver that writes it before the next poll."""
        out = bytes(self._urgent)
        self._urgent.clear()
        return out

    # ---------------------------------------------------------------- commands from the host

    def connect(self, now: float) -> None:
        """Begin the identify handshake (first ``?`` goes out at the next poll)."""
        self.phase = Phase.IDENTIFYING
        self.error = None
        self.firmware = None
        self._attempts = 0
        self._next_identify_t = now
        self._phase_t = now
        self.decoder.frames.reset()

    def arm(self) -> None:
        """Allow the next :meth:`start`. Every stop disarms again."""
        if not self._armed:
            log.warning("ESC armed: motors may be started")
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    def start(self, now: float) -> None:
        """Spin up every configured motor. Raises :class:`NotArmedError` unless armed."""
        if not self._armed:
            raise NotArmedError("motors are not armed: start refused (arm first, `--arm`)")
        if self.phase is not Phase.IDLE:
            raise EscError(f"cannot start the motors while the ESC link is {self.phase.value}")
        log.info("starting motors %s", list(self.config.motors))
        self.phase = Phase.STARTING
        self._phase_t = now
        lowest = self.config.lowest_speed_hz
        self._target_hz = [lowest] * len(self._target_hz)
        self._commanded_hz = [lowest] * len(self._commanded_hz)
        self._ramp = None
        for track in self._motors.values():
            track.next_start_t = now

    def set_speeds(self, speeds_hz: Sequence[float], now: float) -> None:
        """New velocity set-points (Hz, agent order), clamped to the speed limits.

        Rejected (counted): wrong count, a non-finite value, or the session ramping down/stopped
        (a stale command stop is final: start again to resume).
        """
        n = len(self._target_hz)
        try:
            values = [float(w) for w in speeds_hz]
        except (TypeError, ValueError):
            self._setpoint_rejections.add("not_numbers")
            return
        if len(values) != n:
            self._setpoint_rejections.add("wrong_count", f"{len(values)} values for {n} motors")
            return
        if not all(math.isfinite(w) for w in values):
            self._setpoint_rejections.add("not_finite", repr(values))
            return
        if self.phase not in (Phase.STARTING, Phase.RUNNING):
            self._setpoint_rejections.add("not_running", self.phase.value)
            return
        clamped = [self._clamp(w) for w in values]
        if clamped != values:
            self.clamped_setpoints += 1
        self._target_hz = clamped
        self._last_setpoint_t = now

    def stop(self, reason: str, now: float) -> None:
        """Stop the motors now: ``x`` is the first frame of the next poll. Disarms."""
        self.stops.append(StopRecord(now, reason))
        self._armed = False
        self._urgent += tk3.encode_frame(tk3.stop_command())
        self.sent["x"] += 1
        self._last_x_t = now
        was = self.phase
        if was in _ACTIVE:
            log.warning("stopping motors: %s", reason)
            if was is Phase.STARTING:
                self._events.append(StartFailed(reason))
            self._events.append(Stopped(reason))
            self.phase = Phase.IDLE
            self._phase_t = now
        else:
            log.info("stop (%s) while %s", reason, was.value)
        self._ramp = None
        lowest = self.config.lowest_speed_hz
        self._commanded_hz = [lowest] * len(self._commanded_hz)

    def serial_lost(self, reason: str, now: float) -> None:
        """The driver lost the port: stop (``x`` best effort) and close the session."""
        self.stop(f"serial lost: {reason}", now)
        self.phase = Phase.CLOSED
        self.error = f"serial lost: {reason}"

    def close(self, now: float, reason: str = "closed") -> bytes:
        """Exit sequence, returned for the driver to write: lowest speed, ``x``, periods 0."""
        out = bytearray(self._urgent)
        self._urgent.clear()
        if self.phase in _ACTIVE:
            self.stops.append(StopRecord(now, reason))
            self._events.append(Stopped(reason))
            out += self._frame(tk3.velocity_command([0.0] * self._w_len))
        self._armed = False
        out += self._frame(tk3.stop_command())
        for stream in tk3.Stream:
            out += self._frame(tk3.period_command(stream, 0))
        self.phase = Phase.CLOSED
        return bytes(out)

    # ---------------------------------------------------------------- bytes in

    def receive(self, data: bytes, now: float) -> list[Event]:
        """Consume bytes from the Flight-Ctrl; returns all pending events."""
        for msg in self.decoder.feed(data):
            self._last_frame_t = now
            if isinstance(msg, tk3.MotorData):
                self._on_motor(msg, now)
            elif isinstance(msg, tk3.Battery):
                self.battery_v = msg.voltage_v
                self._events.append(BatteryUpdate(msg.voltage_v))
            elif isinstance(msg, tk3.Imu):
                self.imu = msg
                self._events.append(ImuUpdate(msg))
            elif isinstance(msg, tk3.Identity):
                self._on_identity(msg.firmware, now)
            elif isinstance(msg, tk3.Text):
                level = {"N": logging.INFO, "A": logging.WARNING}.get(msg.level, logging.ERROR)
                log.log(level, "Flight-Ctrl: %s", msg.text)
            else:
                log.debug("Flight-Ctrl: %s", msg)
        return self.take_events()

    def _on_identity(self, firmware: tk3.FirmwareId, now: float) -> None:
        if self.phase is not Phase.IDENTIFYING:
            log.debug("ignoring identity %r while %s", firmware.text, self.phase.value)
            return
        self.firmware = firmware  # kept even when refused: a reply proves the line works
        if not firmware.supported:
            self._fail(firmware.describe())
            return
        log.info("Flight-Ctrl identified: %s", firmware.text)
        self.phase = Phase.IDLE
        self._phase_t = now
        self._periods_due = True
        self._events.append(Identified(firmware))

    def _on_motor(self, data: tk3.MotorData, now: float) -> None:
        track = self._motors.get(data.motor)
        if track is None:
            log.debug("motor data for unconfigured motor %d", data.motor)
            return
        previous = track.data
        track.data, track.t = data, now
        self._events.append(MotorUpdate(data))
        if self.phase not in _ACTIVE:
            return
        if data.emergency:
            self.stop(f"emergency on motor {data.motor}", now)
        elif (self.phase is not Phase.STARTING and not data.spinning
              and previous is not None and previous.spinning):
            self.stop(f"motor {data.motor} stopped spinning", now)

    # ---------------------------------------------------------------- bytes out

    def poll(self, now: float) -> bytes:
        """Advance timers and return the bytes to write now (possibly empty)."""
        out = bytearray(self._urgent)
        self._urgent.clear()
        if self.phase is Phase.IDENTIFYING:
            self._poll_identify(now, out)
        elif self.phase is Phase.IDLE or self.phase in _ACTIVE:
            self._poll_periods(now, out)
            if self.phase in _ACTIVE:
                self._check_telemetry(now)
            # each step may stop the motors, so the phase is read again after it
            if self.phase is Phase.STARTING:
                self._poll_start(now, out)
            elif self.phase in (Phase.RUNNING, Phase.RAMPING_DOWN):
                self._poll_run(now, out)
            if self.phase is Phase.IDLE:
                out += self._urgent
                self._urgent.clear()
                self._poll_idle(now, out)
        return bytes(out)

    def _frame(self, payload: bytes) -> bytes:
        self.sent[chr(payload[0])] += 1
        return tk3.encode_frame(payload)

    def _fail(self, reason: str) -> None:
        log.error("ESC link failed: %s", reason)
        self.phase = Phase.FAILED
        self.error = reason
        self._events.append(IdentifyFailed(reason))

    def _poll_identify(self, now: float, out: bytearray) -> None:
        cfg = self.config
        if now < self._next_identify_t:
            return
        if self._attempts >= cfg.identify_attempts:
            self._fail(f"no reply to identify ('?') after {cfg.identify_attempts} attempts "
                       f"{cfg.identify_interval_s:g} s apart")
            return
        self._attempts += 1
        out += self._frame(tk3.identify_command())
        self._next_identify_t = now + cfg.identify_interval_s

    def _periods(self) -> list[tuple[tk3.Stream, int]]:
        cfg = self.config
        return [(tk3.Stream.IMU, cfg.imu_period_us), (tk3.Stream.MOTOR, cfg.motor_period_us),
                (tk3.Stream.BATTERY, cfg.battery_period_us)]

    def _poll_periods(self, now: float, out: bytearray) -> None:
        periods = self._periods()
        enabled = [p for _, p in periods if p > 0]
        if not self._periods_due and enabled:
            # silence is judged against the fastest stream we asked for
            limit = max(self.config.silence_timeout_s, 2e-6 * min(enabled))
            if now - max(self._last_frame_t, self._last_periods_t) >= limit:
                self.period_resends += 1
                log.info("no frame from the Flight-Ctrl for %.2f s: re-sending stream periods",
                         now - self._last_frame_t)
                self._periods_due = True
        if self._periods_due:
            for stream, period in periods:
                out += self._frame(tk3.period_command(stream, period))
            self._periods_due = False
            self._last_periods_t = now

    def _check_telemetry(self, now: float) -> None:
        limit = self.config.telemetry_timeout_s
        for motor, track in self._motors.items():
            if now - max(track.t, self._phase_t) > limit:
                self.stop(f"no motor data from motor {motor} for {limit:g} s", now)
                return

    def _poll_start(self, now: float, out: bytearray) -> None:
        cfg = self.config
        tracks = self._motors
        if all(t.data is not None and t.data.spinning for t in tracks.values()):
            log.info("all motors spinning")
            self.phase = Phase.RUNNING
            self._phase_t = now
            # a fresh session gets one command timeout of grace for its first set-point
            self._last_setpoint_t = max(self._last_setpoint_t, now)
            self._events.append(Started())
            self._poll_run(now, out)
            return
        if now - self._phase_t > cfg.start_timeout_s:
            waiting = [m for m, t in tracks.items() if not (t.data and t.data.spinning)]
            self.stop(f"start timeout: motors {waiting} not spinning after "
                      f"{cfg.start_timeout_s:g} s", now)
            return
        for motor, track in tracks.items():
            d = track.data
            if d is not None and (d.starting or d.spinning):
                continue
            if now >= track.next_start_t:
                self._send_start(motor, out)
                track.next_start_t = now + cfg.start_resend_s
        self._send_velocity(out)

    def _send_start(self, motor: int, out: bytearray) -> None:
        # the only place a 'g' is ever produced
        if not self._armed or self.phase is not Phase.STARTING:
            self.refused_starts += 1
            log.error("refusing to send start to motor %d: not armed", motor)
            return
        out += self._frame(tk3.start_command(motor))

    def _poll_run(self, now: float, out: bytearray) -> None:
        cfg = self.config
        if self.phase is Phase.RUNNING and now - self._last_setpoint_t > cfg.command_timeout_s:
            log.warning("set-point %.2f s old: ramping down", now - self._last_setpoint_t)
            self.phase = Phase.RAMPING_DOWN
            self._ramp = _Ramp(now, [abs(w) for w in self._commanded_hz])
        lo, hi = cfg.speed_limits_hz
        if self.phase is Phase.RAMPING_DOWN and self._ramp is not None:
            f = min(1.0, (now - self._ramp.t0) / cfg.ramp_down_s)
            self._commanded_hz = [
                math.copysign(c - (c - lo) * f, old)
                for c, old in zip(self._ramp.from_hz, self._commanded_hz, strict=True)]
            if f >= 1.0:
                self._send_velocity(out)
                age = now - self._last_setpoint_t
                self.stop(f"command timeout: last set-point {age:.2f} s old", now)
                return
        else:
            ceiling = lo + (hi - lo) * min(1.0, (now - self._phase_t) / cfg.ramp_up_s)
            self._commanded_hz = [math.copysign(min(abs(w), ceiling), w)
                                  for w in self._target_hz]
        self._send_velocity(out)

    def _send_velocity(self, out: bytearray) -> None:
        by_motor = [0.0] * self._w_len  # unused ids at the lowest speed
        for motor, w in zip(self.config.motors, self._commanded_hz, strict=True):
            by_motor[motor - 1] = w
        out += self._frame(tk3.velocity_command(by_motor))

    def _poll_idle(self, now: float, out: bytearray) -> None:
        spinning = [m for m, t in self._motors.items()
                    if t.data is not None and (t.data.spinning or t.data.starting)
                    and t.t >= self._last_x_t]
        if spinning and now - self._last_x_t >= self.config.stop_resend_s:
            log.warning("motors %s still report spinning while stopped: sending x", spinning)
            out += self._frame(tk3.stop_command())
            self._last_x_t = now

    def _clamp(self, w: float) -> float:
        lo, hi = self.config.speed_limits_hz
        if w < 0 and not self.config.allow_reverse:
            return float(lo)
        return math.copysign(min(max(abs(w), lo), hi), w)
