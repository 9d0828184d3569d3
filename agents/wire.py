"""Estimator messages to and from the wire dicts of DESIGN.md (msgpack via `transport.codec`).

The estimator's `Share` carries its consensus states stage by stage; on the wire stage 1 travels as
`xf` (f_x, f_y) and `xeta` (η), stage s ≥ 2 as `aux["x<s>"]`. Agent ids are strings as map keys.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from agents.estimator.messages import Estimate, Measurement, Share


def _vec(v: Any) -> tuple[float, float] | None:
    return None if v is None else (float(v[0]), float(v[1]))


def measurement_from_wire(msg: Mapping[str, Any]) -> Measurement:
    return Measurement(msg["k"], msg["t"], _vec(msg["f"]), _vec(msg["vel"]),  # type: ignore[arg-type]
                       msg.get("tau", 0.0))


def share_to_wire(s: Share) -> dict[str, Any]:
    cons = s.consensus
    msg: dict[str, Any] = {
        "v": 1, "k": s.k, "t": s.t, "vel": list(s.vel), "deg": s.deg,
        "zij": {str(j): None if z is None else [z[0], z[1]] for j, z in s.zij.items()},
        "z": None if s.z is None else [s.z[0], s.z[1]],
        "xf": [cons[0][0], cons[0][1]] if cons else None,
        "xeta": cons[0][2] if cons else None,
        "omega": s.omega, "ready": s.ready,
    }
    aux: dict[str, Any] = {f"x{i + 1}": list(x) for i, x in enumerate(cons[1:], start=1)}
    aux.update({k: list(v) for k, v in s.aux.items()})
    if aux:
        msg["aux"] = aux
    return msg


def share_from_wire(sender: int, msg: Mapping[str, Any]) -> Share:
    """The inverse of `share_to_wire` (the codec has already validated types)."""
    aux = dict(msg.get("aux") or {})
    stages: list[tuple[float, ...]] = []
    if msg.get("xf") is not None and msg.get("xeta") is not None:
        stages.append((float(msg["xf"][0]), float(msg["xf"][1]), float(msg["xeta"])))
        s = 2
        while f"x{s}" in aux:
            value = aux.pop(f"x{s}")
            if not isinstance(value, list) or len(value) != 3:
                raise ValueError(f"consensus stage x{s} must be 3 floats")
            stages.append(tuple(float(x) for x in value))
            s += 1
    zij = {}
    for key, z in (msg.get("zij") or {}).items():
        zij[int(key)] = _vec(z)
    return Share(sender=sender, k=msg["k"], t=msg["t"], vel=_vec(msg["vel"]),  # type: ignore[arg-type]
                 deg=msg["deg"], zij=zij, z=_vec(msg.get("z")), consensus=tuple(stages),
                 omega=msg.get("omega"), ready=int(msg.get("ready") or 0),
                 aux={k: tuple(v) if isinstance(v, list) else (v,) for k, v in aux.items()})


def estimate_to_wire(e: Estimate) -> dict[str, Any]:
    def vec(v: tuple[float, float] | None) -> list[float] | None:
        return None if v is None else [v[0], v[1]]

    return {"v": 1, "k": e.k, "t": e.t, "omega": e.omega, "z": vec(e.z), "z_c": vec(e.z_c),
            "J": e.J, "m": e.m, "v_c": vec(e.v_c), "f_mean": vec(e.f_mean), "eta": e.eta,
            "d": {str(j): d for j, d in e.d.items()}, "phase": e.phase}


def estimate_from_wire(agent: int, msg: Mapping[str, Any]) -> Estimate:
    return Estimate(agent=agent, k=msg["k"], t=msg["t"], omega=msg.get("omega"),
                    z=_vec(msg.get("z")), z_c=_vec(msg.get("z_c")), J=msg.get("J"),
                    m=msg.get("m"), v_c=_vec(msg.get("v_c")), f_mean=_vec(msg.get("f_mean")),
                    eta=msg.get("eta"),
                    d={int(j): d for j, d in (msg.get("d") or {}).items()},
                    phase=msg.get("phase", ""))
