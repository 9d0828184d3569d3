"""Zenoh samples handed to **one consumer thread**, with no event loop in between.

For a process whose whole job is to react to a few topics at a high rate (an agent: its
measurement and its neighbours' shares, 1 500 samples a second). A blocking `get` wakes on a
futex, where an asyncio loop pays a self-pipe write, an epoll wake-up and a pipe read per sample.

Quiet subscriptions. Waking the consumer is most of what a sample costs it: the thread is
scheduled in, takes the GIL from the callback thread, runs a few microseconds of Python and
sleeps again. An agent needs its neighbours' shares only when it steps, on its next measurement,
so their samples can wait in a side queue without waking anyone — unless the consumer says it is
waiting for them (`get(..., quiet_wakes=True)`: a measurement is held until the neighbours'
previous shares are in). That turns three wake-ups per tick into one.

The Zenoh callbacks only copy the sample and queue it; the consumer publishes from its own
thread, never from a callback. Keep the inbox referenced: Zenoh undeclares subscribers when they
are garbage-collected.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import time
from collections import Counter, deque
from typing import Any

import zenoh

from transport.bridge import DEFAULT_MAX_PENDING, Received

log = logging.getLogger(__name__)

_WAKE = ("", None)  # a quiet sample arrived while the consumer was waiting for one


class ThreadInbox:
    """Samples of several subscriptions for one consumer thread.

    Items: ``(tag, Received)`` for data, ``(tag, (key, alive))`` for liveliness changes. Loud
    items (the default) wake the consumer; quiet ones wake it only while it waits for them.
    Both queues are FIFO; quiet items that are waiting when a loud one is taken come out first,
    so the order between the two kinds is the arrival order up to one wake-up.
    """

    def __init__(self, max_pending: int = DEFAULT_MAX_PENDING) -> None:
        self._loud: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._quiet: deque[tuple[str, Any]] = deque()
        # Set by the consumer while it blocks for quiet items. The producer appends then tests
        # it; the consumer sets it then tests the queue: one of them always sees the other.
        self._quiet_waiter = False
        self._held: tuple[str, Any] | None = None  # a loud item taken while quiet ones waited
        self._max_pending = max_pending
        self._subscribers: list[Any] = []
        self.closed = False
        self.dropped: Counter[str] = Counter()

    def subscribe(self, session: zenoh.Session, key_expr: str, tag: str, *,
                  quiet: bool = False) -> None:
        """Deliver the samples of `key_expr` as ``(tag, Received)``."""
        put = self._put_quiet if quiet else self._put
        put_kind, time_ns = zenoh.SampleKind.PUT, time.time_ns

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == put_kind:
                    put(tag, Received(str(sample.key_expr), sample.payload.to_bytes(), time_ns()))
            except Exception:
                self.dropped["hand-off error"] += 1

        self._subscribers.append(session.declare_subscriber(key_expr, on_sample))

    def watch_alive(self, session: zenoh.Session, key_expr: str, tag: str) -> None:
        """Deliver liveliness changes under `key_expr` (tokens already alive first) as
        ``(tag, (key, alive))``."""
        put, put_kind = self._put, zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                put(tag, (str(sample.key_expr), sample.kind == put_kind))
            except Exception:
                self.dropped["hand-off error"] += 1

        self._subscribers.append(session.liveliness().declare_subscriber(
            key_expr, on_sample, history=True))

    def _admit(self) -> bool:
        if self.closed:
            self.dropped["closed"] += 1
            return False
        if self._loud.qsize() + len(self._quiet) >= self._max_pending:
            self.dropped["backlog full"] += 1
            return False
        return True

    def _put(self, tag: str, item: Any) -> None:
        if self._admit():
            self._loud.put((tag, item))

    def _put_quiet(self, tag: str, item: Any) -> None:
        if self._admit():
            self._quiet.append((tag, item))
            if self._quiet_waiter:
                self._loud.put(_WAKE)

    def get(self, timeout: float | None, *, quiet_wakes: bool = False) -> tuple[str, Any] | None:
        """The next item, or None after `timeout` seconds (consumer thread only).

        With `quiet_wakes`, a quiet item ends the wait too.
        """
        quiet = self._quiet
        if quiet:
            return quiet.popleft()
        held, self._held = self._held, None
        if held is not None:
            return held
        if quiet_wakes and (timeout is None or timeout > 0):
            self._quiet_waiter = True
            try:
                if quiet:
                    return quiet.popleft()
                item = self._take(timeout)
            finally:
                self._quiet_waiter = False
        else:
            item = self._take(timeout)
        if item is _WAKE:
            item = None
        if quiet:
            # Quiet items that came in while we slept arrived before `item` was taken.
            self._held = item
            return quiet.popleft()
        return item

    def _take(self, timeout: float | None) -> tuple[str, Any] | None:
        try:
            return self._loud.get(timeout=timeout) if timeout is None or timeout > 0 \
                else self._loud.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        """Undeclare every subscriber; later samples are dropped as "closed"."""
        self.closed = True
        for sub in self._subscribers:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subscribers.clear()
