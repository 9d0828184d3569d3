"""What one receiver's incoming fault links deliver, in delivery order (docs/design.md, "Fault model":
faults apply at the receiver).

Sans-I/O and clock-free: the caller says when a message physically arrived (`arrive`, with the
rig time it was sent at) and asks what is due by a rig time (`due`). Each message goes through the
:class:`~transport.link_model.LinkModel` of its link src→dst, which drops, delays or duplicates it;
the copies wait here until their delivery time. The live agent process and offline replay both
use this, so both see the same deliveries for the same messages.

Order. Due messages come out by delivery time; ties go by sender id, then by the order in which
that sender's messages arrived. Never by arrival order across senders: that is the host's
scheduling, and it must not change what an estimator sees.

Each queue is a FIFO for messages that arrive in delivery order (every message on an ideal
network: an append and a pop) merged with a heap for those that do not.
"""

from __future__ import annotations

import heapq
import logging
from collections import deque
from collections.abc import Iterable

from transport.faults import FaultChange, FaultPlan
from transport.link_model import LinkModel, LinkStats

log = logging.getLogger(__name__)

# (delivery time s, sender, that sender's copy number, the message's tick, message): unique, so
# messages are never compared.
_Entry = tuple[float, int, int, int, object]


class DeliveryQueue:
    """The messages on their way to ``dst`` from each of ``sources``, on rig time (s)."""

    def __init__(self, dst: int, sources: Iterable[int], plan: FaultPlan) -> None:
        self.dst = dst
        self._plan = plan
        self._links = {src: LinkModel(plan, src, dst) for src in sorted(set(sources))}
        self._copies = dict.fromkeys(self._links, 0)
        self._fifo: deque[_Entry] = deque()  # non-decreasing entries
        self._heap: list[_Entry] = []  # entries that would have broken the FIFO's order

    @property
    def plan(self) -> FaultPlan:
        return self._plan

    @property
    def sources(self) -> list[int]:
        return list(self._links)

    def arrive(self, src: int, t_send: float, tick: int, msg: object) -> int:
        """``msg`` (of ``tick``, sent at rig time ``t_send`` s) came in from ``src``; its link
        decides its fate. Returns how many copies will be delivered (0: dropped)."""
        link = self._links.get(src)
        if link is None:
            raise KeyError(f"{src} is not a source of {self.dst}")
        times = link.transmit(t_send)
        n = self._copies[src]
        fifo = self._fifo
        for when in times:
            entry = (when, src, n, tick, msg)
            n += 1
            if not fifo or fifo[-1] <= entry:
                fifo.append(entry)
            else:
                heapq.heappush(self._heap, entry)
        self._copies[src] = n
        return len(times)

    def due(self, t: float, before_tick: int) -> list[tuple[int, object]]:
        """Pop every ``(src, msg)`` due by rig time ``t`` (s) whose tick is < ``before_tick``,
        in delivery order. Due messages of a later tick (a sender already at the receiver's
        tick) stay for the next call."""
        fifo, heap = self._fifo, self._heap
        out: list[tuple[int, object]] = []
        if not heap and (not fifo or fifo[0][0] > t):
            return out  # nothing due: the common case between two arrivals
        held: list[_Entry] = []
        while True:
            head = fifo[0] if fifo else None
            if heap and (head is None or heap[0] < head):
                if heap[0][0] > t:
                    break
                entry = heapq.heappop(heap)
            elif head is not None and head[0] <= t:
                entry = fifo.popleft()
            else:
                break
            if entry[3] < before_tick:
                out.append((entry[1], entry[4]))
            else:
                held.append(entry)
        for entry in held:
            heapq.heappush(heap, entry)
        return out

    def __len__(self) -> int:
        return len(self._fifo) + len(self._heap)

    def update(self, change: FaultChange, at: float) -> FaultPlan:
        """Apply a live fault change from rig time ``at`` (s) on; messages already queued keep
        their fate. Returns the new plan."""
        self.set_plan(self._plan.with_update(change, at))
        return self._plan

    def set_plan(self, plan: FaultPlan) -> None:
        self._plan = plan
        for link in self._links.values():
            link.set_plan(plan)

    def stats(self) -> dict[str, LinkStats]:
        """Per incoming link, keyed ``"<src>-><dst>"`` as in the run summary."""
        return {f"{src}->{self.dst}": link.stats() for src, link in self._links.items()}
