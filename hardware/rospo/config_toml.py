"""A rig configuration written back as a rig TOML file (the inverse of
:func:`hardware.rospo.config.load_rig_config`): what the emulated rig hands its device fakes."""

from __future__ import annotations

import math

from hardware.rospo.config import RigConfig


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _degrees(values: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(round(math.degrees(v), 9) for v in values)


def rig_config_to_toml(config: RigConfig) -> str:
    """The configuration as a rig TOML file (angles back in degrees) that
    :func:`load_rig_config` reads back to the same values (to ~1e-9 degree)."""
    e, s, m, p, sa, em = (config.esc, config.servo, config.mocap, config.platform,
                          config.safety, config.emulate)
    sections: dict[str, dict[str, object]] = {
        "esc": {"port": e.port, "baud": e.baud, "motors": e.motors,
                "motor_data_hz": e.motor_data_hz, "realtime_priority": e.realtime_priority},
        "servo": {"port": s.port, "baud": s.baud, "channels": s.channels,
                  "zero_offsets_deg": _degrees(s.zero_offsets_rad),
                  "limits_deg": tuple(_degrees(lim) for lim in s.limits_rad)},
        "mocap": {"server": m.server, "mode": m.mode, "command_port": m.command_port,
                  "data_port": m.data_port, "interface": m.interface,
                  "multicast_group": m.multicast_group, "up_axis": m.up_axis,
                  "time_base": m.time_base, "platform": m.platform, "turrets": m.turrets},
        "platform": {"thrust_coefficient": p.thrust_coefficient,
                     "speed_limits_hz": p.speed_limits_hz,
                     "turret_offsets_m": p.turret_offsets_m,
                     "servo_range_deg": _degrees(p.servo_range_rad),
                     "mass_kg": p.mass_kg, "inertia_kg_m2": p.inertia_kg_m2,
                     "com_offset_m": p.com_offset_m},
        "safety": {"command_timeout_s": sa.command_timeout_s,
                   "mocap_timeout_s": sa.mocap_timeout_s, "max_speed_hz": sa.max_speed_hz,
                   "ramp_up_s": sa.ramp_up_s, "ramp_down_s": sa.ramp_down_s,
                   "telemetry_timeout_s": sa.telemetry_timeout_s,
                   "servo_timeout_s": sa.servo_timeout_s},
        "emulate": {"enabled": em.enabled, "seed": em.seed,
                    "position_noise_m": em.position_noise_m,
                    "orientation_noise_deg": round(math.degrees(em.orientation_noise_rad), 12),
                    "mocap_rate_hz": em.mocap_rate_hz,
                    "natnet_version": ".".join(map(str, em.natnet_version[:2]))},
    }
    if m.natnet_version is not None:
        sections["mocap"]["natnet_version"] = ".".join(map(str, m.natnet_version))
    lines = [f"# rig configuration written from {config.source}"]
    for name, values in sections.items():
        lines.append("")
        lines.append(f"[{name}]")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in values.items())
    return "\n".join(lines) + "\n"
