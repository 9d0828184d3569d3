"""In-process deterministic network for offline replay and sweeps (DESIGN.md, "Processes and time").

Every agent's broadcast goes to each graph neighbour through that directed link's
:class:`~transport.faults.LinkModel` — the same model the live receive path uses — on a virtual
clock the caller advances. Sans-I/O: times are handed in, nothing sleeps.

The replay loop, at each tick k: ``deliver()`` for every agent at t_k, step every agent, then
``send()`` every share at t_k — so nothing sent at tick k is seen before tick k+1.

Each receiver's inbox is a FIFO for messages that arrive in delivery order (every message on an
ideal network, so that path costs a deque append and pop) merged with a heap for those that do not.
"""

from __future__ import annotations

import heapq
import logging
from collections import deque
from collections.abc import Iterable

from transport.faults import FaultChange, FaultPlan, LinkModel, LinkStats

log = logging.getLogger(__name__)

# (delivery time s, send sequence number, source id, message); the sequence number makes entries
# unique, so ties in time go by send order and messages are never compared.
_Entry = tuple[float, int, int, object]


class _Inbox:
    __slots__ = ("fifo", "heap")

    def __init__(self) -> None:
        self.fifo: deque[_Entry] = deque()  # non-decreasing (time, seq)
        self.heap: list[_Entry] = []  # entries that would have broken the FIFO's order

    def push(self, entry: _Entry) -> None:
        fifo = self.fifo
        if not fifo or fifo[-1][0] <= entry[0]:
            fifo.append(entry)
        else:
            heapq.heappush(self.heap, entry)

    def pop_due(self, t: float) -> list[tuple[int, object]]:
        fifo, heap = self.fifo, self.heap
        out: list[tuple[int, object]] = []
        if not heap:
            while fifo and fifo[0][0] <= t:
                _, _, src, msg = fifo.popleft()
                out.append((src, msg))
            return out
        while True:
            head = fifo[0] if fifo else None
            if heap and (head is None or heap[0] < head):
                if heap[0][0] > t:
                    break
                _, _, src, msg = heapq.heappop(heap)
            elif head is not None and head[0] <= t:
                _, _, src, msg = fifo.popleft()
            else:
                break
            out.append((src, msg))
        return out

    def __len__(self) -> int:
        return len(self.fifo) + len(self.heap)


class InProcessNetwork:
    """Neighbour broadcast over seeded fault links, on a virtual clock (times in seconds).

    ``edges`` are undirected pairs (i, j); each gives the directed links i->j and j->i, judged
    by their own :class:`LinkModel` seeded from ``(plan.seed, src, dst)``. ``agents`` adds agents
    that have no edge (they send to nobody and receive nothing).
    """

    def __init__(
        self, edges: Iterable[Iterable[int]], plan: FaultPlan, agents: Iterable[int] = ()
    ) -> None:
        self._plan = plan
        neighbours: dict[int, set[int]] = {agent: set() for agent in agents}
        for edge in edges:
            i, j = edge
            if i == j:
                raise ValueError(f"edge {i}-{j} links an agent to itself")
            neighbours.setdefault(i, set()).add(j)
            neighbours.setdefault(j, set()).add(i)
        self._inbox = {agent: _Inbox() for agent in neighbours}
        # Per source: its outgoing links in a fixed order, with the receiver's inbox at hand.
        self._out: dict[int, list[tuple[LinkModel, _Inbox]]] = {
            src: [(LinkModel(plan, src, dst), self._inbox[dst]) for dst in sorted(dsts)]
            for src, dsts in neighbours.items()
        }
        self._links = {(m.src, m.dst): m for outs in self._out.values() for m, _ in outs}
        self._seq = 0

    @property
    def plan(self) -> FaultPlan:
        return self._plan

    @property
    def agents(self) -> list[int]:
        return sorted(self._inbox)

    def send(self, src: int, t: float, msg: object) -> None:
        """Broadcast ``msg`` from ``src`` at time t (s) to every neighbour, link by link."""
        seq = self._seq
        for model, inbox in self._out[src]:
            for when in model.transmit(t):
                inbox.push((when, seq, src, msg))
                seq += 1
        self._seq = seq

    def deliver(self, dst: int, t: float) -> list[tuple[int, object]]:
        """Pop every ``(src, msg)`` for ``dst`` due by time t (s), in delivery order (ties: send
        order)."""
        return self._inbox[dst].pop_due(t)

    def in_flight(self, dst: int | None = None) -> int:
        """Messages given a delivery time but not yet delivered (to ``dst``, or to anyone)."""
        if dst is not None:
            return len(self._inbox[dst])
        return sum(len(box) for box in self._inbox.values())

    def update(self, spec: FaultChange, at: float) -> None:
        """Apply a live fault change from time ``at`` (s) on; in-flight messages keep their fate."""
        self._plan = self._plan.with_update(spec, at)
        for model in self._links.values():
            model.set_plan(self._plan)

    def mark_stale(self, src: int, dst: int, n: int = 1) -> None:
        """Count ``n`` messages of link src->dst that the receiving agent found stale."""
        self._links[(src, dst)].mark_stale(n)

    def stats(self) -> dict[str, LinkStats]:
        """Per directed link, keyed ``"<src>-><dst>"`` as in the run summary."""
        return {f"{s}->{d}": self._links[(s, d)].stats() for s, d in sorted(self._links)}
