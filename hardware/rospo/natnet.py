"""NatNet wire codec (OptiTrack Motive's motion-capture stream), sans-I/O.

Bytes in, small frozen dataclasses out, and back: no sockets, clocks or threads here. The layout
follows ``docs/natnet.md`` (NaturalPoint's NatNet SDK headers and sample clients, checked against
real Motive captures of NatNet 2.5, 2.6, 2.7, 2.9, 2.10 and 3.0 and a hand-built 4.1 frame).

Every datagram is ``u16 message_id, u16 payload_length, payload`` (little-endian). The layouts of
MODELDEF and FRAMEOFDATA depend on the server's NatNet version, learnt from SERVERINFO (the
``u8[4]`` at payload offset 260), so :func:`parse_packet` takes that version.

Malformed input never escapes as ``IndexError`` / ``struct.error`` / ``UnicodeError``: it raises
:class:`NatNetError` whose ``reason`` is a short stable key (one of :data:`REASONS`) that callers
count. Builders (``build_*`` and :func:`build_packet`) produce the client requests and, for the
emulated Motive, SERVERINFO / MODELDEF / FRAMEOFDATA, such that
``parse_packet(build_packet(m, v), v) == m`` for any message ``m`` that holds exactly the fields
version ``v`` carries (with float32-representable floats).

Units: positions in metres, quaternions (qx, qy, qz, qw), timestamps in seconds, stamps in server
clock ticks (see :attr:`ServerInfo.clock_frequency_hz`).
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from enum import IntEnum

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Version4 = tuple[int, int, int, int]

MAX_PAYLOAD = 0xFFFF
"""``payload_length`` is a u16: no NatNet datagram carries more than this."""

SENDER_NAME_BYTES = 256
"""Fixed ``char[256]`` name buffer of the sender block (SERVERINFO, CONNECT, DISCOVERY)."""

# Stable reasons for rejecting a datagram; callers key their counters on these.
REASON_TOO_SHORT = "too_short"
REASON_PAYLOAD_LENGTH = "payload_length"
REASON_UNKNOWN_MESSAGE = "unknown_message_id"
REASON_VERSION = "version_unknown"
REASON_BAD_LENGTH = "bad_length"
REASON_TRUNCATED = "truncated"
REASON_COUNT = "count_out_of_range"
REASON_LIST_SIZE = "list_size_mismatch"
REASON_STRING = "unterminated_string"
REASON_TRAILING = "trailing_bytes"
REASON_END_TAG = "end_tag"
REASONS = frozenset(
    {
        REASON_TOO_SHORT,
        REASON_PAYLOAD_LENGTH,
        REASON_UNKNOWN_MESSAGE,
        REASON_VERSION,
        REASON_BAD_LENGTH,
        REASON_TRUNCATED,
        REASON_COUNT,
        REASON_LIST_SIZE,
        REASON_STRING,
        REASON_TRAILING,
        REASON_END_TAG,
    }
)


class NatNetError(ValueError):
    """A datagram that is not valid NatNet for the given version.

    ``reason`` is one of :data:`REASONS` (for counters); ``detail`` says where and why.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class MessageId(IntEnum):
    """NatNet message ids (NatNetTypes.h)."""

    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    DISCONNECT_BY_TIMEOUT = 11
    ECHO_REQUEST = 12
    ECHO_RESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


class DescriptionType(IntEnum):
    """Data-description (MODELDEF entry) type tags."""

    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Connect:
    """NAT_CONNECT (0): a client asks for a session; NatNetLib sends its sender block.

    An empty payload (as the SDK's PacketClient sends) parses to the defaults.
    """

    app_name: str = ""
    app_version: Version4 = (0, 0, 0, 0)
    natnet_version: Version4 = (0, 0, 0, 0)


@dataclass(frozen=True)
class Discovery:
    """NAT_DISCOVERY (14): broadcast by a client looking for servers; same block as CONNECT."""

    app_name: str = ""
    app_version: Version4 = (0, 0, 0, 0)
    natnet_version: Version4 = (0, 0, 0, 0)


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO (1): the server's sender block and, for NatNet >= 3, its connection info.

    ``clock_frequency_hz`` converts the frame stamps (ticks) to seconds; ``None`` before 3.0.
    """

    app_name: str
    app_version: Version4
    natnet_version: Version4
    clock_frequency_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_address: str | None = None


@dataclass(frozen=True)
class Request:
    """NAT_REQUEST (2): a NUL-terminated command string (e.g. ``"FrameRate"``)."""

    command: str


@dataclass(frozen=True)
class Response:
    """NAT_RESPONSE (3): the raw reply to a :class:`Request` (its type depends on the request)."""

    data: bytes

    def as_float32(self) -> float | None:
        """The reply as one float32 (e.g. FrameRate), or ``None`` if it is not 4 bytes."""
        return struct.unpack("<f", self.data)[0] if len(self.data) == 4 else None

    def as_int32(self) -> int | None:
        """The reply as one int32 (e.g. AnalogSamplesPerMocapFrame), or ``None``."""
        return struct.unpack("<i", self.data)[0] if len(self.data) == 4 else None

    def as_text(self) -> str:
        """The reply as a string, up to its first NUL."""
        return self.data.split(b"\0", 1)[0].decode("utf-8", errors="replace")


@dataclass(frozen=True)
class RequestModelDef:
    """NAT_REQUEST_MODELDEF (4): ask for the data descriptions (empty payload)."""


@dataclass(frozen=True)
class RequestFrameOfData:
    """NAT_REQUEST_FRAMEOFDATA (6): ask for one frame (empty payload)."""


@dataclass(frozen=True)
class MessageString:
    """NAT_MESSAGESTRING (8): free text from the server."""

    text: str


@dataclass(frozen=True)
class Disconnect:
    """NAT_DISCONNECT (9) or NAT_DISCONNECTBYTIMEOUT (11)."""

    by_timeout: bool = False


@dataclass(frozen=True)
class KeepAlive:
    """NAT_KEEPALIVE (10): keeps a unicast session alive (empty payload)."""


@dataclass(frozen=True)
class EchoRequest:
    """NAT_ECHOREQUEST (12): clock sync, ``u64`` client stamp (client's own units)."""

    client_stamp: int


@dataclass(frozen=True)
class EchoResponse:
    """NAT_ECHORESPONSE (13): the client stamp echoed and the server clock in ticks."""

    client_stamp: int
    server_ticks: int


@dataclass(frozen=True)
class UnrecognizedRequest:
    """NAT_UNRECOGNIZED_REQUEST (100). Motive fills the payload with junk; it is ignored."""


# --- model definitions -----------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerSetDescription:
    """Data description type 0: a named marker set and its marker names."""

    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigidBodyMarkerDescription:
    """A marker of a rigid-body description (NatNet >= 3.0); ``name`` from 4.0."""

    position: Vec3
    active_label: int = 0
    name: str | None = None


@dataclass(frozen=True)
class RigidBodyDescription:
    """Data description type 1: a rigid body's streaming ``id``, name and pivot offset (m).

    ``orientation`` only exists from NatNet 4.2; ``markers`` from 3.0 (names from 4.0).
    """

    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat | None = None
    markers: tuple[RigidBodyMarkerDescription, ...] = ()


@dataclass(frozen=True)
class SkeletonDescription:
    """Data description type 2: a skeleton and its bones (rigid-body descriptions)."""

    name: str
    id: int
    bones: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True)
class CameraDescription:
    """Data description type 5 (NatNet >= 3.0): a camera's name and pose."""

    name: str
    position: Vec3
    orientation: Quat


@dataclass(frozen=True)
class OtherDescription:
    """A force plate (3) or device (4) description: parsed to be skipped, only named here."""

    type: int
    id: int
    name: str


Description = (
    MarkerSetDescription
    | RigidBodyDescription
    | SkeletonDescription
    | CameraDescription
    | OtherDescription
)


@dataclass(frozen=True)
class ModelDefinitions:
    """NAT_MODELDEF (5): the data descriptions, in the server's order.

    ``skipped_types`` lists description types skipped by their size (NatNet >= 4.1).
    ``complete`` is False when an unknown type without a size stopped the parse: the
    descriptions before it are kept, the rest is unknown.
    """

    descriptions: tuple[Description, ...] = ()
    skipped_types: tuple[int, ...] = ()
    complete: bool = True

    @property
    def rigid_bodies(self) -> tuple[RigidBodyDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, RigidBodyDescription))

    @property
    def marker_sets(self) -> tuple[MarkerSetDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, MarkerSetDescription))

    @property
    def skeletons(self) -> tuple[SkeletonDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, SkeletonDescription))

    @property
    def cameras(self) -> tuple[CameraDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, CameraDescription))

    @property
    def rigid_body_ids(self) -> dict[str, int]:
        """Rigid-body name -> streaming id."""
        return {rb.name: rb.id for rb in self.rigid_bodies}


# --- frame of data ---------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerSet:
    """A marker set's markers in this frame (m)."""

    name: str
    markers: tuple[Vec3, ...] = ()


@dataclass(frozen=True)
class RigidBodyMarker:
    """A marker carried inside a rigid body (NatNet < 3.0 only); id and size from 2.0."""

    position: Vec3
    id: int | None = None
    size: float | None = None


RIGID_BODY_TRACKING_VALID = 0x01


@dataclass(frozen=True)
class RigidBody:
    """A rigid body in a frame: pose (m, quaternion xyzw), mean marker error (m, >= 2.0) and
    ``params`` (>= 2.6; bit 0 = tracking valid: when clear the pose is stale)."""

    id: int
    position: Vec3
    orientation: Quat
    mean_error: float | None = None
    params: int | None = None
    markers: tuple[RigidBodyMarker, ...] = ()

    @property
    def tracking_valid(self) -> bool:
        """Tracking flag; streams older than 2.6 carry none and are taken as valid."""
        return self.params is None or bool(self.params & RIGID_BODY_TRACKING_VALID)


@dataclass(frozen=True)
class Skeleton:
    """A skeleton's bones (rigid bodies; bone id = skeleton id << 16 | bone id)."""

    id: int
    bones: tuple[RigidBody, ...] = ()


@dataclass(frozen=True)
class LabeledMarker:
    """A labelled marker: ``id`` = model id << 16 | marker id; size (m); ``params`` (>= 2.6)
    bits: occluded, point-cloud solved, model solved, has model, unlabeled, active;
    ``residual`` (m, >= 3.0)."""

    id: int
    position: Vec3
    size: float
    params: int | None = None
    residual: float | None = None

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF

    def _bit(self, bit: int) -> bool:
        return bool((self.params or 0) & bit)

    @property
    def occluded(self) -> bool:
        return self._bit(0x01)

    @property
    def point_cloud_solved(self) -> bool:
        return self._bit(0x02)

    @property
    def model_solved(self) -> bool:
        return self._bit(0x04)

    @property
    def has_model(self) -> bool:
        return self._bit(0x08)

    @property
    def unlabeled(self) -> bool:
        return self._bit(0x10)

    @property
    def active(self) -> bool:
        return self._bit(0x20)


@dataclass(frozen=True)
class AnalogData:
    """A force plate (>= 2.9) or device (>= 2.11): per channel, the samples of this frame."""

    id: int
    channels: tuple[tuple[float, ...], ...] = ()


FRAME_RECORDING = 0x01
FRAME_MODELS_CHANGED = 0x02


@dataclass(frozen=True)
class FrameOfData:
    """NAT_FRAMEOFDATA (7). Fields absent from the stream's version are ``None`` / empty.

    ``timestamp`` (s): float32 in 2.6, float64 from 2.7. The three stamps (>= 3.0) are server
    clock ticks; the precision stamp (4.1+, when the server has one) is seconds + 2^-32 s
    fractions. ``assets`` (>= 4.1) are kept as their count and raw bytes.
    Numbers are as sent: Motive does send NaN (a skeleton bone's mean error in the 2.10
    capture), so consumers check finiteness (:func:`is_finite_pose`).
    """

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    other_markers: tuple[Vec3, ...] = ()
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    asset_count: int = 0
    asset_data: bytes = b""
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    software_latency: float | None = None
    timecode: int = 0
    timecode_subframe: int = 0
    timestamp: float | None = None
    stamp_camera_mid_exposure: int | None = None
    stamp_data_received: int | None = None
    stamp_transmit: int | None = None
    precision_timestamp_secs: int | None = None
    precision_timestamp_frac_secs: int | None = None
    params: int | None = None

    @property
    def is_recording(self) -> bool:
        return bool((self.params or 0) & FRAME_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool((self.params or 0) & FRAME_MODELS_CHANGED)


Message = (
    Connect
    | Discovery
    | ServerInfo
    | Request
    | Response
    | RequestModelDef
    | ModelDefinitions
    | RequestFrameOfData
    | FrameOfData
    | MessageString
    | Disconnect
    | KeepAlive
    | EchoRequest
    | EchoResponse
    | UnrecognizedRequest
)


# --------------------------------------------------------------------------------------------
# Version handling
# --------------------------------------------------------------------------------------------


def version_key(version: tuple[int, ...] | None) -> tuple[int, int]:
    """``(major, minor)`` of a NatNet version tuple; ``NatNetError(version_unknown)`` if the
    version is missing or major is 0 (NatNetLib's "unknown")."""
    if version is None or len(version) < 2:
        raise NatNetError(REASON_VERSION, "the NatNet version (from SERVERINFO) is needed")
    major, minor = int(version[0]), int(version[1])
    if major <= 0:
        raise NatNetError(REASON_VERSION, f"NatNet version {major}.{minor} cannot be parsed")
    return major, minor


@dataclass(frozen=True)
class _Layout:
    """Which optional fields a NatNet version carries (docs/natnet.md, FRAMEOFDATA and MODELDEF)."""

    sized: bool  # >= 4.1: every list carries its byte size
    rb_marker_lists: bool  # < 3.0
    rb_marker_ids_sizes: bool  # >= 2.0
    rb_mean_error: bool  # >= 2.0
    params: bool  # >= 2.6: rigid-body, labelled-marker and frame params
    skeletons: bool  # >= 2.1
    labeled_markers: bool  # >= 2.3
    lm_residual: bool  # >= 3.0
    force_plates: bool  # >= 2.9
    devices: bool  # >= 2.11
    latency: bool  # < 3.0
    timestamp: str | None  # None < 2.6, "f" in 2.6, "d" from 2.7
    stamps: bool  # >= 3.0
    assets: bool  # >= 4.1
    desc_name: bool  # >= 2.0: rigid-body descriptions are named
    desc_markers: bool  # >= 3.0: rigid-body descriptions list their markers
    desc_marker_names: bool  # >= 4.0
    desc_orientation: bool  # >= 4.2
    extended_descriptions: bool  # >= 3.0: force plate, device and camera descriptions

    @property
    def rb_size(self) -> int:
        """Smallest byte size of a rigid body in a frame of this version."""
        return 32 + 4 * self.rb_marker_lists + 4 * self.rb_mean_error + 2 * self.params

    @property
    def lm_size(self) -> int:
        return 20 + 2 * self.params + 4 * self.lm_residual


def _layout(version: tuple[int, ...] | None) -> _Layout:
    v = version_key(version)
    return _Layout(
        sized=v >= (4, 1),
        rb_marker_lists=v < (3, 0),
        rb_marker_ids_sizes=v >= (2, 0),
        rb_mean_error=v >= (2, 0),
        params=v >= (2, 6),
        skeletons=v >= (2, 1),
        labeled_markers=v >= (2, 3),
        lm_residual=v >= (3, 0),
        force_plates=v >= (2, 9),
        devices=v >= (2, 11),
        latency=v < (3, 0),
        timestamp=None if v < (2, 6) else ("f" if v < (2, 7) else "d"),
        stamps=v >= (3, 0),
        assets=v >= (4, 1),
        desc_name=v >= (2, 0),
        desc_markers=v >= (3, 0),
        desc_marker_names=v >= (4, 0),
        desc_orientation=v >= (4, 2),
        extended_descriptions=v >= (3, 0),
    )


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_U8 = struct.Struct("<B")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_VEC3 = struct.Struct("<3f")
_QUAT = struct.Struct("<4f")
_RB_HEAD = struct.Struct("<i3f4f")
_LM_HEAD = struct.Struct("<i3ff")
_SENDER = struct.Struct(f"<{SENDER_NAME_BYTES}s4B4B")
_CONNECTION = struct.Struct("<QHB4B")
_ECHO_REQ = struct.Struct("<Q")
_ECHO_RESP = struct.Struct("<QQ")


class _Reader:
    """Bounded cursor over a payload; every read checks the bytes left."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self.buf = buf
        self.pos = pos
        self.end = end

    @property
    def remaining(self) -> int:
        return self.end - self.pos

    def take(self, st: struct.Struct) -> tuple:
        if st.size > self.end - self.pos:
            raise NatNetError(
                REASON_TRUNCATED,
                f"need {st.size} bytes at offset {self.pos}, {self.end - self.pos} left",
            )
        values = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return values

    def array(self, code: str, n: int) -> tuple:
        return self.take(struct.Struct(f"<{n}{code}")) if n else ()

    def i32(self) -> int:
        return self.take(_I32)[0]

    def u32(self) -> int:
        return self.take(_U32)[0]

    def u16(self) -> int:
        return self.take(_U16)[0]

    def u64(self) -> int:
        return self.take(_U64)[0]

    def f32(self) -> float:
        return self.take(_F32)[0]

    def vec3(self) -> Vec3:
        return self.take(_VEC3)

    def quat(self) -> Quat:
        return self.take(_QUAT)

    def cstr(self) -> str:
        nul = self.buf.find(b"\0", self.pos, self.end)
        if nul < 0:
            raise NatNetError(REASON_STRING, f"no NUL after offset {self.pos}")
        text = self.buf[self.pos : nul].decode("utf-8", errors="replace")
        self.pos = nul + 1
        return text

    def count(self, min_entry_bytes: int, what: str) -> int:
        """A signed i32 count, bounded by the bytes left at ``min_entry_bytes`` per entry."""
        n = self.i32()
        if n < 0 or n * min_entry_bytes > self.remaining:
            raise NatNetError(
                REASON_COUNT,
                f"{what} count {n} at offset {self.pos - 4} with {self.remaining} bytes left",
            )
        return n

    def sub(self, size: int, what: str) -> _Reader:
        """A reader over the next ``size`` bytes (a 4.1 sized list); skips them here."""
        if size < 0 or size > self.remaining:
            raise NatNetError(
                REASON_COUNT,
                f"{what} size {size} at offset {self.pos - 4} with {self.remaining} bytes left",
            )
        inner = _Reader(self.buf, self.pos, self.pos + size)
        self.pos += size
        return inner


def _open_list(r: _Reader, lay: _Layout, min_entry: int, what: str) -> tuple[int, _Reader]:
    """Read a list's count (and, >= 4.1, its byte size) and return the reader of its entries."""
    n = r.i32()
    inner = r.sub(r.i32(), what) if lay.sized else r
    if n < 0 or n * min_entry > inner.remaining:
        raise NatNetError(REASON_COUNT, f"{what} count {n} with {inner.remaining} bytes left")
    return n, inner


def _close_list(inner: _Reader, lay: _Layout, what: str) -> None:
    if lay.sized and inner.remaining:
        raise NatNetError(REASON_LIST_SIZE, f"{inner.remaining} unparsed bytes in {what} list")


def _rigid_body(r: _Reader, lay: _Layout) -> RigidBody:
    rid, x, y, z, qx, qy, qz, qw = r.take(_RB_HEAD)
    markers: tuple[RigidBodyMarker, ...] = ()
    if lay.rb_marker_lists:
        m = r.count(12 + 8 * lay.rb_marker_ids_sizes, "rigid-body marker")
        flat = r.array("f", 3 * m)
        positions = [(flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]) for i in range(m)]
        if lay.rb_marker_ids_sizes:
            ids = r.array("i", m)
            sizes = r.array("f", m)
            markers = tuple(
                RigidBodyMarker(p, i, s) for p, i, s in zip(positions, ids, sizes, strict=True)
            )
        else:
            markers = tuple(RigidBodyMarker(p) for p in positions)
    mean_error = r.f32() if lay.rb_mean_error else None
    params = r.u16() if lay.params else None
    return RigidBody(rid, (x, y, z), (qx, qy, qz, qw), mean_error, params, markers)


def _analog_list(r: _Reader, lay: _Layout, what: str) -> tuple[AnalogData, ...]:
    n, inner = _open_list(r, lay, 8, what)
    items = []
    for _ in range(n):
        did = inner.i32()
        n_channels = inner.count(4, f"{what} channel")
        channels = []
        for _ in range(n_channels):
            n_frames = inner.count(4, f"{what} sample")
            channels.append(inner.array("f", n_frames))
        items.append(AnalogData(did, tuple(channels)))
    _close_list(inner, lay, what)
    return tuple(items)


def _parse_frame(r: _Reader, version: tuple[int, ...] | None) -> FrameOfData:
    lay = _layout(version)
    frame_number = r.i32()

    n, inner = _open_list(r, lay, 5, "marker set")
    marker_sets = []
    for _ in range(n):
        name = inner.cstr()
        m = inner.count(12, "marker set marker")
        flat = inner.array("f", 3 * m)
        marker_sets.append(
            MarkerSet(
                name, tuple((flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]) for i in range(m))
            )
        )
    _close_list(inner, lay, "marker set")

    n, inner = _open_list(r, lay, 12, "other marker")
    flat = inner.array("f", 3 * n)
    other_markers = tuple((flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]) for i in range(n))
    _close_list(inner, lay, "other marker")

    n, inner = _open_list(r, lay, lay.rb_size, "rigid body")
    rigid_bodies = tuple(_rigid_body(inner, lay) for _ in range(n))
    _close_list(inner, lay, "rigid body")

    skeletons: list[Skeleton] = []
    if lay.skeletons:
        n, inner = _open_list(r, lay, 8, "skeleton")
        for _ in range(n):
            sid = inner.i32()
            nb = inner.count(lay.rb_size, "skeleton bone")
            skeletons.append(Skeleton(sid, tuple(_rigid_body(inner, lay) for _ in range(nb))))
        _close_list(inner, lay, "skeleton")

    asset_count, asset_data = 0, b""
    if lay.assets:
        asset_count = r.i32()
        inner = r.sub(r.i32(), "asset")
        if asset_count < 0 or (asset_count > 0 and inner.remaining == 0):
            raise NatNetError(REASON_COUNT, f"asset count {asset_count} in {inner.remaining} bytes")
        asset_data = bytes(inner.buf[inner.pos : inner.end])

    labeled: list[LabeledMarker] = []
    if lay.labeled_markers:
        n, inner = _open_list(r, lay, lay.lm_size, "labeled marker")
        for _ in range(n):
            lid, x, y, z, size = inner.take(_LM_HEAD)
            params = inner.u16() if lay.params else None
            residual = inner.f32() if lay.lm_residual else None
            labeled.append(LabeledMarker(lid, (x, y, z), size, params, residual))
        _close_list(inner, lay, "labeled marker")

    force_plates = _analog_list(r, lay, "force plate") if lay.force_plates else ()
    devices = _analog_list(r, lay, "device") if lay.devices else ()

    software_latency = r.f32() if lay.latency else None
    timecode = r.u32()
    timecode_subframe = r.u32()
    timestamp: float | None = None
    if lay.timestamp == "f":
        timestamp = r.f32()
    elif lay.timestamp == "d":
        timestamp = r.take(_F64)[0]
    stamps: tuple[int | None, int | None, int | None] = (None, None, None)
    if lay.stamps:
        stamps = (r.u64(), r.u64(), r.u64())
    precision: tuple[int | None, int | None] = (None, None)
    if lay.sized:
        # docs/natnet.md: whether the 4.1 precision stamp is there is told by what is left.
        left = r.remaining
        if left == 8 + 2 + 4:
            precision = (r.u32(), r.u32())
        elif left != 2 + 4:
            raise NatNetError(REASON_TRAILING, f"{left} bytes after the 4.1 stamps (6 or 14)")
    params = r.u16() if lay.params else None
    if r.remaining != 4:
        if r.remaining < 4:
            raise NatNetError(REASON_TRUNCATED, f"{r.remaining} bytes left for the end tag")
        raise NatNetError(REASON_TRAILING, f"{r.remaining - 4} bytes before the end tag")
    tag = r.i32()
    if tag != 0:
        raise NatNetError(REASON_END_TAG, f"end-of-data tag is {tag:#x}, not 0")

    return FrameOfData(
        frame_number=frame_number,
        marker_sets=tuple(marker_sets),
        other_markers=other_markers,
        rigid_bodies=rigid_bodies,
        skeletons=tuple(skeletons),
        asset_count=asset_count,
        asset_data=asset_data,
        labeled_markers=tuple(labeled),
        force_plates=force_plates,
        devices=devices,
        software_latency=software_latency,
        timecode=timecode,
        timecode_subframe=timecode_subframe,
        timestamp=timestamp,
        stamp_camera_mid_exposure=stamps[0],
        stamp_data_received=stamps[1],
        stamp_transmit=stamps[2],
        precision_timestamp_secs=precision[0],
        precision_timestamp_frac_secs=precision[1],
        params=params,
    )


def _rigid_body_description(r: _Reader, lay: _Layout) -> RigidBodyDescription:
    name = r.cstr() if lay.desc_name else ""
    rid = r.i32()
    parent = r.i32()
    offset = r.vec3()
    orientation = r.quat() if lay.desc_orientation else None
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    if lay.desc_markers:
        m = r.count(16 + lay.desc_marker_names, "rigid-body description marker")
        flat = r.array("f", 3 * m)
        labels = r.array("i", m)
        names: list[str | None] = (
            [r.cstr() for _ in range(m)] if lay.desc_marker_names else [None] * m
        )
        markers = tuple(
            RigidBodyMarkerDescription(
                (flat[3 * i], flat[3 * i + 1], flat[3 * i + 2]), labels[i], names[i]
            )
            for i in range(m)
        )
    return RigidBodyDescription(name, rid, parent, offset, orientation, markers)


def _force_plate_description(r: _Reader) -> OtherDescription:
    fid = r.i32()
    serial = r.cstr()
    # width, length, origin vec3, 12x12 calibration matrix, 4x3 corners
    r.array("f", 2 + 3 + 144 + 12)
    r.i32()  # plate type
    r.i32()  # channel data type
    for _ in range(r.count(1, "force plate channel")):
        r.cstr()
    return OtherDescription(DescriptionType.FORCE_PLATE, fid, serial)


def _device_description(r: _Reader) -> OtherDescription:
    did = r.i32()
    name = r.cstr()
    r.cstr()  # serial number
    r.i32()  # device type
    r.i32()  # channel data type
    for _ in range(r.count(1, "device channel")):
        r.cstr()
    return OtherDescription(DescriptionType.DEVICE, did, name)


def _description(r: _Reader, lay: _Layout, kind: int) -> Description | None:
    """One data description of type ``kind``, or ``None`` if its layout is unknown here."""
    if kind == DescriptionType.MARKER_SET:
        name = r.cstr()
        n = r.count(1, "marker name")
        return MarkerSetDescription(name, tuple(r.cstr() for _ in range(n)))
    if kind == DescriptionType.RIGID_BODY:
        return _rigid_body_description(r, lay)
    if kind == DescriptionType.SKELETON:
        name = r.cstr()
        sid = r.i32()
        n = r.count(20, "skeleton bone description")
        return SkeletonDescription(
            name, sid, tuple(_rigid_body_description(r, lay) for _ in range(n))
        )
    if lay.extended_descriptions:
        if kind == DescriptionType.CAMERA:
            return CameraDescription(r.cstr(), r.vec3(), r.quat())
        if kind == DescriptionType.FORCE_PLATE:
            return _force_plate_description(r)
        if kind == DescriptionType.DEVICE:
            return _device_description(r)
    return None


def _parse_modeldef(r: _Reader, version: tuple[int, ...] | None) -> ModelDefinitions:
    lay = _layout(version)
    n = r.count(4 + 4 * lay.sized, "data description")
    descriptions: list[Description] = []
    skipped: list[int] = []
    for _ in range(n):
        kind = r.i32()
        if lay.sized:
            inner = r.sub(r.i32(), "data description")
            desc = _description(inner, lay, kind)
            if desc is None:
                skipped.append(kind)
                continue
            if inner.remaining:
                raise NatNetError(
                    REASON_LIST_SIZE, f"{inner.remaining} unparsed bytes in description type {kind}"
                )
        else:
            desc = _description(r, lay, kind)
            if desc is None:
                # Without a size an unknown description cannot be stepped over: keep what we have.
                return ModelDefinitions(tuple(descriptions), tuple(skipped), complete=False)
        descriptions.append(desc)
    if r.remaining:
        raise NatNetError(REASON_TRAILING, f"{r.remaining} bytes after the data descriptions")
    return ModelDefinitions(tuple(descriptions), tuple(skipped), complete=True)


def _sender(payload: bytes) -> tuple[str, Version4, Version4]:
    raw_name, *versions = _SENDER.unpack_from(payload, 0)
    name = raw_name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return name, _version4(versions[:4]), _version4(versions[4:])


def _parse_server_info(payload: bytes) -> ServerInfo:
    if len(payload) < _SENDER.size:
        raise NatNetError(REASON_BAD_LENGTH, f"SERVERINFO payload {len(payload)} < {_SENDER.size}")
    name, app_version, natnet_version = _sender(payload)
    if natnet_version[0] < 3:
        return ServerInfo(name, app_version, natnet_version)
    # Extra bytes beyond the documented block are tolerated: refusing them would make the
    # whole handshake fail against a server that appends fields.
    if len(payload) < _SENDER.size + _CONNECTION.size:
        raise NatNetError(
            REASON_BAD_LENGTH,
            f"NatNet >= 3 SERVERINFO payload {len(payload)} lacks connection info",
        )
    freq, port, multicast, *addr = _CONNECTION.unpack_from(payload, _SENDER.size)
    return ServerInfo(
        name,
        app_version,
        natnet_version,
        clock_frequency_hz=freq,
        data_port=port,
        multicast=bool(multicast),
        multicast_address=".".join(str(b) for b in addr),
    )


def _parse_sender_message(payload: bytes, kind: type[Connect] | type[Discovery]) -> Message:
    if not payload:
        return kind()
    if len(payload) < _SENDER.size:
        raise NatNetError(REASON_BAD_LENGTH, f"{kind.__name__} payload {len(payload)} bytes")
    return kind(*_sender(payload))


def _text_until_nul(payload: bytes, what: str) -> str:
    nul = payload.find(b"\0")
    if nul < 0:
        raise NatNetError(REASON_STRING, f"{what} string has no NUL")
    return payload[:nul].decode("utf-8", errors="replace")


def _expect_empty(payload: bytes, message: Message) -> Message:
    if payload:
        raise NatNetError(REASON_BAD_LENGTH, f"{type(message).__name__} has {len(payload)} bytes")
    return message


def parse_packet(datagram: bytes, version: tuple[int, ...] | None = None) -> Message:
    """Decode one NatNet datagram (header included).

    ``version`` is the server's NatNet version (``ServerInfo.natnet_version``); it is required
    for MODELDEF and FRAMEOFDATA only. Raises :class:`NatNetError` for anything malformed:
    ``payload_length != len(datagram) - 4``, counts exceeding the bytes left, 4.1 list sizes
    that disagree with their content, anything but exactly the zero end tag after a frame.
    """
    data = bytes(datagram)
    if len(data) < _HEADER.size:
        raise NatNetError(REASON_TOO_SHORT, f"{len(data)} bytes")
    message_id, payload_length = _HEADER.unpack_from(data, 0)
    if payload_length != len(data) - _HEADER.size:
        raise NatNetError(
            REASON_PAYLOAD_LENGTH,
            f"header says {payload_length} payload bytes, datagram has {len(data) - 4}",
        )
    payload = data[_HEADER.size :]
    try:
        mid = MessageId(message_id)
    except ValueError:
        raise NatNetError(REASON_UNKNOWN_MESSAGE, f"message id {message_id}") from None

    if mid is MessageId.FRAMEOFDATA:
        return _parse_frame(_Reader(data, _HEADER.size, len(data)), version)
    if mid is MessageId.MODELDEF:
        return _parse_modeldef(_Reader(data, _HEADER.size, len(data)), version)
    if mid is MessageId.SERVERINFO:
        return _parse_server_info(payload)
    if mid is MessageId.CONNECT:
        return _parse_sender_message(payload, Connect)
    if mid is MessageId.DISCOVERY:
        return _parse_sender_message(payload, Discovery)
    if mid is MessageId.REQUEST:
        return Request(_text_until_nul(payload, "REQUEST"))
    if mid is MessageId.RESPONSE:
        return Response(payload)
    if mid is MessageId.MESSAGESTRING:
        nul = payload.find(b"\0")
        text = payload[: nul if nul >= 0 else len(payload)]
        return MessageString(text.decode("utf-8", errors="replace"))
    if mid is MessageId.ECHO_REQUEST:
        if len(payload) != _ECHO_REQ.size:
            raise NatNetError(REASON_BAD_LENGTH, f"ECHO request payload {len(payload)} != 8")
        return EchoRequest(*_ECHO_REQ.unpack(payload))
    if mid is MessageId.ECHO_RESPONSE:
        if len(payload) != _ECHO_RESP.size:
            raise NatNetError(REASON_BAD_LENGTH, f"ECHO response payload {len(payload)} != 16")
        return EchoResponse(*_ECHO_RESP.unpack(payload))
    if mid is MessageId.UNRECOGNIZED_REQUEST:
        return UnrecognizedRequest()
    if mid is MessageId.KEEPALIVE:
        return _expect_empty(payload, KeepAlive())
    if mid is MessageId.REQUEST_MODELDEF:
        return _expect_empty(payload, RequestModelDef())
    if mid is MessageId.REQUEST_FRAMEOFDATA:
        return _expect_empty(payload, RequestFrameOfData())
    # DISCONNECT / DISCONNECT_BY_TIMEOUT: payload carries nothing we use
    return Disconnect(by_timeout=mid is MessageId.DISCONNECT_BY_TIMEOUT)


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


def _packet(message_id: int, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    return _HEADER.pack(message_id, len(payload)) + payload


def _cstr(text: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise ValueError(f"NatNet string {text!r} contains NUL")
    return raw + b"\0"


def _sender_block(
    app_name: str, app_version: tuple[int, ...], natnet_version: tuple[int, ...]
) -> bytes:
    raw = app_name.encode("utf-8")
    if len(raw) >= SENDER_NAME_BYTES or b"\0" in raw:
        raise ValueError(f"sender name {app_name!r} must be < {SENDER_NAME_BYTES} bytes, no NUL")
    return _SENDER.pack(raw, *_version4(app_version), *_version4(natnet_version))


def _version4(version: tuple[int, ...]) -> tuple[int, int, int, int]:
    v = (*version, 0, 0, 0, 0)
    return (v[0], v[1], v[2], v[3])


def build_connect(
    app_name: str = "rospo-agents",
    app_version: tuple[int, ...] = (0, 1, 0, 0),
    natnet_version: tuple[int, ...] = (3, 1, 0, 0),
) -> bytes:
    """NAT_CONNECT with the NatNetLib sender block (name, app version, NatNet version)."""
    return _packet(MessageId.CONNECT, _sender_block(app_name, app_version, natnet_version))


def build_discovery(
    app_name: str = "rospo-agents",
    app_version: tuple[int, ...] = (0, 1, 0, 0),
    natnet_version: tuple[int, ...] = (3, 1, 0, 0),
) -> bytes:
    """NAT_DISCOVERY (broadcast to port 1510; servers answer with SERVERINFO)."""
    return _packet(MessageId.DISCOVERY, _sender_block(app_name, app_version, natnet_version))


def build_keepalive() -> bytes:
    """NAT_KEEPALIVE, empty payload."""
    return _packet(MessageId.KEEPALIVE, b"")


def build_request_modeldef() -> bytes:
    """NAT_REQUEST_MODELDEF, empty payload."""
    return _packet(MessageId.REQUEST_MODELDEF, b"")


def build_request_frame_of_data() -> bytes:
    """NAT_REQUEST_FRAMEOFDATA, empty payload."""
    return _packet(MessageId.REQUEST_FRAMEOFDATA, b"")


def build_request(command: str) -> bytes:
    """NAT_REQUEST with a NUL-terminated command string (e.g. ``"FrameRate"``)."""
    return _packet(MessageId.REQUEST, _cstr(command))


def build_response(data: bytes) -> bytes:
    """NAT_RESPONSE carrying ``data`` as is (e.g. ``struct.pack('<f', 120.0)``)."""
    return _packet(MessageId.RESPONSE, bytes(data))


def build_message_string(text: str) -> bytes:
    """NAT_MESSAGESTRING, NUL-terminated."""
    return _packet(MessageId.MESSAGESTRING, _cstr(text))


def build_echo_request(client_stamp: int) -> bytes:
    """NAT_ECHOREQUEST with a u64 client stamp."""
    return _packet(MessageId.ECHO_REQUEST, _ECHO_REQ.pack(client_stamp))


def build_echo_response(client_stamp: int, server_ticks: int) -> bytes:
    """NAT_ECHORESPONSE: the client stamp echoed and the server clock (ticks)."""
    return _packet(MessageId.ECHO_RESPONSE, _ECHO_RESP.pack(client_stamp, server_ticks))


def build_unrecognized_request() -> bytes:
    """NAT_UNRECOGNIZED_REQUEST, empty payload."""
    return _packet(MessageId.UNRECOGNIZED_REQUEST, b"")


def build_disconnect(by_timeout: bool = False) -> bytes:
    """NAT_DISCONNECT (or NAT_DISCONNECTBYTIMEOUT), empty payload."""
    mid = MessageId.DISCONNECT_BY_TIMEOUT if by_timeout else MessageId.DISCONNECT
    return _packet(mid, b"")


def build_server_info(info: ServerInfo) -> bytes:
    """NAT_SERVERINFO; the connection block is written for NatNet >= 3 (defaults for ``None``:
    clock 0, data port 1511, unicast, 239.255.42.99)."""
    payload = _sender_block(info.app_name, info.app_version, info.natnet_version)
    if info.natnet_version[0] >= 3:
        address = info.multicast_address or "239.255.42.99"
        octets = [int(part) for part in address.split(".")]
        if len(octets) != 4 or not all(0 <= o <= 255 for o in octets):
            raise ValueError(f"bad multicast address {address!r}")
        payload += _CONNECTION.pack(
            info.clock_frequency_hz or 0,
            1511 if info.data_port is None else info.data_port,
            1 if info.multicast else 0,
            *octets,
        )
    return _packet(MessageId.SERVERINFO, payload)


def _list(lay: _Layout, n: int, body: bytes) -> bytes:
    return _I32.pack(n) + (_I32.pack(len(body)) if lay.sized else b"") + body


def _f32s(values: tuple[float, ...] | list[float]) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def _build_rigid_body(rb: RigidBody, lay: _Layout) -> bytes:
    out = [_RB_HEAD.pack(rb.id, *rb.position, *rb.orientation)]
    if lay.rb_marker_lists:
        out.append(_I32.pack(len(rb.markers)))
        out.append(_f32s([c for m in rb.markers for c in m.position]))
        if lay.rb_marker_ids_sizes:
            out.append(struct.pack(f"<{len(rb.markers)}i", *(m.id or 0 for m in rb.markers)))
            out.append(_f32s([m.size or 0.0 for m in rb.markers]))
    if lay.rb_mean_error:
        out.append(_F32.pack(rb.mean_error or 0.0))
    if lay.params:
        out.append(_U16.pack(rb.params if rb.params is not None else RIGID_BODY_TRACKING_VALID))
    return b"".join(out)


def _build_analog(items: tuple[AnalogData, ...], lay: _Layout) -> bytes:
    body = []
    for item in items:
        body.append(_I32.pack(item.id) + _I32.pack(len(item.channels)))
        for channel in item.channels:
            body.append(_I32.pack(len(channel)) + _f32s(channel))
    return _list(lay, len(items), b"".join(body))


def build_frame_of_data(frame: FrameOfData, version: tuple[int, ...]) -> bytes:
    """NAT_FRAMEOFDATA in the layout of NatNet ``version`` (2.x, 3.x, 4.1).

    Fields the version does not carry are left out; ones it needs but ``frame`` lacks are
    written as zero (rigid-body params default to "tracking valid"). The precision stamp is
    written only when both its parts are set (4.1+).
    """
    lay = _layout(version)
    out = [_I32.pack(frame.frame_number)]
    out.append(
        _list(
            lay,
            len(frame.marker_sets),
            b"".join(
                _cstr(ms.name)
                + _I32.pack(len(ms.markers))
                + _f32s([c for m in ms.markers for c in m])
                for ms in frame.marker_sets
            ),
        )
    )
    out.append(
        _list(lay, len(frame.other_markers), _f32s([c for m in frame.other_markers for c in m]))
    )
    out.append(
        _list(
            lay,
            len(frame.rigid_bodies),
            b"".join(_build_rigid_body(rb, lay) for rb in frame.rigid_bodies),
        )
    )
    if lay.skeletons:
        out.append(
            _list(
                lay,
                len(frame.skeletons),
                b"".join(
                    _I32.pack(sk.id)
                    + _I32.pack(len(sk.bones))
                    + b"".join(_build_rigid_body(b, lay) for b in sk.bones)
                    for sk in frame.skeletons
                ),
            )
        )
    if lay.assets:
        out.append(
            _I32.pack(frame.asset_count) + _I32.pack(len(frame.asset_data)) + frame.asset_data
        )
    if lay.labeled_markers:
        body = []
        for lm in frame.labeled_markers:
            body.append(_LM_HEAD.pack(lm.id, *lm.position, lm.size))
            if lay.params:
                body.append(_U16.pack(lm.params or 0))
            if lay.lm_residual:
                body.append(_F32.pack(lm.residual or 0.0))
        out.append(_list(lay, len(frame.labeled_markers), b"".join(body)))
    if lay.force_plates:
        out.append(_build_analog(frame.force_plates, lay))
    if lay.devices:
        out.append(_build_analog(frame.devices, lay))
    if lay.latency:
        out.append(_F32.pack(frame.software_latency or 0.0))
    out.append(_U32.pack(frame.timecode) + _U32.pack(frame.timecode_subframe))
    if lay.timestamp is not None:
        out.append(struct.pack("<" + lay.timestamp, frame.timestamp or 0.0))
    if lay.stamps:
        out.append(
            _U64.pack(frame.stamp_camera_mid_exposure or 0)
            + _U64.pack(frame.stamp_data_received or 0)
            + _U64.pack(frame.stamp_transmit or 0)
        )
    if (
        lay.sized
        and frame.precision_timestamp_secs is not None
        and frame.precision_timestamp_frac_secs is not None
    ):
        out.append(
            _U32.pack(frame.precision_timestamp_secs)
            + _U32.pack(frame.precision_timestamp_frac_secs)
        )
    if lay.params:
        out.append(_U16.pack(frame.params or 0))
    out.append(_I32.pack(0))
    return _packet(MessageId.FRAMEOFDATA, b"".join(out))


def _build_rigid_body_description(d: RigidBodyDescription, lay: _Layout) -> bytes:
    out = [_cstr(d.name) if lay.desc_name else b""]
    out.append(_I32.pack(d.id) + _I32.pack(d.parent_id) + _VEC3.pack(*d.offset))
    if lay.desc_orientation:
        out.append(_QUAT.pack(*(d.orientation or (0.0, 0.0, 0.0, 1.0))))
    if lay.desc_markers:
        out.append(_I32.pack(len(d.markers)))
        out.append(_f32s([c for m in d.markers for c in m.position]))
        out.append(struct.pack(f"<{len(d.markers)}i", *(m.active_label for m in d.markers)))
        if lay.desc_marker_names:
            out.extend(_cstr(m.name or "") for m in d.markers)
    return b"".join(out)


def _build_description(d: Description, lay: _Layout) -> tuple[int, bytes]:
    if isinstance(d, MarkerSetDescription):
        body = _cstr(d.name) + _I32.pack(len(d.marker_names)) + b"".join(map(_cstr, d.marker_names))
        return DescriptionType.MARKER_SET, body
    if isinstance(d, RigidBodyDescription):
        return DescriptionType.RIGID_BODY, _build_rigid_body_description(d, lay)
    if isinstance(d, SkeletonDescription):
        body = (
            _cstr(d.name)
            + _I32.pack(d.id)
            + _I32.pack(len(d.bones))
            + b"".join(_build_rigid_body_description(b, lay) for b in d.bones)
        )
        return DescriptionType.SKELETON, body
    if isinstance(d, CameraDescription) and lay.extended_descriptions:
        return DescriptionType.CAMERA, _cstr(d.name) + _VEC3.pack(*d.position) + _QUAT.pack(
            *d.orientation
        )
    raise ValueError(f"cannot build a {type(d).__name__} description for this NatNet version")


def build_model_definitions(defs: ModelDefinitions, version: tuple[int, ...]) -> bytes:
    """NAT_MODELDEF in the layout of NatNet ``version`` (marker sets, rigid bodies, skeletons,
    cameras; from 4.1 every description carries its byte size)."""
    lay = _layout(version)
    out = [_I32.pack(len(defs.descriptions))]
    for d in defs.descriptions:
        kind, body = _build_description(d, lay)
        out.append(_I32.pack(kind) + (_I32.pack(len(body)) if lay.sized else b"") + body)
    return _packet(MessageId.MODELDEF, b"".join(out))


def build_packet(message: Message, version: tuple[int, ...] | None = None) -> bytes:
    """Encode any :data:`Message`; ``version`` is needed for MODELDEF and FRAMEOFDATA."""
    if isinstance(message, FrameOfData):
        return build_frame_of_data(message, version_key(version))
    if isinstance(message, ModelDefinitions):
        return build_model_definitions(message, version_key(version))
    if isinstance(message, ServerInfo):
        return build_server_info(message)
    if isinstance(message, Connect):
        return build_connect(message.app_name, message.app_version, message.natnet_version)
    if isinstance(message, Discovery):
        return build_discovery(message.app_name, message.app_version, message.natnet_version)
    if isinstance(message, Request):
        return build_request(message.command)
    if isinstance(message, Response):
        return build_response(message.data)
    if isinstance(message, MessageString):
        return build_message_string(message.text)
    if isinstance(message, EchoRequest):
        return build_echo_request(message.client_stamp)
    if isinstance(message, EchoResponse):
        return build_echo_response(message.client_stamp, message.server_ticks)
    if isinstance(message, KeepAlive):
        return build_keepalive()
    if isinstance(message, RequestModelDef):
        return build_request_modeldef()
    if isinstance(message, RequestFrameOfData):
        return build_request_frame_of_data()
    if isinstance(message, UnrecognizedRequest):
        return build_unrecognized_request()
    if isinstance(message, Disconnect):
        return build_disconnect(message.by_timeout)
    raise TypeError(f"not a NatNet message: {type(message).__name__}")


def is_finite_pose(rb: RigidBody) -> bool:
    """True when the rigid body's position and quaternion are all finite numbers."""
    return all(math.isfinite(c) for c in (*rb.position, *rb.orientation))
