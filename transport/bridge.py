"""Hand-off from Zenoh's callback threads into an asyncio loop, liveliness, and publishing.

A process with one consumer thread and no loop uses `transport.inbox` instead.

Zenoh runs subscriber callbacks on its own threads; a slow callback there stalls unrelated
topics, and calling Zenoh from inside one can deadlock. So the callbacks installed here only
copy what they need (key, payload bytes, a receive timestamp), append it to a bounded pending
queue and, if no drain is scheduled yet, wake the loop with ``loop.call_soon_threadsafe``.
They never decode, never block, and never let an exception escape into Zenoh's thread: items
that cannot be handed off (loop closed, backlog full) are dropped and counted per reason.

Decoding happens on the asyncio side (:func:`transport.codec.decode_or_count`).
Keep references to what these functions return: Zenoh undeclares publishers, subscribers and
liveliness tokens when they are garbage-collected.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh

from transport import codec

log = logging.getLogger(__name__)

DEFAULT_MAX_PENDING = 10_000

T = TypeVar("T")


@dataclass(slots=True, init=False)
class Received:
    """One sample as handed over from Zenoh: key, raw payload, receive wall time (ns)."""

    key: str
    payload: bytes
    rx_ns: int  # time.time_ns() when handed over: MCAP log_time, latency vs `wall`

    # Written out, not generated: a compiled build compiles it (an agent builds three a tick).
    def __init__(self, key: str, payload: bytes, rx_ns: int) -> None:
        self.key = key
        self.payload = payload
        self.rx_ns = rx_ns

    @staticmethod
    def of(sample: zenoh.Sample, key: str = "") -> Received:
        """The sample's key and payload, received now. A subscriber to an exact key passes it as
        `key`, which spares reading (formatting) the sample's own."""
        return Received(key or str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())


class _Handoff(Generic[T]):
    """Thread-safe, bounded hand-off of items from producer threads into one asyncio loop.

    ``push`` runs on a Zenoh thread, ``_drain`` on the loop. At most one drain is scheduled at
    a time, so a burst of samples costs one loop wake-up rather than one per sample. The order
    of operations (``push``: append then test the flag; ``_drain``: clear the flag then pop)
    guarantees that no item is left behind without a drain scheduled.
    """

    def __init__(
        self, loop: asyncio.AbstractEventLoop, deliver: Callable[[T], Any], max_pending: int
    ) -> None:
        self._loop = loop
        self._deliver = deliver
        self._max_pending = max_pending
        self._pending: deque[T] = deque()
        self._scheduled = False
        self.closed = False
        self.handed_off = 0
        # One counter per side so that no counter is updated by two threads.
        self.producer_drops: Counter[str] = Counter()
        self.delivery_drops: Counter[str] = Counter()

    def push(self, item: T) -> None:
        """Queue ``item`` for the loop (any thread; never blocks, never raises)."""
        try:
            if self.closed:
                self.producer_drops["closed"] += 1
                return
            if self._loop.is_closed():
                self._drop_all("loop closed", 1)
                return
            if len(self._pending) >= self._max_pending:
                self.producer_drops["backlog full"] += 1
                return
            self._pending.append(item)
            self.handed_off += 1
            if not self._scheduled:
                self._scheduled = True
                try:
                    self._loop.call_soon_threadsafe(self._drain)
                except RuntimeError:  # the loop closed between the test and the call
                    self._scheduled = False
                    self._drop_all("loop closed", 0)
        except Exception:
            # Nothing may escape into Zenoh's thread; an error here is a bug worth one log line.
            self.producer_drops["hand-off error"] += 1
            if self.producer_drops["hand-off error"] == 1:
                log.exception("hand-off to the asyncio loop failed")

    def _drop_all(self, reason: str, extra: int) -> None:
        n = len(self._pending) + extra
        self._pending.clear()
        if n:
            self.producer_drops[reason] += n

    def drain_and_close(self, budget_s: float | None = None) -> None:
        """Deliver what is still pending, then refuse further items (loop thread only). With a
        `budget_s`, stop delivering after that long: the rest is dropped, counted "stopped"
        (a loaded machine's backlog must not hold up a stop)."""
        if budget_s is None:
            self._drain()
        else:
            deadline = time.monotonic() + budget_s
            pending, deliver = self._pending, self._deliver
            while pending and time.monotonic() < deadline:
                for _ in range(min(len(pending), 256)):
                    try:
                        deliver(pending.popleft())
                    except asyncio.QueueFull:
                        self.delivery_drops["queue full"] += 1
            if pending:
                self.delivery_drops["stopped"] += len(pending)
                pending.clear()
        self.closed = True

    def _drain(self) -> None:
        self._scheduled = False
        pending = self._pending
        deliver = self._deliver
        # Only what is queued now: items arriving meanwhile get their own drain, so a flood
        # cannot keep the loop in here forever.
        for _ in range(len(pending)):
            item = pending.popleft()
            if self.closed:
                self.delivery_drops["closed"] += 1
                continue
            try:
                deliver(item)
            except asyncio.QueueFull:
                self.delivery_drops["queue full"] += 1
            except Exception:
                self.delivery_drops["callback error"] += 1
                if self.delivery_drops["callback error"] == 1:
                    log.exception("delivery callback raised (further errors only counted)")

    @property
    def dropped(self) -> dict[str, int]:
        return dict(self.producer_drops + self.delivery_drops)


class Subscription:
    """A Zenoh subscriber (data or liveliness) bridged into an asyncio loop.

    Keep it referenced for as long as samples are wanted; ``close()`` (or ``with``) undeclares.
    """

    def __init__(self, key_expr: str, handoff: _Handoff[Any]) -> None:
        self.key_expr = key_expr
        self._handoff = handoff
        self._subscriber: Any = None

    @property
    def received(self) -> int:
        """Samples handed off to the loop so far."""
        return self._handoff.handed_off

    @property
    def dropped(self) -> dict[str, int]:
        """Samples dropped so far, per reason (loop closed, backlog full, queue full, ...)."""
        return self._handoff.dropped

    def close(self, *, drain: bool = False, budget_s: float | None = None) -> None:
        """Undeclare the Zenoh subscriber and stop delivering (idempotent).

        With ``drain`` (call from the loop thread) samples already handed off are delivered
        first (for at most ``budget_s`` if given; the rest are counted as ``"stopped"``);
        without, they are dropped and counted as ``"closed"``.
        """
        subscriber, self._subscriber = self._subscriber, None
        if subscriber is not None:
            # ZError: the session is already closed, nothing is left to undeclare.
            with contextlib.suppress(zenoh.ZError):
                subscriber.undeclare()
        if drain:
            self._handoff.drain_and_close(budget_s)
        else:
            self._handoff.closed = True

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _deliverer(target: asyncio.Queue[Received] | Callable[[Received], Any]) -> Callable:
    if isinstance(target, asyncio.Queue):
        return target.put_nowait
    if callable(target):
        return target
    raise TypeError(f"expected an asyncio.Queue or a callable, got {type(target).__name__}")


def subscribe_to_queue(
    session: zenoh.Session,
    key_expr: str,
    loop: asyncio.AbstractEventLoop,
    queue_or_callback: asyncio.Queue[Received] | Callable[[Received], Any],
    *,
    max_pending: int = DEFAULT_MAX_PENDING,
) -> Subscription:
    """Subscribe to ``key_expr``; deliver every sample as a :class:`Received` in ``loop``.

    The target is an :class:`asyncio.Queue` (``put_nowait``; a full queue drops and counts) or a
    callable run in the loop thread. Delete samples are ignored. Call from any thread except a
    Zenoh callback.
    """
    handoff: _Handoff[Received] = _Handoff(loop, _deliverer(queue_or_callback), max_pending)
    push = handoff.push
    put = zenoh.SampleKind.PUT

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            if sample.kind != put:
                handoff.producer_drops["delete sample"] += 1
                return
            push(Received.of(sample))
        except Exception:
            handoff.producer_drops["hand-off error"] += 1

    sub = Subscription(key_expr, handoff)
    sub._subscriber = session.declare_subscriber(key_expr, on_sample)
    return sub


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token; the caller keeps it (dropping it means "gone")."""
    return session.liveliness().declare_token(key)


def watch_alive(
    session: zenoh.Session,
    key_expr: str,
    loop: asyncio.AbstractEventLoop,
    on_change: Callable[[str, bool], Any],
    *,
    history: bool = True,
    max_pending: int = DEFAULT_MAX_PENDING,
) -> Subscription:
    """Call ``on_change(key, alive)`` in ``loop`` whenever a token under ``key_expr`` appears or
    disappears (a crashed or killed process's token disappears when Zenoh loses its session).

    With ``history`` the tokens already alive are reported at once.
    """

    def deliver(item: tuple[str, bool]) -> None:
        on_change(*item)

    handoff: _Handoff[tuple[str, bool]] = _Handoff(loop, deliver, max_pending)
    push = handoff.push
    put = zenoh.SampleKind.PUT

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            push((str(sample.key_expr), sample.kind == put))
        except Exception:
            handoff.producer_drops["hand-off error"] += 1

    sub = Subscription(key_expr, handoff)
    sub._subscriber = session.liveliness().declare_subscriber(
        key_expr, on_sample, history=history
    )
    return sub


class Publisher:
    """A Zenoh publisher for one key that encodes (and validates) messages of one kind."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        kind: str,
        *,
        express: bool | None = None,
        priority: zenoh.Priority | None = None,
        congestion_control: zenoh.CongestionControl | None = None,
        validate: bool = True,
    ) -> None:
        if kind not in codec.KINDS:
            raise codec.MessageError(f"unknown kind {kind!r}")
        self.key = key
        self.kind = kind
        self.sent = 0
        self.validate = validate
        # BLOCK rather than Zenoh's default DROP: a run's messages are its data (the estimators'
        # consensus breaks on a silently dropped share); on loopback the queue only fills when
        # the host is starved, and then waiting is the right thing.
        if congestion_control is None:
            congestion_control = zenoh.CongestionControl.BLOCK
        self._publisher: Any = session.declare_publisher(
            key, express=express, priority=priority, congestion_control=congestion_control
        )

    def put_batch(self, msgs: list[dict[str, Any]]) -> None:
        """Send ``msgs`` (oldest first) in as few samples as the codec's batches allow: one
        version-1 sample for a single message (codec.encode_batch)."""
        if self._publisher is None:
            raise RuntimeError(f"publisher for {self.key!r} is closed")
        for payload in codec.encode_batch(self.kind, msgs, validate_first=self.validate):
            self._publisher.put(payload)
        self.sent += len(msgs)

    def put(self, msg: Mapping[str, Any]) -> None:
        """Encode ``msg`` (:class:`codec.MessageError` if it does not fit its schema) and send."""
        if self._publisher is None:
            raise RuntimeError(f"publisher for {self.key!r} is closed")
        self._publisher.put(codec.encode(self.kind, msg, validate_first=self.validate))
        self.sent += 1

    @property
    def matched(self) -> bool:
        """Whether at least one subscriber currently matches this key."""
        return bool(self._publisher.matching_status.matching)

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        publisher, self._publisher = self._publisher, None
        if publisher is not None:
            with contextlib.suppress(zenoh.ZError):
                publisher.undeclare()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
