"""Zenoh subscriptions that are looked at now and then, not woken for every sample.

For readers that need every sample but not at once: the supervisor's live table (estimates,
truth: hundreds of samples a second, shown four times a second) and the recorder. A callback
per sample costs a wake-up of a Zenoh callback thread and a GIL hand-over each time; a polled
subscription has no callback: Zenoh keeps the samples in a ring channel and the reader takes
them all out with non-blocking ``try_recv`` when it looks (:meth:`PolledSubscription.poll`).

A ring channel drops its oldest samples when full, without telling anyone. A poll that finds it
full therefore counts ``"ring full"`` in :attr:`PolledSubscription.dropped`: some samples may
have been lost, and the reader is told so instead of seeing a silent gap. Size the ring for the
longest pause between polls (rate × pause, with a margin).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from transport.bridge import Received

log = logging.getLogger(__name__)

DEFAULT_CAPACITY = 20_000
"""Samples a polled subscription holds between two polls."""


class PolledSubscription:
    """A subscriber whose samples wait in a ring channel until :meth:`poll` takes them."""

    def __init__(self, session: zenoh.Session, key_expr: str,
                 capacity: int = DEFAULT_CAPACITY) -> None:
        self.key_expr = key_expr
        self.capacity = capacity
        self._exact = "" if "*" in key_expr else key_expr
        self._subscriber: Any = session.declare_subscriber(
            key_expr, zenoh.handlers.RingChannel(capacity))
        self.received = 0
        self.dropped: Counter[str] = Counter()

    def poll(self, handle: Callable[[Received], Any], *, limit: int | None = None,
             deadline: float | None = None) -> int:
        """Hand every waiting sample to `handle`, oldest first; returns how many were taken.

        All samples of one poll share its receive time (``rx_ns``): they arrived at most one
        polling period before it. With a `limit`, take at most that many and leave the rest
        for the next poll. With a `deadline` (``time.monotonic()``: a stop's budget), stop
        handing over at that time: what is left is taken out and counted as ``"stopped"``.
        """
        sub = self._subscriber
        if sub is None:
            return 0
        rx_ns = time.time_ns()
        put_kind, exact = zenoh.SampleKind.PUT, self._exact
        taken = 0
        most = self.capacity if limit is None else limit
        sample = sub.try_recv()
        while sample is not None:
            taken += 1
            if sample.kind == put_kind:
                handle(Received(exact or str(sample.key_expr), sample.payload.to_bytes(), rx_ns))
            if deadline is not None and not taken % 64 and time.monotonic() > deadline:
                self.dropped["stopped"] += self._discard()
                break
            if taken >= most and limit is not None:
                break
            sample = sub.try_recv()
        if taken >= self.capacity and limit is None:
            # Full when we looked: the oldest may have gone. Once per poll, not per sample.
            self.dropped["ring full"] += 1
            if self.dropped["ring full"] == 1:
                log.warning("%s: the reader fell %d samples behind; the oldest may be lost",
                            self.key_expr, self.capacity)
        self.received += taken
        return taken

    def _discard(self) -> int:
        n = 0
        while self._subscriber.try_recv() is not None:
            n += 1
        return n

    def close(self) -> None:
        """Undeclare the subscriber (idempotent); later polls take nothing."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()

    def __enter__(self) -> PolledSubscription:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
