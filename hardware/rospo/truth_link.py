"""The emulated platform's ground truth, from the emulated-rig process to the hardware process.

Against an emulated rig the truth is the simulated platform's own state, exact, not the
mocap-derived one. When the emulated devices run in a process of their own (as real devices are
separate hardware, and so that their physics does not share the hardware process's interpreter
lock with the 1 kHz command tick), that state crosses over as one UDP datagram on loopback per
snapshot. A datagram is atomic and the receiver keeps only the newest, so nobody blocks and
nobody has to wake for it: the hardware process drains the socket once per tick.

Sans-I/O codec, little-endian::

    magic "RTRU" | version u8 | n u8 (contacts) | 2 pad bytes
    f64 at      time.monotonic() instant the state describes (s)
    f64 × (11 + 6n): t, p_c(2), theta, v_c(2), omega, contacts(2n), contact_velocities(2n),
                    z(2n), z_c(2), m, J  — the fields of :class:`~hardware.sim.load.Truth`
"""

from __future__ import annotations

import math
import struct

from hardware.sim.load import Truth

MAGIC = b"RTRU"
VERSION = 1
MAX_CONTACTS = 16
_HEAD = struct.Struct("<4sBB2x")


class TruthDatagramError(ValueError):
    """A datagram that is not a valid truth snapshot (the reason, one line)."""


def _body(n: int) -> struct.Struct:
    return struct.Struct(f"<{12 + 6 * n}d")


def encode_truth(at: float, truth: Truth) -> bytes:
    """One datagram: ``truth`` as of the monotonic instant ``at`` (s)."""
    n = len(truth.contacts)
    if not 1 <= n <= MAX_CONTACTS:
        raise ValueError(f"{n} contacts (1-{MAX_CONTACTS} fit in a datagram)")
    values = [at, truth.t, *truth.p_c, truth.theta, *truth.v_c, truth.omega]
    for group in (truth.contacts, truth.contact_velocities, truth.z):
        for x, y in group:
            values += (x, y)
    values += (*truth.z_c, truth.m, truth.J)
    return _HEAD.pack(MAGIC, VERSION, n) + _body(n).pack(*values)


def decode_truth(data: bytes) -> tuple[float, Truth]:
    """(monotonic instant, truth) of a datagram; :class:`TruthDatagramError` if invalid."""
    if len(data) < _HEAD.size:
        raise TruthDatagramError(f"{len(data)} bytes, shorter than the {_HEAD.size}-byte header")
    magic, version, n = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise TruthDatagramError(f"bad magic {magic!r}")
    if version != VERSION:
        raise TruthDatagramError(f"version {version}, expected {VERSION}")
    if not 1 <= n <= MAX_CONTACTS:
        raise TruthDatagramError(f"{n} contacts")
    body = _body(n)
    if len(data) != _HEAD.size + body.size:
        raise TruthDatagramError(f"{len(data)} bytes for {n} contacts, expected "
                                 f"{_HEAD.size + body.size}")
    v = body.unpack_from(data, _HEAD.size)
    if not all(math.isfinite(x) for x in v):
        raise TruthDatagramError("a value is not finite")

    def pairs(start: int) -> tuple[tuple[float, float], ...]:
        return tuple((v[start + 2 * i], v[start + 2 * i + 1]) for i in range(n))

    at = v[0]
    base = 8 + 6 * n
    truth = Truth(t=v[1], p_c=(v[2], v[3]), theta=v[4], v_c=(v[5], v[6]), omega=v[7],
                  contacts=pairs(8), contact_velocities=pairs(8 + 2 * n), z=pairs(8 + 4 * n),
                  z_c=(v[base], v[base + 1]), m=v[base + 2], J=v[base + 3])
    if truth.m <= 0 or truth.J <= 0:
        raise TruthDatagramError(f"mass {truth.m:g} kg / inertia {truth.J:g} kg·m² not positive")
    return at, truth
