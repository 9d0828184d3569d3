"""Topology generators: `line:N`, `ring:N`, `star:N`, `complete:N`, `grid:RxC`, `random:N:P:SEED`."""

from __future__ import annotations

import itertools
import random

from topologies.graph import Topology, TopologyError


def line(n: int) -> Topology:
    """Path 1–2–…–n: the sparsest connected graph (the thesis's choice for ROSPO)."""
    return Topology.build(f"line{n}", range(1, n + 1), [(i, i + 1) for i in range(1, n)])


def ring(n: int) -> Topology:
    if n < 3:
        raise TopologyError(f"ring:{n}: a ring needs at least 3 agents")
    return Topology.build(f"ring{n}", range(1, n + 1),
                          [(i, i + 1) for i in range(1, n)] + [(n, 1)])


def star(n: int) -> Topology:
    """Agent 1 is the hub."""
    return Topology.build(f"star{n}", range(1, n + 1), [(1, i) for i in range(2, n + 1)])


def complete(n: int) -> Topology:
    return Topology.build(f"complete{n}", range(1, n + 1),
                          [(i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1)])


def grid(rows: int, cols: int) -> Topology:
    """4-neighbour grid, agents numbered row by row from 1."""
    def aid(r: int, c: int) -> int:
        return r * cols + c + 1

    edges = [(aid(r, c), aid(r, c + 1)) for r in range(rows) for c in range(cols - 1)]
    edges += [(aid(r, c), aid(r + 1, c)) for r in range(rows - 1) for c in range(cols)]
    return Topology.build(f"grid{rows}x{cols}", range(1, rows * cols + 1), edges)


def random_connected(n: int, p: float, seed: int) -> Topology:
    """Erdős–Rényi G(n, p) with a random spanning path added so the result is always connected;
    the same (n, p, seed) gives the same graph everywhere."""
    if not 0.0 <= p <= 1.0:
        raise TopologyError(f"random:{n}:{p}:{seed}: edge probability must be in [0, 1]")
    rng = random.Random(seed)
    order = list(range(1, n + 1))
    rng.shuffle(order)
    edges = {tuple(sorted(e)) for e in itertools.pairwise(order)}
    for i in range(1, n + 1):
        for j in range(i + 1, n + 1):
            if rng.random() < p:
                edges.add((i, j))
    return Topology.build(f"random{n}_{p}_{seed}", range(1, n + 1), sorted(edges))


def from_generator(spec: str) -> Topology:
    """Parse a generator spec such as `ring:5` or `grid:2x3`."""
    kind, _, rest = spec.partition(":")
    parts = rest.split(":")
    try:
        if kind in ("line", "ring", "star", "complete") and len(parts) == 1:
            n = int(parts[0])
            if n < 2:
                raise TopologyError(f"{spec}: needs at least 2 agents")
            return {"line": line, "ring": ring, "star": star, "complete": complete}[kind](n)
        if kind == "grid" and len(parts) == 1:
            r, _, c = parts[0].lower().partition("x")
            rows, cols = int(r), int(c)
            if rows < 1 or cols < 1 or rows * cols < 2:
                raise TopologyError(f"{spec}: a grid needs at least 2 agents")
            return grid(rows, cols)
        if kind == "random" and len(parts) == 3:
            n = int(parts[0])
            if n < 2:
                raise TopologyError(f"{spec}: needs at least 2 agents")
            return random_connected(n, float(parts[1]), int(parts[2]))
    except ValueError as exc:
        if isinstance(exc, TopologyError):
            raise
        raise TopologyError(f"bad topology generator {spec!r}: {exc}") from None
    raise TopologyError(
        f"bad topology generator {spec!r}: expected line:N, ring:N, star:N, complete:N, "
        "grid:RxC or random:N:P:SEED")
