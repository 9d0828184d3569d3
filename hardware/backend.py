"""What a rig backend gives the hardware process, whatever drives it (simulation or the real rig).

The hardware process is the clock of a run (docs/design.md, "Processes and time"): at every tick k it
asks its backend for one `RigTick` and publishes it — one measurement per agent on `NS/rig/meas/<i>`,
the truth on `NS/rig/truth`, and (at ≥ 10 Hz) the status on `NS/rig/status`. In closed loop it hands
the agents' latest force commands to the backend instead of letting it excite the load itself.

A backend is an async context manager; everything it does between ticks (serial I/O, mocap) runs on
the same event loop. `stop(reason)` must make the actuators safe first (motors stopped), and must be
callable more than once and from any failure path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

Vec2 = tuple[float, float]


@dataclass(slots=True)
class AgentMeasurement:
    """Agent i's data at tick k: force applied (N) and contact-point velocity (m/s), world frame;
    tau: a torque applied (N·m, 0 on ROSPO)."""

    f: Vec2
    vel: Vec2
    tau: float = 0.0


@dataclass(slots=True)
class RigTick:
    """One tick of the rig.

    meas:   agent id -> measurement (every agent, every tick; a backend without fresh data repeats
            its last value and says so in `status`)
    truth:  the `truth` message fields of docs/design.md (p_c, theta, v_c, omega, contacts, m, J, z_c, z)
            — exact in simulation, mocap-derived on the real rig; None when unknown
    status: the `status` message fields (rotor_hz, servo_rad, battery_v, armed, fault, rig)
    """

    k: int
    t: float
    meas: dict[int, AgentMeasurement]
    truth: dict[str, object] | None = None
    status: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ForceCommand:
    """An agent's command in closed loop: force f (N, world) and its weight in [0, 1], the share
    of it in what the turret applies — the rest is the rig's own excitation, which drives the
    turret of an agent still learning (weight 0) and fades out while it takes over
    (docs/control.md). A bare (fx, fy) means weight 1."""

    f: Vec2
    weight: float = 1.0


Command = Vec2 | ForceCommand


class CommandError(ValueError):
    """A command a rig cannot apply; `reason` is "not_a_vector", "not_finite" or "bad_weight"."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def command_parts(command: Command) -> tuple[Vec2, float]:
    """(force N, weight) of a command (a bare vector has weight 1). Raises CommandError for
    what is not a vector, a non-finite force or a weight outside [0, 1]."""
    if isinstance(command, ForceCommand):
        (fx, fy), w = command.f, command.weight
    else:
        try:
            fx, fy = command[0], command[1]
        except (TypeError, IndexError, KeyError) as exc:
            raise CommandError("not_a_vector", f"not a force vector: {command!r}") from exc
        w = 1.0
    try:
        fx, fy, w = float(fx), float(fy), float(w)
    except (TypeError, ValueError) as exc:
        raise CommandError("not_a_vector", f"not a force vector: {command!r}") from exc
    if not (math.isfinite(fx) and math.isfinite(fy)):
        raise CommandError("not_finite", f"non-finite force command: {command!r}")
    if not 0.0 <= w <= 1.0:
        raise CommandError("bad_weight", f"command weight must be within [0, 1], got {w!r}")
    return (fx, fy), w


def blended(force: Vec2, weight: float, excitation: Vec2 | None) -> Vec2:
    """w f + (1 − w) f_exc (N): the force a turret applies; no excitation counts as 0 N."""
    if weight >= 1.0 or excitation is None:
        return (weight * force[0], weight * force[1]) if weight < 1.0 else force
    rest = 1.0 - weight
    return (weight * force[0] + rest * excitation[0], weight * force[1] + rest * excitation[1])


class RigBackend(Protocol):
    """The interface the hardware process drives."""

    agents: tuple[int, ...]

    async def __aenter__(self) -> RigBackend: ...

    async def __aexit__(self, *exc: object) -> None: ...

    async def tick(self, k: int, t: float, commands: dict[int, Command] | None) -> RigTick:
        """Advance to tick k at rig time t (s). `commands`: agent id -> commanded world force (N,
        or a `ForceCommand` with its weight) in closed loop, None in open loop (the backend's
        own excitation). The same object is passed until that agent's command changes."""
        ...

    async def stop(self, reason: str) -> None:
        """Make the rig safe (motors stopped first); idempotent."""
        ...

    @property
    def stop_reasons(self) -> list[tuple[float, str]]:
        """(rig time, reason) of every stop, for the run summary."""
        ...
