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


class RigBackend(Protocol):
    """The interface the hardware process drives."""

    agents: tuple[int, ...]

    async def __aenter__(self) -> RigBackend: ...

    async def __aexit__(self, *exc: object) -> None: ...

    async def tick(self, k: int, t: float, commands: dict[int, Vec2] | None) -> RigTick:
        """Advance to tick k at rig time t (s). `commands`: agent id -> commanded world force (N)
        in closed loop, None in open loop (the backend's own excitation)."""
        ...

    async def stop(self, reason: str) -> None:
        """Make the rig safe (motors stopped first); idempotent."""
        ...

    @property
    def stop_reasons(self) -> list[tuple[float, str]]:
        """(rig time, reason) of every stop, for the run summary."""
        ...
