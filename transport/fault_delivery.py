"""Live receive path of the fault model: hold each received message until its delivery time.

The receiving agent judges every message of link src->dst with that link's
:class:`~transport.faults.LinkModel` (DESIGN.md: faults apply at the receiver) and hands it on at
the delivery times the model gives, on the asyncio loop's clock. Due messages go through one
heap and one timer rather than a ``call_at`` each, because asyncio does not keep timers that fall
due together in the order they were set, and a link without ``reorder`` must keep its order.
"""

from __future__ import annotations

import asyncio
import heapq
import logging
from collections.abc import Callable
from typing import Generic, TypeVar

from transport.faults import LinkModel

log = logging.getLogger(__name__)

M = TypeVar("M")


class DelayedDelivery(Generic[M]):
    """Calls ``callback(msg)`` at each delivery time ``link_model`` gives a submitted message.

    Times are ``loop.time()`` seconds. A message due now with nothing held is delivered at once,
    inside :meth:`submit` (the ideal-link path). An exception from ``callback`` is logged and
    counted (``callback_errors``) and delivery carries on.
    """

    def __init__(
        self, loop: asyncio.AbstractEventLoop, link_model: LinkModel, callback: Callable[[M], None]
    ) -> None:
        self._loop = loop
        self._link = link_model
        self._callback = callback
        self._held: list[tuple[float, int, M]] = []
        self._seq = 0
        self._timer: asyncio.TimerHandle | None = None
        self.callback_errors = 0

    @property
    def pending(self) -> int:
        """Copies held for a later delivery time."""
        return len(self._held)

    def submit(self, msg: M, t_send_local: float, t_send_plan: float | None = None) -> None:
        """Judge ``msg`` as sent at ``t_send_local`` (loop seconds, usually ``loop.time()``).

        ``t_send_plan``: the send time on the fault plan's own clock (the rig time of the message,
        so that scheduled partitions and changes happen at the same rig time as offline); the
        delays it gives are then counted from ``t_send_local``.
        """
        now = self._loop.time()
        if t_send_plan is None:
            times = self._link.transmit(t_send_local)
        else:
            times = [t_send_local + (d - t_send_plan) for d in self._link.transmit(t_send_plan)]
        for when in times:
            if when <= now and not self._held:
                self._call(msg)
            else:
                heapq.heappush(self._held, (when, self._seq, msg))
                self._seq += 1
        self._arm()

    def close(self) -> None:
        """Cancel the timer and forget held messages (they are never delivered)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._held.clear()

    def _call(self, msg: M) -> None:
        try:
            self._callback(msg)
        except Exception:
            self.callback_errors += 1
            log.exception("delivery callback failed (link %d->%d)", self._link.src,
                          self._link.dst)

    def _arm(self) -> None:
        if not self._held:
            return
        when = self._held[0][0]
        if self._timer is not None:
            if self._timer.when() <= when:
                return
            self._timer.cancel()
        self._timer = self._loop.call_at(when, self._fire)

    def _fire(self) -> None:
        self._timer = None
        now = self._loop.time()
        held = self._held
        while held and held[0][0] <= now:
            _, _, msg = heapq.heappop(held)
            self._call(msg)
        self._arm()
