"""MCAP recordings of a run (docs/design.md, "Files (contract)": Recording).

Layout of a recording:

- one channel per key expression (topic = the Zenoh key, e.g. ``rospo/agent/2/estimate``),
  created on the key's first message; messages JSON-encoded (``message_encoding="json"``)
  with a JSON Schema per message kind (schema encoding ``"jsonschema"``, name
  ``rospo.<kind>``), so Foxglove opens and plots them as they are;
- one MCAP message per tick: a batch (codec version 2) is stored item by item;
- ``log_time`` = receive wall time (ns since the Unix epoch; live, the recorder's drain that
  took the sample, at most ``drain_interval_s`` after it arrived); ``publish_time`` = the message's
  rig time ``t`` in ns when it has one (else the receive time); ``sequence`` = tick ``k``;
- liveliness changes on the token's own key (schema ``rospo.alive``: ``{"alive": bool}``);
- payloads that failed to decode, or arrived on a key outside the contract, on the
  :data:`REJECTED_TOPIC` channel (schema ``rospo.rejected``: key, reason, size, the first
  :data:`REJECTED_KEEP_BYTES` bytes in hex) — kept rather than only counted, because a
  recording is where one looks for what a misbehaving sender actually sent;
- the run's configuration in a metadata record :data:`CONFIG_METADATA`, and the run summary in
  :data:`SUMMARY_METADATA` when the run ends cleanly. Metadata values are strings; non-string
  values given to the recorder are stored as JSON text.

Killed runs: messages go into small chunks, each finished and handed to the OS at least every
``flush_interval_s`` (0.25 s) or ``flush_every`` messages, so a SIGKILLed run leaves a file whose
every flushed chunk reads back (:func:`read_recording` stops cleanly at the torn tail).
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import zenoh
from mcap.exceptions import InvalidMagic
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from agents.formats.wire import share_as_version_1
from transport import codec, keys
from transport.bridge import Received
from transport.polled import PolledSubscription

log = logging.getLogger(__name__)

CONFIG_METADATA = "rospo.config"
SUMMARY_METADATA = "rospo.summary"
REJECTED_TOPIC = "rejected"
REJECTED_KEEP_BYTES = 1024
ALIVE_KIND = "alive"
REJECTED_KIND = "rejected"

DEFAULT_FLUSH_INTERVAL_S = 0.25  # a SIGKILLed run loses at most ~this, plus the loop's lateness
DEFAULT_FLUSH_EVERY = 2000
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_DRAIN_INTERVAL_S = 0.05  # the recorder thread takes what arrived this often
# Samples (a batch is one) waiting between two drains: ~13 s of a line4 run at batch 4, so only
# a recorder starved for that long loses any (counted).
DEFAULT_RING_CAPACITY = 20_000
DRAIN_LIMIT = 2_000  # samples per drain: a stop waits for at most one such drain
# A record longer than this in a recording is corruption, not data (our chunks are ~256 KiB).
_RECORD_SIZE_LIMIT = 256 * 1024 * 1024

try:  # ~10x faster than the standard library on our float-heavy messages (4 900 a second)
    import orjson

    _json_options = orjson.OPT_NON_STR_KEYS

    def _to_json(msg: Mapping[str, Any]) -> bytes:
        """Compact JSON; a non-finite float (only in an unknown extra key) is stored as null."""
        return orjson.dumps(msg, option=_json_options)
except ImportError:  # a platform without a wheel: the standard library, same JSON
    _json_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode

    def _to_json(msg: Mapping[str, Any]) -> bytes:
        """Compact JSON; a non-finite float (only in an unknown extra key) is refused."""
        return _json_encode(msg).encode()

_EXTRA_SCHEMAS: dict[str, dict[str, Any]] = {
    ALIVE_KIND: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "rospo.alive",
        "type": "object",
        "properties": {"alive": {"type": "boolean"}},
        "required": ["alive"],
    },
    REJECTED_KIND: {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "rospo.rejected",
        "type": "object",
        "properties": {
            "key": {"type": "string"},
            "reason": {"type": "string"},
            "size": {"type": "integer", "minimum": 0},
            "payload_hex": {"type": "string", "description": "first bytes of the payload"},
        },
        "required": ["key", "reason", "size", "payload_hex"],
    },
}


def _schema_for(kind: str) -> dict[str, Any]:
    extra = _EXTRA_SCHEMAS.get(kind)
    return extra if extra is not None else codec.json_schema(kind)


def _as_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """Metadata records hold str -> str; other values are stored as JSON text."""
    out = {}
    for key, value in data.items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, default=str)
    return out


def _version(dist: str) -> str:
    try:
        return importlib_metadata.version(dist)
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _versions() -> dict[str, str]:
    return {
        "rospo-agents": _version("rospo-agents"),
        "eclipse-zenoh": _version("eclipse-zenoh"),
        "mcap": _version("mcap"),
        "python": sys.version.split()[0],
    }


class RecordingError(Exception):
    """A recording file cannot be created or is not a recording (one-line message)."""


class Recorder:
    """Writes an MCAP recording incrementally (one writer thread: the caller's).

    ``config`` goes into the :data:`CONFIG_METADATA` record at once (with a ``versions`` entry
    added unless given). Use as a context manager or call :meth:`close`; ``close(summary)``
    adds the :data:`SUMMARY_METADATA` record first.
    """

    def __init__(
        self,
        path: str | Path,
        config: Mapping[str, Any],
        *,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        flush_every: int = DEFAULT_FLUSH_EVERY,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self.flush_every = flush_every
        self._clock = clock
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise RecordingError(
                f"cannot create recording {str(self.path)!r}: {exc.strerror}"
            ) from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(library=f"rospo-agents {_version('rospo-agents')}; {LIBRARY_IDENTIFIER}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.written = 0  # messages accepted by write()
        self.flushed = 0  # messages handed to the OS (survive a kill of this process)
        self.rejects = codec.RejectCounter("recorded message")
        self._last_flush = clock()
        full_config = dict(config)
        full_config.setdefault("versions", _versions())
        self.add_metadata(CONFIG_METADATA, full_config)

    # -- writing ----------------------------------------------------------------------------

    def _channel(self, topic: str, kind: str) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            schema_id = self._schemas.get(kind)
            if schema_id is None:
                data = json.dumps(_schema_for(kind)).encode()
                schema_id = self._writer.register_schema(f"rospo.{kind}", "jsonschema", data)
                self._schemas[kind] = schema_id
            channel_id = self._writer.register_channel(
                topic, "json", schema_id, metadata={"kind": kind}
            )
            self._channels[topic] = channel_id
        return channel_id

    def write(self, topic: str, kind: str, msg: Mapping[str, Any], log_time_ns: int) -> bool:
        """Record ``msg`` (a decoded ``kind`` message, or an ``alive``/``rejected`` record) on
        channel ``topic``; False (counted in ``rejects``) if it cannot be stored as JSON."""
        if self._closed:
            self.rejects.add("recorder closed", topic)
            return False
        try:
            data = _to_json(msg)
        except (TypeError, ValueError) as exc:
            # Only unknown extra keys can get here (validated fields are finite numbers, ...).
            self.rejects.add(f"{kind}: not JSON-serialisable", f"{topic}: {exc}")
            return False
        t = msg.get("t")
        if t.__class__ in (float, int) and 0 <= t < 1.8e10:
            publish_time = int(t * 1e9)
        else:
            publish_time = log_time_ns
        k = msg.get("k")
        sequence = k & 0xFFFFFFFF if k.__class__ is int and k >= 0 else 0
        self._writer.add_message(
            self._channel(topic, kind), log_time_ns, data, publish_time, sequence
        )
        self.written += 1
        if (
            self.written - self.flushed >= self.flush_every
            or self._clock() - self._last_flush >= self.flush_interval_s
        ):
            self.flush()
        return True

    def write_alive(self, key: str, alive: bool, log_time_ns: int) -> bool:
        """Record a liveliness change of token ``key``."""
        return self.write(key, ALIVE_KIND, {"alive": alive}, log_time_ns)

    def write_rejected(self, key: str, reason: str, payload: bytes, log_time_ns: int) -> bool:
        """Record a payload that was refused (bad payload or key outside the contract)."""
        record = {
            "key": key,
            "reason": reason,
            "size": len(payload),
            "payload_hex": payload[:REJECTED_KEEP_BYTES].hex(),
        }
        return self.write(REJECTED_TOPIC, REJECTED_KIND, record, log_time_ns)

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record (written and flushed at once)."""
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")
        self._writer.add_metadata(name, _as_strings(data))
        self._file.flush()

    def flush(self) -> None:
        """Finish the current chunk and hand everything written so far to the OS."""
        if self._closed:
            return
        self._writer.flush()
        self.flushed = self.written
        self._last_flush = self._clock()

    def flush_if_due(self) -> None:
        """Flush if the flush interval has passed with messages waiting (call when idle)."""
        waiting = self.written > self.flushed
        if waiting and self._clock() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Add the summary metadata if given, write the MCAP summary section, close the file."""
        if self._closed:
            return
        try:
            if summary is not None:
                self.add_metadata(SUMMARY_METADATA, summary)
            self._writer.finish()
            self.flushed = self.written
        finally:
            self._closed = True
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# --- recording a live run ------------------------------------------------------------------------


class ZenohRecording:
    """Records every message of a namespace from Zenoh into a :class:`Recorder`, on a thread of
    its own.

    Off the caller's loop: the recorder's thread takes the samples out of one polled
    subscription (:mod:`transport.polled`: no callback per sample) every ``drain_interval_s``,
    decodes them with the codec (rejected ones go to the :data:`REJECTED_TOPIC` channel and are
    counted in ``rejects``) and writes them; a sample's ``log_time`` is the time of the drain
    that took it (at most ``drain_interval_s`` after its arrival). The caller's loop — the live
    table, the children's supervision — does no recording work at all.
    """

    def __init__(
        self,
        session: zenoh.Session,
        ns: str,
        recorder: Recorder,
        *,
        drain_interval_s: float = DEFAULT_DRAIN_INTERVAL_S,
        capacity: int = DEFAULT_RING_CAPACITY,
    ) -> None:
        self.ns = keys.validate_namespace(ns)
        self.recorder = recorder
        self.rejects = codec.RejectCounter("recorded payload")
        self._interval = drain_interval_s
        # The recorder is the thread's; close() and add_metadata() take it over under the lock.
        self._lock = threading.Lock()
        self._errors = 0
        self.largest_backlog = 0  # samples taken by one drain: how far behind the recorder fell
        self._alive_events: deque[tuple[str, bool, int]] = deque()
        self._data = PolledSubscription(session, keys.all_keys_wildcard(ns), capacity)
        put_kind = zenoh.SampleKind.PUT

        def on_alive(sample: zenoh.Sample) -> None:  # rare: a callback is fine here
            self._alive_events.append((str(sample.key_expr), sample.kind == put_kind,
                                       time.time_ns()))

        self._alive: Any = session.liveliness().declare_subscriber(
            keys.alive_wildcard(ns), on_alive, history=True)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stopping.is_set():
            with self._lock:
                taken = self._drain(limit=DRAIN_LIMIT)
            if taken < DRAIN_LIMIT:  # caught up: wait for more; else go on (a stop may come)
                self._stopping.wait(self._interval)

    def _drain(self, *, limit: int | None = None, deadline: float | None = None) -> int:
        """Write what waits (at most `limit` samples; until `deadline`, the rest counted but
        not written); returns how many samples were taken."""
        taken = 0
        try:
            events = self._alive_events
            while events:
                key, alive, t_ns = events.popleft()
                self.recorder.write_alive(key, alive, t_ns)
            taken = self._data.poll(self._on_sample, limit=limit, deadline=deadline)
            self.largest_backlog = max(self.largest_backlog, taken)
            self.recorder.flush_if_due()
        except Exception:
            # A disk error, say: the run goes on; the recording is as good as what was flushed.
            self._errors += 1
            if self._errors == 1:
                log.exception("recording: writing failed (further errors only counted)")
        return taken

    def _on_sample(self, item: Received) -> None:
        try:
            kind, _agent = keys.parse_key(self.ns, item.key)
        except keys.KeyExprError:
            kind = ""
        if kind not in keys.PAYLOAD_KINDS:
            self.rejects.add("unknown key", item.key)
            self.recorder.write_rejected(item.key, "unknown key", item.payload, item.rx_ns)
            return
        try:
            msgs = codec.decode_batch(kind, item.payload)
        except codec.MessageError as exc:
            reason = f"{kind}: {exc.reason}"
            self.rejects.add(reason, item.key)
            self.recorder.write_rejected(item.key, reason, item.payload, item.rx_ns)
            return
        if kind == "share":  # JSON has no bytes: packed ledger sums as lists (version 1)
            try:
                msgs = [share_as_version_1(msg) for msg in msgs]
            except ValueError as exc:
                self.rejects.add(f"share: {exc}", item.key)
                self.recorder.write_rejected(item.key, f"share: {exc}", item.payload, item.rx_ns)
                return
        for msg in msgs:  # a batch's ticks one by one: readers only ever see version 1
            self.recorder.write(item.key, kind, msg, item.rx_ns)

    @property
    def dropped(self) -> dict[str, int]:
        """Samples not written, per reason ("ring full": the recorder fell behind and the
        oldest may be lost; "stopped": still waiting when the stop's budget ran out; "write
        error")."""
        out = dict(self._data.dropped)
        if self._errors:
            out["write error"] = self._errors
        return out

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record now (any thread)."""
        with self._lock:
            self.recorder.add_metadata(name, data)

    def close(self, summary: Mapping[str, Any] | None = None,
              budget_s: float | None = None) -> None:
        """Stop recording and finish the file. What already arrived is written first — for at
        most `budget_s` if given; the rest is dropped and counted (``dropped["stopped"]``)."""
        self._stopping.set()
        self._thread.join(timeout=None if budget_s is None else budget_s)
        with self._lock:
            self._drain(deadline=None if budget_s is None else time.monotonic() + budget_s)
            self._data.close()
            with contextlib.suppress(zenoh.ZError):
                self._alive.undeclare()
            lost = self.dropped.get("stopped", 0)
            log.info("recording: %d messages written; at most %d samples waited for a drain",
                     self.recorder.written, self.largest_backlog)
            if lost:
                log.warning("recording: %d messages that arrived before the stop were not "
                            "written (the machine was behind)", lost)
            self.recorder.close(summary)

    def __enter__(self) -> ZenohRecording:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def record_from_zenoh(
    session: zenoh.Session,
    ns: str,
    path: str | Path,
    config: Mapping[str, Any],
    *,
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
    drain_interval_s: float = DEFAULT_DRAIN_INTERVAL_S,
) -> ZenohRecording:
    """Start recording namespace ``ns`` to ``path`` (on a thread of its own).

    Returns the running :class:`ZenohRecording`; ``close(summary)`` ends it.
    """
    recorder = Recorder(path, config, flush_interval_s=flush_interval_s)
    try:
        return ZenohRecording(session, ns, recorder, drain_interval_s=drain_interval_s)
    except BaseException:
        recorder.close()
        raise


# --- reading -------------------------------------------------------------------------------------


def _records(path: str | Path, emit_chunks: bool) -> Iterator[Any]:
    """MCAP records of ``path`` in file order, ending quietly where a killed writer stopped."""
    with Path(path).open("rb") as f:
        reader = StreamReader(
            f, emit_chunks=emit_chunks, validate_crcs=True, record_size_limit=_RECORD_SIZE_LIMIT
        )
        started = False
        try:
            for record in reader.records:
                started = True
                yield record
        except InvalidMagic:
            if not started:
                raise RecordingError(f"{str(path)!r} is not an MCAP file") from None
            log.warning("recording %s: bad closing magic", path)
        except Exception as exc:
            # A torn tail shows up as EndOfFile, a short struct, a CRC mismatch or a zstd
            # error depending on where the cut fell; everything before it is intact.
            log.warning("recording %s ends early (%s: %s): was the run killed?",
                        path, type(exc).__name__, exc)


def read_recording(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, message)`` for every message of a recording, in file order.

    Tolerates a truncated file (a killed run): reading stops at the first incomplete chunk.
    """
    topics: dict[int, str] = {}
    for record in _records(path, emit_chunks=False):
        if isinstance(record, Message):
            topic = topics.get(record.channel_id)
            if topic is None:
                log.warning("recording %s: message on unknown channel %d", path, record.channel_id)
                continue
            try:
                msg = json.loads(record.data)
            except ValueError:
                log.warning("recording %s: undecodable message on %s", path, topic)
                continue
            yield topic, record.log_time, msg
        elif isinstance(record, Channel):
            topics[record.id] = record.topic


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Metadata records of a recording by name (a later record of a name wins)."""
    found: dict[str, dict[str, str]] = {}
    for record in _records(path, emit_chunks=True):
        if isinstance(record, Metadata):
            found[record.name] = dict(record.metadata)
    return found


def read_config(path: str | Path) -> dict[str, str]:
    """The run configuration stored in a recording (empty if absent)."""
    return read_metadata(path).get(CONFIG_METADATA, {})
