"""The real rig's configuration file (``--rig-config FILE``, docs/design.md "The real rig"), validated.

One TOML file describes the ROSPO platform and how to reach its devices; ``deploy/rig/rospo.toml``
is the lab's, ``deploy/rig/emulated.toml`` drives the emulated devices. :func:`load_rig_config`
turns it into a frozen :class:`RigConfig` tree, or raises :class:`RigConfigError` with **one line**
naming the file, the section and the key: unknown sections and keys, wrong types, out-of-range
values, missing required sections or keys are all refused (a typo in a safety key must not
silently fall back to a default).

Sections, keys and defaults (angles in the file are in degrees, stored in radians; the list
order of per-turret keys is the agent order, agent 1 first)::

    [esc]                          MikroKopter Flight-Ctrl, tk3 (docs/tk3.md)      required
    port          str              serial device; "emulated" = the emulated rig's pty  required
    baud          int | "auto"     57600, 115200, 500000 or 2000000; "auto" probes     500000
    motors        [int]            ESC motor id (1-8) driving agent 1, 2, ...; their   [1, 2, 3, 4]
                                   count is the number of agents
    motor_data_hz float            motor-data stream rate ("M" frames), 10-500 Hz      100
    realtime_priority int          SCHED_FIFO priority (1-99) of the hardware process  0
                                   for the 1 kHz command tick (hardware/realtime.py);
                                   0 = normal scheduling

    [servo]                        the Arduino (deploy/arduino/rospo_servo)          required
    port          str              serial device; "emulated" as above                 required
    baud          int              9600-2000000                                        115200
    channels      [int]            servo channel (1-4) of agent 1, 2, ...              [1 .. n]
    zero_offsets_deg [float]       calibration: body-frame direction (deg, CCW from    [0, ...]
                                   the platform's x axis) of turret i's thrust when
                                   its servo is at neutral (0 = 1500 µs)
    limits_deg    [[min, max]]     calibration: servo travel from neutral (deg),       servo_range
                                   inside [platform] servo_range_deg

    [mocap]                        OptiTrack Motive, NatNet (docs/natnet.md)       required
    server        str              Motive's address                                    required
    mode          str              "unicast" or "multicast"                            "unicast"
    command_port  int              Motive's command port; 0 = the emulated Motive's    1510
    data_port     int              local data port (0 = any free port; multicast: the  1511
                                   group's port, not 0)
    interface     str              local address facing Motive                         "0.0.0.0"
    multicast_group str            NatNet multicast group                              "239.255.42.99"
    up_axis       str              "z" or "y" (Motive's default is Y-up)               required
    natnet_version str             force a NatNet version "M.m" instead of SERVERINFO  (none)
    time_base     str              "mid_exposure" or "timestamp"                       "mid_exposure"
    platform      int | str        the platform's rigid body: streaming id or name     required
    turrets       [int | str]      turret rigid body of agent 1, 2, ...; [] = contact  []
                                   velocities from the platform body and the offsets

    [platform]                     the ROSPO platform (thesis chapter 3)             required
    thrust_coefficient float       k_w, |f| = k_w w² (N/Hz²)                          6.5e-4
    speed_limits_hz [lo, hi]       rotor speed bounds (Hz, rev/s)                      [16, 90]
    turret_offsets_m [[x, y]]      contact point of agent i, body frame, from the      required
                                   platform rigid body's origin (m)
    servo_range_deg [min, max]     what the servos can do, from neutral (deg)          [-90, 90]
    mass_kg, inertia_kg_m2 float   for the truth message (parts list)                  5.35, 0.6156
    com_offset_m  [x, y]           CoM, body frame, from the rigid body's origin (m)   [0, 0]

    [safety]                                                                          optional
    command_timeout_s float        a command older than this ramps down and stops      0.5
    mocap_timeout_s float          platform untracked this long stops the motors       0.2
    max_speed_hz  float            commanded rotor speed ceiling (<= speed_limits hi)  speed hi
    ramp_up_s     float            speed ceiling ramp once all motors spin             3.0
    ramp_down_s   float            ramp to the lowest speed before a timeout stop      1.0
    telemetry_timeout_s float      no motor data this long stops the motors            1.0
    servo_timeout_s float          no servo feedback this long (motors running) stops  0.5

    [emulate]                      emulated devices (hardware/rospo/emulated_rig.py)  optional
    enabled       bool             start the emulated rig with the backend             false
    seed          int              noise seed                                          0
    position_noise_m float         mocap position noise, per axis (m)                  5e-6
    orientation_noise_deg float    mocap orientation noise (deg)                       0.005
    mocap_rate_hz float            frame rate of the fake Motive                       120
    natnet_version str             version the fake Motive speaks                      "3.1"

The noise defaults reproduce the stationary body of the real capture (median finite-difference
speed ~1 mm/s at 120 Hz, ``hardware/pose_velocity.py``): σ ≈ 0.82 mm/s / (√2 · 120 Hz) ≈ 5 µm.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hardware.rospo import esc_protocol as ep
from hardware.rospo import servo_protocol as sp
from hardware.rospo import tk3
from hardware.rospo.mocap import MocapConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

EMULATED_PORT = "emulated"
"""``port`` value replaced by the emulated device's pty path when the emulated rig starts."""

ESC_BAUDS = (57_600, 115_200, 500_000, 2_000_000)

Vec2 = tuple[float, float]
BodyRef = int | str


class RigConfigError(ValueError):
    """The rig configuration is invalid; the message is one line naming file, section and key."""


@dataclass(frozen=True)
class EscSettings:
    port: str
    baud: int | Literal["auto"] = 500_000
    motors: tuple[int, ...] = (1, 2, 3, 4)
    motor_data_hz: float = 100.0
    realtime_priority: int = 0


@dataclass(frozen=True)
class ServoSettings:
    """``zero_offsets_rad[i]``: body-frame thrust direction of agent i's turret at servo neutral;
    ``limits_rad[i]``: its servo travel from neutral (rad)."""

    port: str
    baud: int = 115_200
    channels: tuple[int, ...] = (1, 2, 3, 4)
    zero_offsets_rad: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    limits_rad: tuple[tuple[float, float], ...] = ((-math.pi / 2, math.pi / 2),) * 4


@dataclass(frozen=True)
class MocapSettings:
    server: str
    up_axis: Literal["y", "z"]
    platform: BodyRef
    turrets: tuple[BodyRef, ...] = ()
    mode: Literal["unicast", "multicast"] = "unicast"
    command_port: int = 1510
    data_port: int = 1511
    interface: str = "0.0.0.0"
    multicast_group: str = "239.255.42.99"
    natnet_version: tuple[int, ...] | None = None
    time_base: Literal["mid_exposure", "timestamp"] = "mid_exposure"


@dataclass(frozen=True)
class PlatformSettings:
    turret_offsets_m: tuple[Vec2, ...]
    thrust_coefficient: float = 6.5e-4
    speed_limits_hz: tuple[float, float] = (16.0, 90.0)
    servo_range_rad: tuple[float, float] = (-math.pi / 2, math.pi / 2)
    mass_kg: float = 5.35
    inertia_kg_m2: float = 0.6156
    com_offset_m: Vec2 = (0.0, 0.0)


@dataclass(frozen=True)
class SafetySettings:
    command_timeout_s: float = 0.5
    mocap_timeout_s: float = 0.2
    max_speed_hz: float = 90.0
    ramp_up_s: float = 3.0
    ramp_down_s: float = 1.0
    telemetry_timeout_s: float = 1.0
    servo_timeout_s: float = 0.5


@dataclass(frozen=True)
class EmulateSettings:
    enabled: bool = False
    seed: int = 0
    position_noise_m: float = 5e-6
    orientation_noise_rad: float = math.radians(0.005)
    mocap_rate_hz: float = 120.0
    natnet_version: tuple[int, ...] = (3, 1, 0, 0)


@dataclass(frozen=True)
class RigConfig:
    """The whole rig file; ``source`` is the file it came from (for messages)."""

    esc: EscSettings
    servo: ServoSettings
    mocap: MocapSettings
    platform: PlatformSettings
    safety: SafetySettings = SafetySettings()
    emulate: EmulateSettings = EmulateSettings()
    source: str = "<rig config>"

    @property
    def n_agents(self) -> int:
        return len(self.esc.motors)

    def esc_config(self) -> ep.EscConfig:
        """The ESC session policy: motors, speed bounds (ceiling = safety max speed), timeouts."""
        s = self.safety
        try:
            return ep.EscConfig(
                motors=self.esc.motors,
                speed_limits_hz=(self.platform.speed_limits_hz[0], s.max_speed_hz),
                command_timeout_s=s.command_timeout_s,
                motor_period_us=round(1e6 / self.esc.motor_data_hz),
                ramp_up_s=s.ramp_up_s,
                ramp_down_s=s.ramp_down_s,
                telemetry_timeout_s=s.telemetry_timeout_s,
            )
        except ep.EscConfigError as exc:
            raise RigConfigError(f"{self.source}: {exc}") from None

    def servo_config(self) -> sp.ServoConfig:
        """The servo session policy: per-channel limits (unused channels at the servo range)."""
        limits = [self.platform.servo_range_rad] * sp.SERVOS
        for channel, lim in zip(self.servo.channels, self.servo.limits_rad, strict=True):
            limits[channel - 1] = lim
        try:
            return sp.ServoConfig(limits_rad=tuple(limits),
                                  silence_timeout_s=self.safety.servo_timeout_s)
        except sp.ServoConfigError as exc:
            raise RigConfigError(f"{self.source}: {exc}") from None

    def mocap_config(self) -> MocapConfig:
        m = self.mocap
        return MocapConfig(
            server=m.server,
            mode=m.mode,
            command_port=m.command_port,
            data_port=m.data_port,
            multicast_group=m.multicast_group,
            interface=m.interface,
            time_base=m.time_base,
            natnet_version=m.natnet_version,
            app_name="rospo-agents",
        )

    def needs_emulated_devices(self) -> bool:
        """True while ports still say "emulated" (not yet resolved by the emulated rig)."""
        return (EMULATED_PORT in (self.esc.port, self.servo.port)
                or self.mocap.command_port == 0)

    def with_endpoints(self, esc_port: str, servo_port: str, mocap_server: str,
                       mocap_command_port: int) -> RigConfig:
        """The same configuration with the device endpoints replaced (emulated rig start)."""
        return dataclasses.replace(
            self,
            esc=dataclasses.replace(self.esc, port=esc_port),
            servo=dataclasses.replace(self.servo, port=servo_port),
            mocap=dataclasses.replace(self.mocap, server=mocap_server,
                                      command_port=mocap_command_port),
        )


# ------------------------------------------------------------------------------ reading


def load_rig_config(path: str | Path) -> RigConfig:
    """Read and validate a rig TOML file. Raises :class:`RigConfigError` (one line)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RigConfigError(f"{p}: cannot read the rig configuration: "
                             f"{getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_rig_config(data, str(p))


_SECTIONS = ("esc", "servo", "mocap", "platform", "safety", "emulate")
_REQUIRED_SECTIONS = ("esc", "servo", "mocap", "platform")


def parse_rig_config(data: Mapping[str, Any], source: str = "<rig config>") -> RigConfig:
    """Validate a decoded TOML document (see the module docstring for the keys)."""
    for name in data:
        if name not in _SECTIONS:
            raise RigConfigError(f"{source}: [{name}]: unknown section "
                                 f"(known: {', '.join(_SECTIONS)})")
    for name in _REQUIRED_SECTIONS:
        if name not in data:
            raise RigConfigError(f"{source}: [{name}]: missing section")
    sections = {}
    for name in _SECTIONS:
        value = data.get(name, {})
        if not isinstance(value, Mapping):
            raise RigConfigError(f"{source}: {name}: must be a [{name}] table, "
                                 f"not {type(value).__name__}")
        sections[name] = _Section(source, name, value)

    emulate = _emulate(sections["emulate"])
    esc = _esc(sections["esc"])
    n = len(esc.motors)
    platform = _platform(sections["platform"], n)
    safety = _safety(sections["safety"], platform)
    servo = _servo(sections["servo"], n, platform)
    mocap = _mocap(sections["mocap"], n)
    for name in _SECTIONS:
        sections[name].finish()

    if not emulate.enabled:
        for section, port in (("esc", esc.port), ("servo", servo.port)):
            if port == EMULATED_PORT:
                raise RigConfigError(f"{source}: [{section}] port: {EMULATED_PORT!r} needs "
                                     f"[emulate] enabled = true")
        if mocap.command_port == 0:
            raise RigConfigError(f"{source}: [mocap] command_port: 0 (the emulated Motive's "
                                 f"port) needs [emulate] enabled = true")
    return RigConfig(esc, servo, mocap, platform, safety, emulate, source)


class _Section:
    """One table being read: typed getters that name the key in every error, and a final
    check that no key was left unread (unknown keys)."""

    def __init__(self, source: str, name: str, table: Mapping[str, Any]) -> None:
        self.source = source
        self.name = name
        self.table = table
        self.known: list[str] = []

    def error(self, key: str, problem: str) -> RigConfigError:
        return RigConfigError(f"{self.source}: [{self.name}] {key}: {problem}")

    def finish(self) -> None:
        for key in self.table:
            if key not in self.known:
                raise self.error(key, f"unknown key (known: {', '.join(self.known)})")

    def get(self, key: str, default: Any = ...) -> Any:
        self.known.append(key)
        if key in self.table:
            return self.table[key]
        if default is ...:
            raise self.error(key, "missing (required)")
        return default

    # -- typed getters (the default is returned as is, unchecked)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] = ()) -> str:
        value = self.get(key, default)
        if value is default:
            return value
        if not isinstance(value, str) or not value:
            raise self.error(key, f"must be a non-empty string, got {value!r}")
        if choices and value not in choices:
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, "
                                  f"got {value!r}")
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def integer(self, key: str, default: Any = ..., lo: int | None = None,
                hi: int | None = None) -> int:
        value = self.get(key, default)
        if value is default:
            return value
        return self._int(key, value, lo, hi)

    def _int(self, key: str, value: Any, lo: int | None, hi: int | None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"must be in {_range(lo, hi)}, got {value}")
        return value

    def number(self, key: str, default: Any = ..., lo: float | None = None,
               hi: float | None = None, positive: bool = False) -> float:
        value = self.get(key, default)
        if value is default:
            return value
        return self._number(key, value, lo, hi, positive)

    def _number(self, key: str, value: Any, lo: float | None = None, hi: float | None = None,
                positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"must be finite, got {value}")
        if positive and not value > 0:
            raise self.error(key, f"must be > 0, got {value:g}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(key, f"must be in {_range(lo, hi)}, got {value:g}")
        return value

    def number_list(self, key: str, default: Any = ..., length: int | None = None,
                    lo: float | None = None, hi: float | None = None) -> tuple[float, ...]:
        value = self.get(key, default)
        if value is default:
            return value
        items = self._list(key, value, length)
        return tuple(self._number(key, v, lo, hi) for v in items)

    def pair(self, key: str, default: Any, what: str) -> tuple[float, float]:
        value = self.get(key, default)
        if value is default:
            return value
        if not isinstance(value, list) or len(value) != 2:
            raise self.error(key, f"must be {what}, got {value!r}")
        return self._number(key, value[0]), self._number(key, value[1])

    def pair_list(self, key: str, default: Any = ..., length: int | None = None
                  ) -> tuple[tuple[float, float], ...]:
        value = self.get(key, default)
        if value is default:
            return value
        out = []
        for item in self._list(key, value, length):
            if not isinstance(item, list) or len(item) != 2:
                raise self.error(key, f"must be a list of [a, b] pairs, got {value!r}")
            out.append((self._number(key, item[0]), self._number(key, item[1])))
        return tuple(out)

    def _list(self, key: str, value: Any, length: int | None) -> list[Any]:
        if not isinstance(value, list):
            raise self.error(key, f"must be a list, got {value!r}")
        if length is not None and len(value) != length:
            raise self.error(key, f"must have {length} entries (one per agent), "
                                  f"got {len(value)}")
        return value


def _range(lo: float | None, hi: float | None) -> str:
    if lo is None:
        return f"(-inf, {hi:g}]"
    if hi is None:
        return f"[{lo:g}, inf)"
    return f"[{lo:g}, {hi:g}]"


def _version(sec: _Section, key: str, default: Any) -> tuple[int, ...] | None:
    value = sec.get(key, default)
    if value is default:
        return value
    parts = value.split(".") if isinstance(value, str) else []
    if not 1 <= len(parts) <= 4 or not all(p.isdigit() and int(p) < 256 for p in parts):
        raise sec.error(key, f'must be a NatNet version like "3.1", got {value!r}')
    numbers = tuple(int(p) for p in parts) + (0,) * (4 - len(parts))
    if not (2, 0) <= numbers[:2] <= (4, 1):
        raise sec.error(key, f"NatNet {value} is not supported (2.0 to 4.1)")
    return numbers


def _esc(sec: _Section) -> EscSettings:
    port = sec.string("port")
    baud = sec.get("baud", 500_000)
    if baud != "auto" and (isinstance(baud, bool) or baud not in ESC_BAUDS):
        raise sec.error("baud", f'must be one of {", ".join(map(str, ESC_BAUDS))} or "auto", '
                                f"got {baud!r}")
    motors_raw = sec.get("motors", [1, 2, 3, 4])
    motors = tuple(sec._int("motors", m, 1, tk3.MAX_MOTORS)
                   for m in sec._list("motors", motors_raw, None))
    if not motors:
        raise sec.error("motors", "needs at least one motor (one per agent)")
    if len(set(motors)) != len(motors):
        raise sec.error("motors", f"ids must be distinct, got {list(motors)}")
    if len(motors) > sp.SERVOS:
        raise sec.error("motors", f"at most {sp.SERVOS} agents (one servo channel each), "
                                  f"got {len(motors)}")
    rate = sec.number("motor_data_hz", 100.0, lo=10.0, hi=500.0)
    priority = sec.integer("realtime_priority", 0, lo=0, hi=99)
    return EscSettings(port, baud, motors, rate, priority)


def _platform(sec: _Section, n: int) -> PlatformSettings:
    k_w = sec.number("thrust_coefficient", 6.5e-4, positive=True, hi=1.0)
    lo, hi = sec.pair("speed_limits_hz", (16.0, 90.0), "[low, high] in Hz")
    if not tk3.LOWEST_SPEED_THRESHOLD_HZ <= lo < hi <= 500.0:
        raise sec.error("speed_limits_hz", f"need {tk3.LOWEST_SPEED_THRESHOLD_HZ:.2f} <= low < "
                                           f"high <= 500 Hz, got [{lo:g}, {hi:g}]")
    offsets = sec.pair_list("turret_offsets_m", length=n)
    for x, y in offsets:
        if math.hypot(x, y) > 5.0:
            raise sec.error("turret_offsets_m", f"[{x:g}, {y:g}] is more than 5 m from the "
                                                f"platform origin")
    srange = sec.pair("servo_range_deg", (-90.0, 90.0), "[min, max] in degrees")
    if not -180.0 <= srange[0] < srange[1] <= 180.0:
        raise sec.error("servo_range_deg", f"need -180 <= min < max <= 180, got "
                                           f"[{srange[0]:g}, {srange[1]:g}]")
    mass = sec.number("mass_kg", 5.35, positive=True)
    inertia = sec.number("inertia_kg_m2", 0.6156, positive=True)
    com = sec.pair("com_offset_m", (0.0, 0.0), "[x, y] in metres")
    return PlatformSettings(
        turret_offsets_m=offsets,
        thrust_coefficient=k_w,
        speed_limits_hz=(lo, hi),
        servo_range_rad=(math.radians(srange[0]), math.radians(srange[1])),
        mass_kg=mass,
        inertia_kg_m2=inertia,
        com_offset_m=(com[0], com[1]),
    )


def _safety(sec: _Section, platform: PlatformSettings) -> SafetySettings:
    lo, hi = platform.speed_limits_hz
    max_speed = sec.number("max_speed_hz", hi)
    if not lo < max_speed <= hi:
        raise sec.error("max_speed_hz", f"must be in ({lo:g}, {hi:g}] ([platform] "
                                        f"speed_limits_hz), got {max_speed:g}")
    return SafetySettings(
        command_timeout_s=sec.number("command_timeout_s", 0.5, positive=True, hi=10.0),
        mocap_timeout_s=sec.number("mocap_timeout_s", 0.2, positive=True, hi=10.0),
        max_speed_hz=max_speed,
        ramp_up_s=sec.number("ramp_up_s", 3.0, positive=True, hi=60.0),
        ramp_down_s=sec.number("ramp_down_s", 1.0, positive=True, hi=60.0),
        telemetry_timeout_s=sec.number("telemetry_timeout_s", 1.0, positive=True, hi=10.0),
        servo_timeout_s=sec.number("servo_timeout_s", 0.5, positive=True, hi=10.0),
    )


def _servo(sec: _Section, n: int, platform: PlatformSettings) -> ServoSettings:
    port = sec.string("port")
    baud = sec.integer("baud", 115_200, lo=9_600, hi=2_000_000)
    channels_raw = sec.get("channels", list(range(1, n + 1)))
    channels = tuple(sec._int("channels", c, 1, sp.SERVOS)
                     for c in sec._list("channels", channels_raw, n))
    if len(set(channels)) != len(channels):
        raise sec.error("channels", f"must be distinct, got {list(channels)}")
    zeros = sec.number_list("zero_offsets_deg", (0.0,) * n, length=n, lo=-360.0, hi=360.0)
    rlo, rhi = (math.degrees(a) for a in platform.servo_range_rad)
    limits = sec.pair_list("limits_deg", ((rlo, rhi),) * n, length=n)
    for i, (lo, hi) in enumerate(limits, start=1):
        if not rlo - 1e-9 <= lo < hi <= rhi + 1e-9:
            raise sec.error("limits_deg", f"turret {i}: [{lo:g}, {hi:g}] must satisfy "
                                          f"{rlo:g} <= min < max <= {rhi:g} ([platform] "
                                          f"servo_range_deg)")
    return ServoSettings(
        port=port,
        baud=baud,
        channels=channels,
        zero_offsets_rad=tuple(math.radians(z) for z in zeros),
        limits_rad=tuple((max(math.radians(lo), platform.servo_range_rad[0]),
                          min(math.radians(hi), platform.servo_range_rad[1]))
                         for lo, hi in limits),
    )


def _body(sec: _Section, key: str, value: Any) -> BodyRef:
    if isinstance(value, str) and value:
        return value
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    raise sec.error(key, f"a rigid body is its streaming id (int >= 0) or its Motive name "
                         f"(string), got {value!r}")


def _mocap(sec: _Section, n: int) -> MocapSettings:
    server = sec.string("server")
    mode = sec.string("mode", "unicast", choices=("unicast", "multicast"))
    command_port = sec.integer("command_port", 1510, lo=0, hi=65535)
    data_port = sec.integer("data_port", 1511, lo=0, hi=65535)
    if mode == "multicast" and data_port == 0:
        raise sec.error("data_port", "multicast needs the group's port (not 0)")
    interface = sec.string("interface", "0.0.0.0")
    group = sec.string("multicast_group", "239.255.42.99")
    up_axis = sec.string("up_axis", choices=("z", "y"))
    version = _version(sec, "natnet_version", None)
    time_base = sec.string("time_base", "mid_exposure", choices=("mid_exposure", "timestamp"))
    platform = _body(sec, "platform", sec.get("platform"))
    turrets_raw = sec.get("turrets", [])
    items = sec._list("turrets", turrets_raw, None)
    if items and len(items) != n:
        raise sec.error("turrets", f"must have {n} entries (one per agent) or be empty, "
                                   f"got {len(items)}")
    turrets = tuple(_body(sec, "turrets", v) for v in items)
    bodies = (platform, *turrets)
    if len(set(bodies)) != len(bodies):
        raise sec.error("turrets", f"platform and turrets must be distinct rigid bodies, "
                                   f"got platform {platform!r}, turrets {list(turrets)}")
    try:
        MocapConfig(server=server, mode=mode, command_port=command_port, data_port=data_port,
                    interface=interface, multicast_group=group, time_base=time_base)
    except ValueError as exc:
        raise sec.error("mode", str(exc)) from None
    return MocapSettings(server=server, up_axis=up_axis, platform=platform, turrets=turrets,
                         mode=mode, command_port=command_port, data_port=data_port,
                         interface=interface, multicast_group=group, natnet_version=version,
                         time_base=time_base)


def _emulate(sec: _Section) -> EmulateSettings:
    enabled = sec.boolean("enabled", False)
    seed = sec.integer("seed", 0, lo=0)
    noise = sec.number("position_noise_m", 5e-6, lo=0.0, hi=0.1)
    orientation = sec.number("orientation_noise_deg", 0.005, lo=0.0, hi=10.0)
    rate = sec.number("mocap_rate_hz", 120.0, lo=10.0, hi=1000.0)
    version = _version(sec, "natnet_version", (3, 1, 0, 0))
    return EmulateSettings(enabled=enabled, seed=seed, position_noise_m=noise,
                           orientation_noise_rad=math.radians(orientation),
                           mocap_rate_hz=rate, natnet_version=version)
