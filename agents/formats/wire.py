"""Estimator messages to and from the wire dicts of docs/design.md (msgpack via `transport.codec`).

The estimator's `Share` carries its consensus states stage by stage; on the wire stage 1 travels as
`xf` (f_x, f_y) and `xeta` (η), stage s ≥ 2 as `aux["x<s>"]`. Agent ids are strings as map keys.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from typing import Any, Protocol

from agents.estimator.ledger import Record
from agents.estimator.messages import Estimate, Measurement, Share
from transport.codec import PACKED_SHARE_VERSION


def _vec(v: Any) -> tuple[float, float] | None:
    return None if v is None else (float(v[0]), float(v[1]))


def measurement_from_wire(msg: Mapping[str, Any]) -> Measurement:
    return Measurement(msg["k"], msg["t"], _vec(msg["f"]), _vec(msg["vel"]),  # type: ignore[arg-type]
                       msg.get("tau", 0.0), msg.get("b", 0))


def share_to_wire(s: Share) -> dict[str, Any]:
    cons = s.consensus
    msg: dict[str, Any] = {
        "v": PACKED_SHARE_VERSION if s.ledger else 1, "k": s.k, "t": s.t, "vel": list(s.vel),
        "deg": s.deg,
        "zij": {str(j): None if z is None else [z[0], z[1]] for j, z in s.zij.items()},
        "z": None if s.z is None else [s.z[0], s.z[1]],
        "xf": [cons[0][0], cons[0][1]] if cons else None,
        "xeta": cons[0][2] if cons else None,
        "omega": s.omega, "ready": s.ready,
    }
    aux: dict[str, Any] = {f"x{i + 1}": list(x) for i, x in enumerate(cons[1:], start=1)}
    if cons and len(cons[0]) != 3:
        aux["x1"] = list(cons[0])  # a wider first stage (e.g. with v_G): whole in aux
    aux.update({k: list(v) for k, v in s.aux.items()})
    for j, phi in s.flux.items():
        aux[f"phi{j}"] = list(phi)
    for j, zphi in s.zflux.items():
        aux[f"zphi{j}"] = [zphi[0], zphi[1]]
    if aux:
        msg["aux"] = aux
    if s.ledger:
        msg["ledger"] = [record_to_wire(r) for r in s.ledger]
    if s.past:
        msg["past"] = [[k, vx, vy] for k, vx, vy in s.past]
    return msg


# The wire form of the newest record seen per origin, with that record: a relay repeats every
# origin's newest record, mostly ones that came in on the wire, so most of a relay is already in
# wire form. Keyed by identity (a record is immutable), so a stale entry is only a miss.
_wire_of: dict[int, tuple[Record, list[Any]]] = {}


def record_to_wire(r: Record) -> list[Any]:
    """[origin, block, epoch, ready, sums, edges]: the sums flattened newest first and packed as
    little-endian float64 (share version 3: one bytes object to decode, not a float per sum,
    and a receiver leaves the records it holds packed)."""
    held = _wire_of.get(r.origin)
    if held is not None and held[0] is r:
        return held[1]
    flat = [c for s in r.sums for c in s]
    item = [r.origin, r.block, r.epoch, r.ready, struct.pack(f"<{len(flat)}d", *flat),
            {str(j): None if e is None else [e[0], e[1]] for j, e in r.edges.items()}]
    _wire_of[r.origin] = (r, item)
    return item


def record_from_wire(item: list[Any]) -> Record:
    """The inverse of `record_to_wire`, for packed sums and for the lists of floats of share
    version 1. ValueError for a packed sum that is not finite (the codec checks the lists)."""
    origin, block, epoch, ready, flat, edges = item
    if type(flat) is bytes:
        flat = unpack_sums(flat)
    sums = tuple((flat[c], flat[c + 1], flat[c + 2]) for c in range(0, len(flat), 3))
    r = Record(origin, block, epoch, sums, ready,
               {int(j): None if e is None else (e[0], e[1]) for j, e in edges.items()})
    _wire_of[origin] = (r, item)
    return r


def unpack_sums(packed: bytes) -> tuple[float, ...]:
    """Packed block sums (transport.checks.is_packed_sums) as floats; ValueError if one is NaN
    or infinite."""
    values: tuple[float, ...] = struct.unpack(f"<{len(packed) // 8}d", packed)
    for v in values:
        if v - v != 0.0:
            raise ValueError("a packed ledger sum is not finite")
    return values


def share_as_version_1(msg: dict[str, Any]) -> dict[str, Any]:
    """A decoded share with its ledger sums as lists of floats (version 1), for a JSON
    recording; ValueError if a packed sum is not finite."""
    records = msg.get("ledger")
    if msg.get("v") != PACKED_SHARE_VERSION and not records:
        return msg
    out = {**msg, "v": 1}
    if records:
        out["ledger"] = [[*item[:4], list(unpack_sums(item[4])), item[5]]
                         if type(item[4]) is bytes else item for item in records]
    return out


class HeldRecords(Protocol):
    """What a receiver already has of the team's records (`Ledger.holds`)."""

    def holds(self, origin: int, epoch: int, block: int, n_sums: int) -> bool: ...


def share_from_wire(sender: int, msg: Mapping[str, Any],
                    known: HeldRecords | None = None) -> Share:
    """The inverse of `share_to_wire`. The codec has validated the types (numbers are finite,
    vectors have two), so this only reshapes; it runs once per batch per neighbour pair.

    `known`: the receiver's ledger. A relayed record that merging would change nothing in (the
    newest it has of that origin, or an older one whose blocks it has: most of a relay, every
    relay repeating what is known) is left out undecoded."""
    stages: list[tuple[float, ...]] = []
    extra: dict[str, tuple[float, ...]] = {}
    xf, xeta = msg.get("xf"), msg.get("xeta")
    aux = msg.get("aux")
    if xf is not None and xeta is not None:
        if aux:
            aux = dict(aux)
            first = aux.pop("x1", None)
            stages.append(_stage(first, "x1", None) if first is not None else (xf[0], xf[1], xeta))
            width = len(stages[0])
            s = 2
            while (value := aux.pop(f"x{s}", None)) is not None:
                stages.append(_stage(value, f"x{s}", width))
                s += 1
        else:
            stages.append((xf[0], xf[1], xeta))
    flux: dict[int, tuple[float, ...]] = {}
    zflux: dict[int, tuple[float, float]] = {}
    if aux:
        width = len(stages[0]) if stages else 3
        for key in [key for key in aux if key.startswith("zphi")]:
            v = aux.pop(key)
            if not key[4:].isdigit() or not isinstance(v, list) or len(v) != 2:
                raise ValueError(f"bad centroid flux {key}")
            zflux[int(key[4:])] = (v[0], v[1])
        for key in [key for key in aux if key.startswith("phi")]:
            flat = aux.pop(key)
            if not key[3:].isdigit() or not isinstance(flat, list) or len(flat) % width:
                raise ValueError(f"bad consensus flux {key}")
            flux[int(key[3:])] = tuple(flat)
        extra = {k: tuple(v) if isinstance(v, list) else (v,) for k, v in aux.items()}
    zij = {int(key): None if z is None else (z[0], z[1]) for key, z in msg["zij"].items()}
    z, vel = msg.get("z"), msg["vel"]
    records = msg.get("ledger")
    ledger = tuple(record_from_wire(item) for item in records
                   if not (known is not None and _is_known(item, known))) if records else ()
    past = msg.get("past")
    return Share(sender, msg["k"], msg["t"], (vel[0], vel[1]), msg["deg"], zij,
                 None if z is None else (z[0], z[1]), tuple(stages), msg.get("omega"),
                 int(msg.get("ready") or 0), extra, flux, zflux, ledger,
                 tuple([(e[0], e[1], e[2]) for e in past]) if past else ())


def _is_known(item: list[Any], known: HeldRecords) -> bool:
    sums = item[4]
    n_values = len(sums) // 8 if type(sums) is bytes else len(sums)
    return n_values % 3 == 0 and known.holds(item[0], item[2], item[1], n_values // 3)


def _stage(value: Any, name: str, width: int | None) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) < 3 or (width is not None and len(value) != width):
        raise ValueError(f"consensus stage {name} must be {width or 'at least 3'} numbers")
    return tuple(value)


def estimate_to_wire(e: Estimate) -> dict[str, Any]:
    def vec(v: tuple[float, float] | None) -> list[float] | None:
        return None if v is None else [v[0], v[1]]

    msg: dict[str, Any] = {
        "v": 1, "k": e.k, "t": e.t, "omega": e.omega, "z": vec(e.z), "z_c": vec(e.z_c),
        "J": e.J, "m": e.m, "v_c": vec(e.v_c), "f_mean": vec(e.f_mean), "eta": e.eta,
        "d": {str(j): d for j, d in e.d.items()}, "phase": e.phase}
    # Friction estimates: optional fields, only once estimated (old readers ignore them).
    if e.viscous is not None:
        msg["viscous"] = e.viscous
    if e.coulomb is not None:
        msg["coulomb"] = e.coulomb
    if e.rot_viscous is not None:
        msg["rot_viscous"] = e.rot_viscous
    if e.rot_coulomb is not None:
        msg["rot_coulomb"] = e.rot_coulomb
    return msg


def estimate_from_wire(agent: int, msg: Mapping[str, Any]) -> Estimate:
    return Estimate(agent=agent, k=msg["k"], t=msg["t"], omega=msg.get("omega"),
                    z=_vec(msg.get("z")), z_c=_vec(msg.get("z_c")), J=msg.get("J"),
                    m=msg.get("m"), v_c=_vec(msg.get("v_c")), f_mean=_vec(msg.get("f_mean")),
                    eta=msg.get("eta"),
                    d={int(j): d for j, d in (msg.get("d") or {}).items()},
                    phase=msg.get("phase", ""), viscous=msg.get("viscous"),
                    coulomb=msg.get("coulomb"), rot_viscous=msg.get("rot_viscous"),
                    rot_coulomb=msg.get("rot_coulomb"))
