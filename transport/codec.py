"""msgpack codec of the rospo-agents messages, validated at the boundary (docs/design.md, "Zenoh").

Sans-I/O: bytes in, dict out (and back). Every message kind has one schema, written as data in
:data:`SCHEMAS` (field name -> :class:`Field`). From that data come a validator function per
kind, generated ahead of time into :mod:`transport.validators` by ``python -m transport.codec_gen``
(straight-line checks that mypyc compiles with the rest of the receive path, so that a decode costs
one ``msgpack.unpackb`` plus a few instructions per field, not a loop over field specs), and the
JSON schemas the MCAP recorder stores (:func:`json_schema`).

Rules shared by all kinds (unless a schema says otherwise):

- the payload is a msgpack map with string keys, at most :data:`MAX_PAYLOAD_BYTES`;
- ``"v"`` is the schema version, exactly ``1`` (a share: 1, or :data:`PACKED_SHARE_VERSION`
  when its ledger sums are packed); ``"k"`` the tick (int >= 0); ``"t"`` rig time in seconds
  (finite);
- floats must be finite (an int is accepted where a float is expected); a ``vec2`` is a list of
  two finite numbers (world frame, SI units);
- keys the schema does not know are kept untouched (forward compatibility);
- optional fields with a default are filled in on decode (``meas.tau`` = 0.0).

Batches (version 2, for ``meas``, ``share``, ``truth`` and ``estimate``: :data:`BATCH_KINDS`):
``{"v": 2, "batch": [m1, m2, ...]}`` carries up to :data:`MAX_BATCH` version-1 messages of the
kind, oldest first, so that a sender can put several ticks in one sample (a wake-up, a decode and
a publish per batch, not per tick). :func:`decode_batch` reads both versions; a batch with one bad
item is refused whole. Recordings store the items one by one, so their readers only ever see
version 1.

Anything else raises :class:`MessageError` whose ``reason`` is a short, bounded string such as
``"missing field 'f'"``, suitable as a counter key (:class:`RejectCounter`).
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import msgpack

from transport import checks, validators

log = logging.getLogger(__name__)

# Final: compiled, the hot paths read these as constants, not as module-dict lookups.
SCHEMA_VERSION: Final = 1
PACKED_SHARE_VERSION: Final = 3
"""A share whose ledger records carry their block sums packed (transport.checks.is_packed_sums):
an older reader, which knows only lists of floats there, refuses it by its version."""
BATCH_VERSION: Final = 2
BATCH_KINDS = frozenset({"meas", "share", "truth", "estimate"})
MAX_BATCH: Final = 64
assert checks.MAX_PAST == MAX_BATCH - 1  # a share's `past`: the earlier ticks of one batch
MAX_PAYLOAD_BYTES: Final = 64 * 1024


class MessageError(ValueError):
    """A payload or message that does not satisfy its schema; ``reason`` is a short string."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --- schema vocabulary ---------------------------------------------------------------------------

_ABSENT = object()


@dataclass(frozen=True)
class Field:
    """One field of a message schema.

    ``type`` is a name from :data:`TYPES`; ``nullable`` allows ``None``; ``required=False``
    lets the key be absent, in which case ``default`` (if given; immutable, it is shared) is
    filled in on decode.
    """

    type: str
    nullable: bool = False
    required: bool = True
    default: Any = _ABSENT


def required(type_: str) -> Field:
    """A field that must be present with a value of ``type_``."""
    return Field(type_)


def nullable(type_: str) -> Field:
    """A field that must be present; its value is ``type_`` or ``None`` (not yet estimated)."""
    return Field(type_, nullable=True)


def optional(type_: str, default: Any = _ABSENT) -> Field:
    """A field that may be absent; ``default`` is filled in on decode if given."""
    return Field(type_, required=False, default=default)


#: Type names -> what they accept (the text is used in reasons and in the JSON schemas).
TYPES: dict[str, str] = {
    "version": "schema version 1",
    "share_version": "share schema version 1, or 3 (ledger sums packed)",
    "int": "int",
    "tick": "int >= 0",
    "pos_int": "int >= 1",
    "batch": f"int in [1, {checks.MAX_PAST + 1}]",
    "float": "finite float",
    "str": "str",
    "bool": "bool",
    "vec2": "vec2",
    "vec2_list": "list of vec2",
    "float_list": "list of finite floats",
    "id_map_vec2": "map agent id -> vec2 or null",
    "id_map_float": "map agent id -> float or null",
    "aux_map": "map str -> float or list of floats",
    "records": "list of ledger records [origin, block, epoch, ready, sums, edges]",
    "tick_vels": f"list of at most {checks.MAX_PAST} [tick, v_x, v_y]",
    "nested": "map of numbers, strings, bools, lists and maps",
}

_HEADER: dict[str, Field] = {
    "v": required("version"),
    "k": required("tick"),
    "t": required("float"),
}
_CTL_HEADER: dict[str, Field] = {
    "v": required("version"),
    "k": optional("tick"),
    "t": optional("float"),
}

#: One schema per message kind (the kinds are those of :mod:`transport.keys`).
SCHEMAS: dict[str, dict[str, Field]] = {
    "meas": {
        **_HEADER,
        "f": required("vec2"),  # N, world frame
        "vel": required("vec2"),  # m/s, contact point velocity
        "tau": optional("float", default=0.0),  # N m
        "wall": optional("float"),  # sender's time.time() at publish, s
        "b": optional("batch"),  # ticks in this tick's batch (the rig's, grown under load)
    },
    "truth": {
        **_HEADER,
        "p_c": required("vec2"),
        "theta": required("float"),
        "v_c": required("vec2"),
        "omega": required("float"),
        "contacts": required("vec2_list"),
        "m": required("float"),
        "J": required("float"),
        "z_c": optional("vec2"),
        "z": optional("vec2_list"),
    },
    "share": {
        **_HEADER,
        "v": required("share_version"),
        "vel": required("vec2"),  # i's contact velocity at tick k, m/s
        "deg": required("tick"),  # 0 while every edge is dropped
        "zij": required("id_map_vec2"),  # i's raw edge estimates toward each neighbour
        "z": nullable("vec2"),
        "xf": nullable("vec2"),
        "xeta": nullable("float"),
        "omega": nullable("float"),
        "ready": optional("tick"),  # readiness hop count (see agents/estimator/messages.py)
        "aux": optional("aux_map"),  # extra consensus states of robust variants
        "ledger": optional("records"),  # team "ledger" records relayed (agents/estimator/ledger.py)
        "past": optional("tick_vels"),  # [k, v_x, v_y] of the batch's earlier ticks, oldest first
    },
    "estimate": {
        **_HEADER,
        "omega": nullable("float"),
        "z": nullable("vec2"),
        "z_c": nullable("vec2"),
        "J": nullable("float"),
        "m": nullable("float"),
        "v_c": nullable("vec2"),
        "f_mean": nullable("vec2"),
        "eta": nullable("float"),
        "d": nullable("id_map_float"),
        "phase": required("str"),
        "lat_ms": optional("float"),  # measurement -> estimate latency
        "stale": optional("tick"),
        "late": optional("bool"),
        # Friction estimates (docs/friction.md), present once identifiable: viscous β N·s/m,
        # Coulomb K_c N, rotational b N·m·s/rad and K_ω N·m.
        "viscous": optional("float"),
        "coulomb": optional("float"),
        "rot_viscous": optional("float"),
        "rot_coulomb": optional("float"),
    },
    "command": {
        **_HEADER,
        "f": required("vec2"),  # force command, world frame, N
        "w": optional("float", default=1.0),  # its weight; the rest is the rig's excitation
        "mode": optional("str"),  # "learning" | "blend" | "control" (docs/control.md)
    },
    "desired": {  # what an agent's controller tracks (docs/control.md)
        **_HEADER,
        "v_d": required("vec2"),  # desired CoM velocity, m/s
        "omega_d": required("float"),  # desired rate, rad/s
        "a_d": optional("vec2"),  # its derivative, m/s²
        "omega_dot_d": optional("float"),  # rad/s²
        "mode": required("str"),  # "learning" | "blend" | "control"
        "w": required("float"),  # the command's weight in the applied force
    },
    "status": {
        **_HEADER,
        "rotor_hz": required("float_list"),
        "servo_rad": required("float_list"),
        "battery_v": nullable("float"),
        "armed": required("bool"),
        "fault": nullable("str"),
        "rig": required("str"),
    },
    "faults": {
        **_CTL_HEADER,
        "spec": required("nested"),
        "id": optional("str"),  # names the change: a repeat of it is answered, not re-applied
    },
    "stop": {
        **_CTL_HEADER,
        "reason": required("str"),
    },
    "load": {  # an agent that fell behind: the share of its ticks late over the last second
        **_HEADER,
        "late": required("float"),  # fraction of the window's ticks stepped late, 0-1
        "n": required("pos_int"),  # ticks in the window, the last of them k
        "b": required("batch"),  # the batch it saw
    },
    "faults_ack": {  # an agent's answer to a fault change: applied from rig time t, or refused
        **_HEADER,
        "ok": required("bool"),
        "reason": optional("str"),
        "spec": required("nested"),
        "id": optional("str"),
    },
}

KINDS = frozenset(SCHEMAS)


# Kind -> its validator, generated from SCHEMAS by transport/codec_gen.py. It returns the reason
# a message is refused rather than raising MessageError, which it may not import (this module
# imports it), and the callers here raise it inline: a helper would be a call more per decode.
_VALIDATORS: Final = validators.VALIDATORS

_unpackb: Final = msgpack.unpackb
# Packers per thread: msgpack.packb builds one per call, which costs as much as packing a small
# message, and one Packer's buffer must not be shared by threads packing at the same time (the
# codec runs on several threads of a process, e.g. the supervisor's main loop and its recorder).
_local: Final = threading.local()


def _pack(obj: object) -> bytes:
    """``msgpack.packb(obj, use_bin_type=True)``: the same bytes, or the same exception.

    First with ``strict_types``, which packs exact builtins only, skipping the subclass tests a
    Packer otherwise makes for every object (a quarter of its time), and writes the same bytes for
    them. A tuple, a numpy.float64 or an IntEnum makes it refuse: the usual Packer then packs the
    message, or refuses it with packb's own error."""
    try:
        strict, lenient = _local.packers
    except AttributeError:
        strict, lenient = _local.packers = (
            msgpack.Packer(use_bin_type=True, strict_types=True).pack,
            msgpack.Packer(use_bin_type=True).pack)
    try:
        return strict(obj)
    except (TypeError, ValueError, OverflowError):
        return lenient(obj)


# --- API -----------------------------------------------------------------------------------------


def validate(kind: str, msg: Any) -> None:
    """Check ``msg`` against the schema of ``kind`` without changing it; raise MessageError."""
    try:
        validator = _VALIDATORS[kind]
    except KeyError:
        raise MessageError(f"unknown kind {kind!r}") from None
    reason = validator(msg, False)
    if reason is not None:
        raise MessageError(reason)


def encode(kind: str, msg: Mapping[str, Any], *, validate_first: bool = True) -> bytes:
    """Validate ``msg`` as a ``kind`` message and pack it to msgpack bytes.

    ``"v": 1`` is added when absent. Raises :class:`MessageError` when the message does not fit
    its schema, cannot be packed, or packs to more than :data:`MAX_PAYLOAD_BYTES` — all bugs of
    the sender, caught before they reach the network. ``validate_first=False`` skips the schema
    check for a hot path whose messages are built by our own code (receivers still validate).
    """
    if type(msg) is not dict and not isinstance(msg, Mapping):  # an ABC check costs 0.1 us
        raise MessageError("not a map")
    if "v" not in msg:
        msg = {"v": SCHEMA_VERSION, **msg}
    elif not isinstance(msg, dict):
        msg = dict(msg)
    if validate_first:
        validate(kind, msg)
    try:
        payload = _pack(msg)
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError(f"cannot pack: {exc}") from None
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload too large")
    return payload


def decode(kind: str, payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Unpack and validate a ``kind`` payload; return the message dict (defaults filled in).

    Raises :class:`MessageError` for oversize payloads, msgpack garbage, non-map payloads,
    a wrong version, missing fields, wrong types, NaN/inf and wrong vector lengths.
    """
    try:
        validator = _VALIDATORS[kind]
    except KeyError:
        raise MessageError(f"unknown kind {kind!r}") from None
    msg = _unpack(payload)
    reason = validator(msg, True)
    if reason is not None:
        raise MessageError(reason)
    return msg


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    """msgpack bytes of at most MAX_PAYLOAD_BYTES unpacked, or MessageError."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload too large")
    try:
        return _unpackb(payload, raw=False)
    except Exception:
        # msgpack raises a zoo of types (ExtraData, FormatError, StackError,
        # UnicodeDecodeError, ValueError for non-str map keys...): all mean "not our bytes".
        raise MessageError("bad msgpack") from None


def decode_batch(kind: str, payload: bytes | bytearray | memoryview) -> list[dict[str, Any]]:
    """The ``kind`` messages of a payload: one for version 1, every item of a version-2 batch
    (oldest first). Raises :class:`MessageError` as :func:`decode` does, and for a batch that
    is not a list of 1 to :data:`MAX_BATCH` valid version-1 messages."""
    if kind not in BATCH_KINDS:
        return [decode(kind, payload)]
    validator = _VALIDATORS[kind]
    msg = _unpack(payload)
    if type(msg) is dict and msg.get("v") == BATCH_VERSION:
        items = msg.get("batch")
        if type(items) is not list or not 1 <= len(items) <= MAX_BATCH:
            raise MessageError(f"field 'batch': expected a list of 1 to {MAX_BATCH} messages")
        for item in items:
            reason = validator(item, True)
            if reason is not None:
                raise MessageError(reason)
        return items
    reason = validator(msg, True)
    if reason is not None:
        raise MessageError(reason)
    return [msg]


def encode_batch(kind: str, msgs: list[dict[str, Any]], *,
                 validate_first: bool = True) -> list[bytes]:
    """Payloads carrying ``msgs`` (oldest first): one version-1 payload for one message, else
    version-2 batches of at most :data:`MAX_BATCH` messages, split further where one would
    exceed :data:`MAX_PAYLOAD_BYTES`."""
    if not msgs:
        return []
    if len(msgs) == 1 or kind not in BATCH_KINDS:
        return [encode(kind, m, validate_first=validate_first) for m in msgs]
    items = []
    for m in msgs:
        if "v" not in m:
            m = {"v": SCHEMA_VERSION, **m}
        if validate_first:
            validate(kind, m)
        items.append(m)
    out: list[bytes] = []
    for start in range(0, len(items), MAX_BATCH):
        out += _pack_batch(kind, items[start:start + MAX_BATCH])
    return out


def _pack_batch(kind: str, items: list[dict[str, Any]]) -> list[bytes]:
    try:
        payload = _pack({"v": BATCH_VERSION, "batch": items})
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError(f"cannot pack: {exc}") from None
    if len(payload) <= MAX_PAYLOAD_BYTES:
        return [payload]
    if len(items) == 1:
        raise MessageError("payload too large")
    half = len(items) // 2
    return _pack_batch(kind, items[:half]) + _pack_batch(kind, items[half:])


class RejectCounter:
    """Counts rejected inputs per reason; logs the first of each reason as a warning.

    Later occurrences go to debug level so that a misbehaving sender at 500 Hz cannot flood the
    log, while the counts stay exact (``counts``, ``total``).
    """

    def __init__(self, what: str = "message") -> None:
        self.what = what
        self.counts: Counter[str] = Counter()

    def add(self, reason: str, detail: str = "") -> None:
        """Count one rejection for ``reason`` (``detail`` is only logged, never counted)."""
        self.counts[reason] += 1
        n = self.counts[reason]
        if n == 1:
            log.warning("rejected %s: %s%s (further ones logged at debug level)",
                        self.what, reason, f" ({detail})" if detail else "")
        else:
            log.debug("rejected %s: %s%s [%d]", self.what, reason,
                      f" ({detail})" if detail else "", n)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


def decode_or_count(
    kind: str, payload: bytes | bytearray | memoryview, rejects: RejectCounter, source: str = ""
) -> dict[str, Any] | None:
    """:func:`decode`, but a bad payload is counted in ``rejects`` (as ``"<kind>: <reason>"``)
    and ``None`` returned, so that the caller's loop carries on."""
    try:
        return decode(kind, payload)
    except MessageError as exc:
        rejects.add(f"{kind}: {exc.reason}", source)
        return None


def decode_batch_or_count(
    kind: str, payload: bytes | bytearray | memoryview, rejects: RejectCounter, source: str = ""
) -> list[dict[str, Any]]:
    """:func:`decode_batch`, but a bad payload is counted in ``rejects`` and yields nothing."""
    try:
        return decode_batch(kind, payload)
    except MessageError as exc:
        rejects.add(f"{kind}: {exc.reason}", source)
        return []


# --- JSON schemas (for the MCAP recorder / Foxglove) ---------------------------------------------

_NUMBER = {"type": "number"}
_VEC2 = {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2}
_JSON_TYPES: dict[str, dict[str, Any]] = {
    "version": {"type": "integer", "const": SCHEMA_VERSION},
    "share_version": {"type": "integer", "enum": [SCHEMA_VERSION, PACKED_SHARE_VERSION]},
    "int": {"type": "integer"},
    "tick": {"type": "integer", "minimum": 0},
    "pos_int": {"type": "integer", "minimum": 1},
    "batch": {"type": "integer", "minimum": 1, "maximum": MAX_BATCH},
    "float": _NUMBER,
    "str": {"type": "string"},
    "bool": {"type": "boolean"},
    "vec2": _VEC2,
    "vec2_list": {"type": "array", "items": _VEC2},
    "float_list": {"type": "array", "items": _NUMBER},
    "id_map_vec2": {
        "type": "object",
        "additionalProperties": {"anyOf": [_VEC2, {"type": "null"}]},
    },
    "id_map_float": {
        "type": "object",
        "additionalProperties": {"type": ["number", "null"]},
    },
    "aux_map": {
        "type": "object",
        "additionalProperties": {"anyOf": [_NUMBER, {"type": "array", "items": _NUMBER}]},
    },
    "records": {
        "type": "array",
        "items": {"type": "array", "minItems": 6, "maxItems": 6},
    },
    "tick_vels": {
        "type": "array", "maxItems": checks.MAX_PAST,
        "items": {"type": "array", "prefixItems": [{"type": "integer", "minimum": 0}, _NUMBER, _NUMBER],
                  "minItems": 3, "maxItems": 3},
    },
    "nested": {"type": "object"},
}
assert set(_JSON_TYPES) == set(TYPES)


def json_schema(kind: str) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a ``kind`` message as recorded in JSON (docs/design.md, Files)."""
    try:
        schema = SCHEMAS[kind]
    except KeyError:
        raise MessageError(f"unknown kind {kind!r}") from None
    properties: dict[str, Any] = {}
    for name, spec in schema.items():
        prop = dict(_JSON_TYPES[spec.type])
        prop["description"] = TYPES[spec.type]
        if spec.nullable:
            prop = {"anyOf": [prop, {"type": "null"}], "description": prop["description"]}
        if spec.default is not _ABSENT:
            prop["default"] = spec.default
        properties[name] = prop
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"rospo.{kind}",
        "type": "object",
        "properties": properties,
        "required": [name for name, spec in schema.items() if spec.required],
        "additionalProperties": True,
    }


# --- examples ------------------------------------------------------------------------------------

_EXAMPLES: dict[str, dict[str, Any]] = {
    "meas": {"v": 1, "k": 1200, "t": 2.4, "f": [1.25, -0.5], "vel": [0.01, 0.02], "tau": 0.0,
             "wall": 1718000000.125, "b": 8},
    "truth": {"v": 1, "k": 1200, "t": 2.4, "p_c": [0.1, 0.2], "theta": 0.3, "v_c": [0.01, 0.0],
              "omega": 0.9, "contacts": [[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]],
              "m": 5.3, "J": 0.61, "z_c": [0.0, 0.1],
              "z": [[0.5, -0.1], [0.0, 0.4], [-0.5, -0.1], [0.0, -0.6]]},
    "share": {"v": 1, "k": 1200, "t": 2.4, "vel": [0.01, 0.02], "deg": 2,
              "zij": {"1": [0.5, 0.1], "3": None}, "z": [0.1, 0.2], "xf": [0.3, -0.1],
              "xeta": 0.02, "omega": 0.9, "aux": {"w": 0.5, "hist": [0.1, 0.2, 0.3]},
              "ledger": [[2, 119, 0, True, [10.0, -2.0, 0.5, 9.5, -1.9, 0.4], {"1": [0.5, 0.1]}]]},
    "estimate": {"v": 1, "k": 1200, "t": 2.4, "omega": 0.9, "z": [0.1, 0.2], "z_c": [0.0, 0.1],
                 "J": 0.61, "m": 5.3, "v_c": [0.0, 0.0], "f_mean": [0.1, 0.0], "eta": 0.02,
                 "d": {"1": 0.7, "3": None}, "phase": "mass", "lat_ms": 0.4, "stale": 0,
                 "late": False, "viscous": 1.0, "coulomb": 0.5, "rot_viscous": 0.22,
                 "rot_coulomb": 0.1},
    "command": {"v": 1, "k": 1200, "t": 2.4, "f": [0.8, -0.2], "w": 1.0, "mode": "control"},
    "status": {"v": 1, "k": 1200, "t": 2.4, "rotor_hz": [40.0, 41.5, 39.0, 40.2],
               "servo_rad": [0.1, -0.2, 0.0, 0.3], "battery_v": 15.8, "armed": False,
               "fault": None, "rig": "sim"},
    "faults": {"v": 1, "spec": {"default": {"delay": "5ms", "drop": 0.05},
                                "link": [{"from": 1, "to": 2, "drop": 0.5, "reorder": True}]}},
    "stop": {"v": 1, "k": 15000, "t": 30.0, "reason": "duration reached"},
    "desired": {"v": 1, "k": 1200, "t": 2.4, "v_d": [0.08, 0.0], "omega_d": 0.4,
                "mode": "control", "w": 1.0},
    "load": {"v": 1, "k": 2500, "t": 5.0, "late": 0.35, "n": 500, "b": 8},
    "faults_ack": {"v": 1, "k": 2500, "t": 5.0, "ok": True, "spec": {"between": [2, 3],
                                                                      "drop": 0.5}},
}
assert set(_EXAMPLES) == KINDS


def example(kind: str) -> dict[str, Any]:
    """A fresh, valid ``kind`` message (documentation of the schema, tests, benchmarks)."""
    try:
        return msgpack.unpackb(msgpack.packb(_EXAMPLES[kind]))  # a deep copy
    except KeyError:
        raise MessageError(f"unknown kind {kind!r}") from None
