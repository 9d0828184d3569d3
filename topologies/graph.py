"""The communication graph: agents, undirected edges, and the checks of docs/design.md's topology contract."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field


class TopologyError(ValueError):
    """A topology that cannot be used; the message names the problem in one line."""


@dataclass(frozen=True)
class Topology:
    """An undirected, connected communication graph.

    `agents` are positive integer ids in ascending order; `edges` are pairs `(a, b)` with `a < b`,
    sorted. Build one with `Topology.build`, which validates.
    """

    name: str
    agents: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]
    _neighbours: dict[int, tuple[int, ...]] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def build(cls, name: str, agents: Iterable[object], edges: Iterable[object]) -> Topology:
        """Validate and normalise: ids unique positive integers, edges between known agents, no
        self-loops, no duplicate edges, at least two agents, connected."""
        ids = _agent_ids(agents)
        pairs = _edge_pairs(edges, set(ids))
        neighbours: dict[int, list[int]] = {i: [] for i in ids}
        for a, b in pairs:
            neighbours[a].append(b)
            neighbours[b].append(a)
        topo = cls(name, tuple(sorted(ids)), tuple(sorted(pairs)),
                   {i: tuple(sorted(js)) for i, js in neighbours.items()})
        unreachable = topo._unreachable_from(topo.agents[0])
        if unreachable:
            raise TopologyError(
                f"topology {name!r} is disconnected: agent(s) {sorted(unreachable)} "
                f"cannot be reached from agent {topo.agents[0]}")
        return topo

    @property
    def n(self) -> int:
        return len(self.agents)

    def neighbours(self, i: int) -> tuple[int, ...]:
        return self._neighbours[i]

    def degree(self, i: int) -> int:
        return len(self._neighbours[i])

    def has_edge(self, a: int, b: int) -> bool:
        return b in self._neighbours.get(a, ())

    def directed_links(self) -> list[tuple[int, int]]:
        """Every edge in both directions, as the fault model sees them."""
        return sorted([(a, b) for a, b in self.edges] + [(b, a) for a, b in self.edges])

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "agents": list(self.agents), "edges": [list(e) for e in self.edges]}

    def _unreachable_from(self, start: int) -> set[int]:
        seen = {start}
        stack = [start]
        while stack:
            for j in self._neighbours[stack.pop()]:
                if j not in seen:
                    seen.add(j)
                    stack.append(j)
        return set(self.agents) - seen


def _agent_ids(agents: Iterable[object]) -> list[int]:
    ids: list[int] = []
    for a in agents:
        if isinstance(a, bool) or not isinstance(a, int) or a <= 0:
            raise TopologyError(f"agent id {a!r} is not a positive integer")
        if a in ids:
            raise TopologyError(f"duplicate agent id {a}")
        ids.append(a)
    if len(ids) < 2:
        raise TopologyError(f"a topology needs at least two agents, got {len(ids)}")
    return ids


def _edge_pairs(edges: Iterable[object], known: set[int]) -> list[tuple[int, int]]:
    pairs: set[tuple[int, int]] = set()
    for e in edges:
        if not isinstance(e, (list, tuple)) or len(e) != 2:
            raise TopologyError(f"edge {e!r} is not a pair of agent ids")
        a, b = e
        for x in (a, b):
            if x not in known or isinstance(x, bool):
                raise TopologyError(f"edge {list(e)} names unknown agent {x!r}")
        if a == b:
            raise TopologyError(f"edge {list(e)} is a self-loop")
        key = (min(a, b), max(a, b))
        if key in pairs:
            raise TopologyError(f"duplicate edge {list(key)}")
        pairs.add(key)
    return list(pairs)
