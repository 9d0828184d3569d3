"""Zenoh samples handed to **one consumer thread**, with no event loop in between.

For a process whose whole job is to react to a few topics at a high rate (an agent: its
measurement and its neighbours' shares, 1 500 samples a second). A blocking `take` wakes on a
futex, where an asyncio loop pays a self-pipe write, an epoll wake-up and a pipe read per sample.

Quiet subscriptions. Most of what a sample costs is waking threads: Zenoh's network thread
hands it to a callback thread, which takes the GIL, runs our few microseconds of Python and
wakes the consumer, which takes the GIL in turn. An agent needs its neighbours' shares only when
it steps, on its next measurement, so a quiet subscription has no callback at all: Zenoh keeps
its samples in a ring channel (the newest `max_pending`; older ones are dropped, uncounted) and
the consumer takes them all out with non-blocking `try_recv`s each time it wakes — and, while it
waits for them (`take(..., quiet_wakes=True)`: a measurement is held until the neighbours'
previous shares are in), every `POLL_S`. Per agent tick that is one wake-up and one callback
instead of three of each, and one `take` hands over the tick's measurement and shares together.

Loud subscriptions' callbacks only copy the sample and queue it; the consumer publishes from its
own thread, never from a callback. Keep the inbox referenced: Zenoh undeclares subscribers when
they are garbage-collected.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import time
from collections import Counter
from typing import Any

import zenoh

from transport.bridge import DEFAULT_MAX_PENDING, Received

log = logging.getLogger(__name__)

POLL_S = 0.0002
"""While the consumer waits for quiet samples, it looks for them this often (s)."""


class ThreadInbox:
    """Samples of several subscriptions for one consumer thread.

    Items: ``(tag, Received)`` for data, ``(tag, (key, alive))`` for liveliness changes. Loud
    items (the default) wake the consumer; quiet ones are only looked for. Each subscription is
    FIFO; quiet items waiting when the consumer wakes come out before the loud ones, so the order
    between the two kinds is the arrival order up to one wake-up.
    """

    def __init__(self, max_pending: int = DEFAULT_MAX_PENDING) -> None:
        self._loud: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        # (tag, subscriber with a ring channel, its key if exact: see Received.of)
        self._polled: list[tuple[str, Any, str]] = []
        self._ready: list[tuple[str, Any]] = []  # quiet items drained, not yet handed out
        self._max_pending = max_pending
        self._subscribers: list[Any] = []
        self.closed = False
        self.dropped: Counter[str] = Counter()

    def subscribe(self, session: zenoh.Session, key_expr: str, tag: str, *,
                  quiet: bool = False) -> None:
        """Deliver the samples of `key_expr` as ``(tag, Received)``."""
        exact = "" if "*" in key_expr else key_expr
        if quiet:
            ring = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(
                self._max_pending))
            self._subscribers.append(ring)
            self._polled.append((tag, ring, exact))
            return
        put, put_kind = self._put, zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                if sample.kind == put_kind:
                    put(tag, Received.of(sample, exact))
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

    def _put(self, tag: str, item: Any) -> None:
        if self.closed:
            self.dropped["closed"] += 1
        elif self._loud.qsize() >= self._max_pending:
            self.dropped["backlog full"] += 1
        else:
            self._loud.put((tag, item))

    def _drain_quiet(self) -> None:
        """Move the quiet samples waiting in the ring channels to `_ready` (consumer thread)."""
        put_kind = zenoh.SampleKind.PUT
        for tag, ring, key in self._polled:
            sample = ring.try_recv()
            while sample is not None:
                if sample.kind == put_kind:
                    self._ready.append((tag, Received.of(sample, key)))
                sample = ring.try_recv()

    def take(self, timeout: float | None, *, quiet_wakes: bool = False) -> list[tuple[str, Any]]:
        """Everything waiting, in arrival order, as soon as a loud item is (consumer thread).

        Waits at most `timeout` seconds (None: for ever) and may then return nothing. With
        `quiet_wakes`, a quiet item ends the wait too (looked for every `POLL_S`); otherwise quiet
        items are only looked for when the consumer wakes.
        """
        first = self._wait_polling(timeout) if quiet_wakes and self._polled \
            else self._take(timeout)
        self._drain_quiet()
        items, self._ready = self._ready, []
        if first is not None:
            items.append(first)
        loud = self._loud
        while not loud.empty():
            items.append(loud.get_nowait())
        return items

    def _wait_polling(self, timeout: float | None) -> tuple[str, Any] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._drain_quiet()
            if self._ready:
                return self._take(0.0)
            step = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            item = self._take(max(step, 0.0))
            if item is not None or (deadline is not None and time.monotonic() >= deadline):
                return item

    def _take(self, timeout: float | None) -> tuple[str, Any] | None:
        """The next loud item, waiting at most `timeout` s for it (None: for ever)."""
        if timeout is not None and timeout <= 0:
            return None if self._loud.empty() else self._loud.get_nowait()
        try:
            return self._loud.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        """Undeclare every subscriber; later samples are dropped as "closed"."""
        self.closed = True
        for sub in self._subscribers:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subscribers.clear()
        self._polled.clear()
