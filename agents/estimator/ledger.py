"""Team sums and team geometry that do not depend on the network: a flooded ledger of running sums.

Stages 5, 7 and 8 need quantities of the whole team — the centroid offsets z_i (from every edge
vector), f̃ = Σ f_i and η̃ = Σ η_i — and the thesis gets them by consensus iterations, one per tick,
that mix a neighbour's state of tick k-d with one's own of tick k as if d were 1. Here each agent
instead publishes *records* and relays the newest record of every other agent it has heard of
(neighbour-only communication, docs/delay-tolerance.md):

* a record of agent a at block b (ticks [bB, (b+1)B)) holds its **running sums**
  S_a(b) = Σ_{m < (b+1)B} (f_a(m), η_a(m)) for its last `window` blocks, its raw edge vectors
  ẑ_(a,j) at the block's last tick, and whether its edges are ready;
* the team sum over the ticks between two blocks b0 < b1 is Σ_a (S_a(b1) - S_a(b0)), exact as soon
  as every agent's record of both blocks has arrived, however late: a lost record is made up by any
  later one that still carries the block in its window (running sums lose nothing), a late one only
  delays the interval, a duplicate or an old one is ignored;
* the centroid offsets are the least-squares positions of the team's edge graph,
  ẑ_i = Σ_e c_e ē_e with ē_(a,b) = (ẑ_ab - ẑ_ba)/2 from both ends' values of the same tick and
  c_e = x_a - x_b, x the i-th column of (L + 11ᵀ/n)⁻¹ (L the graph Laplacian): the fixed point of
  Aragues et al.'s iteration (stage 5) computed directly instead of iterated.

Sans-I/O and clock-free: records in, intervals and vectors out. The caller brings the vectors of
past ticks to the present (rigid rotation), and feeds the downstream stages on the lagged intervals.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import chain

from agents.estimator.planar import Vec2

log = logging.getLogger(__name__)

MAX_RECORD_BLOCKS = 64  # block sums a record may carry (config.MAX_LEDGER_WINDOW makes at most 32)
_MAX_BLOCKS = 1024  # blocks of running sums kept per agent while waiting for the rest

_EDGE_BLOCKS = 64  # blocks of edge vectors kept per edge end, to pair both ends' of one block

Sums = tuple[float, float, float]  # (Σ f_x N, Σ f_y N, Σ η N·m) over ticks: a running sum


@dataclass(slots=True, init=False)
class Record:
    """What agent `origin` tells the team about block `block` (its newest complete block).

    epoch: the first block of its running sums (a restarted agent starts a new epoch)
    sums:  S(block), S(block-1), ... (newest first; at most `window` of them, none before epoch)
    ready: its edges have learnt their lengths
    edges: its raw edge vectors ẑ_(origin, j) (m, world frame) at the block's last tick
    """

    origin: int
    block: int
    epoch: int
    sums: tuple[Sums, ...]
    ready: bool
    edges: dict[int, Vec2 | None]

    def __init__(self, origin: int, block: int, epoch: int, sums: tuple[Sums, ...], ready: bool,
                 edges: dict[int, Vec2 | None]) -> None:
        self.origin = origin
        self.block = block
        self.epoch = epoch
        self.sums = sums
        self.ready = ready
        self.edges = edges


@dataclass(slots=True, init=False)
class Interval:
    """The team's sums over the blocks (first, last]: `total` Σ over agents and ticks of
    (f_x, f_y, η), over `ticks` ticks; not `valid` when it can never be summed (an agent
    restarted within it)."""

    first: int
    last: int
    total: Sums
    ticks: int
    valid: bool = True

    def __init__(self, first: int, last: int, total: Sums, ticks: int, valid: bool = True) -> None:
        self.first = first
        self.last = last
        self.total = total
        self.ticks = ticks
        self.valid = valid

    @property
    def mean(self) -> Sums:
        """(f̃_x, f̃_y, η̃) averaged over the interval's ticks (N, N, N·m)."""
        n = self.ticks
        return (self.total[0] / n, self.total[1] / n, self.total[2] / n)


class Ledger:
    """Agent `me`'s view of the team's records (n agents, blocks of `block_ticks` ticks)."""

    __slots__ = ("_boundary", "_coeffs", "_edge_values", "_graph", "_own_epoch", "_own_hist",
                 "_paired", "_run", "_span", "_sums", "_team_coeffs", "block_ticks", "latest", "me",
                 "n", "rejected", "window")

    def __init__(self, me: int, n_agents: int, *, block_ticks: int = 10, window: int = 4) -> None:
        self.me = me
        self.n = n_agents
        self.block_ticks = block_ticks
        self.window = window
        self.latest: dict[int, Record] = {}
        self.rejected = 0
        self._sums: dict[int, dict[int, tuple[int, Sums]]] = {}  # origin -> block -> (epoch, S)
        # origin -> [lowest, highest] block of its table: the table is gapless when it holds
        # highest - lowest + 1 blocks, and a record then only adds blocks outside the span.
        self._span: dict[int, list[int]] = {}
        self._edge_values: dict[tuple[int, int], dict[int, Vec2 | None]] = {}  # (a, b) -> block
        self._boundary: int | None = None
        self._run: list[float] = [0.0, 0.0, 0.0]
        self._own_epoch: int | None = None
        self._own_hist: list[Sums] = []
        # (a, b), a < b -> (newest block both ends reported, ē_ab = (ẑ_ab - ẑ_ba)/2 of it)
        self._paired: dict[tuple[int, int], tuple[int, Vec2]] = {}
        self._graph: set[tuple[int, int]] = set()
        self._coeffs: dict[tuple[int, int], float] | None = None  # None: graph changed
        self._team_coeffs: list[dict[tuple[int, int], float]] | None = None  # every agent's

    # -- own contributions -------------------------------------------------------------------------
    def add_own(self, k: int, f: Vec2, eta: float, ready: bool,
                edges: dict[int, Vec2 | None]) -> Record | None:
        """Tick k's own force f_i (N) and η_i (N·m); returns the own record when k ends a block."""
        B = self.block_ticks
        block = k // B
        if self._own_epoch is None:
            if k % B:
                return None  # sums start on a block boundary
            self._own_epoch = block
        run = self._run
        run[0] += f[0]
        run[1] += f[1]
        run[2] += eta
        if k % B != B - 1:
            return None
        hist = self._own_hist
        hist.insert(0, (run[0], run[1], run[2]))
        del hist[self.window:]
        record = Record(self.me, block, self._own_epoch, tuple(hist), ready, dict(edges))
        self.merge((record,))
        return record

    # -- records from the team -----------------------------------------------------------------------
    def merge(self, records: Iterable[Record]) -> bool:
        """Take what is new in `records` (any order, duplicates, stale ones); True if anything was."""
        changed = False
        for rec in records:
            a = rec.origin
            have = self.latest.get(a)
            if have is rec:
                continue  # our own record relayed back, or a relay of one we have
            if not _valid_window(rec.epoch, rec.block, len(rec.sums)):
                self._reject(rec, f"{len(rec.sums)} block sums (at most {MAX_RECORD_BLOCKS}) "
                                  f"from epoch {rec.epoch}")
                continue
            if have is None and len(self.latest) >= self.n:
                self._reject(rec, f"a {self.n + 1}th agent in a team of {self.n}")
                continue
            if have is None or _newer(rec.epoch, rec.block, have):
                self.latest[a] = rec
                for j, e in rec.edges.items():
                    self._add_edge_value(a, j, rec.block, e)
                changed = True
            if self._merge_sums(a, rec):
                changed = True
        return changed

    def _merge_sums(self, a: int, rec: Record) -> bool:
        """The blocks of `rec`'s window that a's table lacks (at or after the boundary) go in.
        A relay repeats the window of every agent, each block up to 2·window times, so on a
        gapless table only the ages outside its span are looked at (an older record, as from
        the longer way round a ring, adds nothing and costs nothing)."""
        table = self._sums.setdefault(a, {})
        floor = self._floor()
        sums, top = rec.sums, rec.block
        n = len(sums)
        span = self._span.get(a)
        gapless = self._gapless_span(a)
        if gapless is not None:
            lo, hi = gapless
            ages: Iterable[int] = chain(range(min(n, max(0, top - hi))),
                                        range(max(0, top - lo + 1), n))
        else:
            ages = range(n)
        changed = False
        for age in ages:
            b = top - age
            if b < floor:
                break  # ages only go further back
            if b not in table:
                table[b] = (rec.epoch, sums[age])
                changed = True
                if span is None:
                    span = self._span[a] = [b, b]
                elif b < span[0]:
                    span[0] = b
                elif b > span[1]:
                    span[1] = b
        if len(table) > _MAX_BLOCKS and span is not None:
            # An agent that stopped reporting holds everyone back.
            for old in sorted(table)[:len(table) - _MAX_BLOCKS]:
                del table[old]
            span[0] = min(table)
        return changed

    def holds(self, origin: int, epoch: int, block: int, n_sums: int) -> bool:
        """Whether merging a valid record of `origin` (`epoch`, newest block `block`, `n_sums`
        block sums) would change nothing: not newer than its latest, and every block of its
        window that is still wanted already here. Lets a receiver skip decoding it."""
        have = self.latest.get(origin)
        if have is None or _newer(epoch, block, have):
            return False
        if not _valid_window(epoch, block, n_sums):
            return False  # merge rejects it, and counts that
        span = self._gapless_span(origin)
        if span is None:
            return False
        oldest = max(block - n_sums + 1, self._floor())
        return oldest > block or (span[0] <= oldest and block <= span[1])

    def _floor(self) -> int:
        """The oldest block still wanted: the last interval's boundary (-1 before the first)."""
        return self._boundary if self._boundary is not None else -1

    def _gapless_span(self, origin: int) -> list[int] | None:
        """[lowest, highest] block of origin's table when it holds every block between them."""
        span = self._span.get(origin)
        table = self._sums.get(origin)
        if span is None or table is None or span[1] - span[0] + 1 != len(table):
            return None
        return span

    def _reject(self, rec: Record, reason: str) -> None:
        self.rejected += 1
        if self.rejected == 1 or self.rejected % 1000 == 0:  # a bad peer relays every 5th tick
            log.warning("agent %d: record of agent %d rejected (%d so far): %s", self.me,
                        rec.origin, self.rejected, reason)

    def relay(self) -> tuple[Record, ...]:
        """The newest record of every agent heard of (own included), to attach to a share."""
        return tuple(self.latest.values())

    @property
    def team_ready(self) -> bool:
        """Every one of the n agents has reported its edges ready."""
        return len(self.latest) >= self.n and all(r.ready for r in self.latest.values())

    # -- exact team sums -----------------------------------------------------------------------------
    def intervals(self) -> list[Interval]:
        """The intervals completed since the last call, in order."""
        if len(self._sums) < self.n:
            return []
        tables = list(self._sums.values())
        if not all(tables):
            return []
        spans = [self._span[a] for a in self._sums]  # a table with blocks has a span
        top = min(s[1] for s in spans)
        out: list[Interval] = []
        b0 = self._boundary
        start = (min(s[0] for s in spans) if b0 is None else b0 + 1)
        for b in range(start, top + 1):
            if not all(b in t for t in tables):
                continue
            if b0 is not None:
                total = [0.0, 0.0, 0.0]
                valid = True
                for t in tables:
                    first = t.get(b0)
                    e1, s1 = t[b]
                    if first is None or first[0] != e1:
                        valid = False
                        break
                    s0 = first[1]
                    total[0] += s1[0] - s0[0]
                    total[1] += s1[1] - s0[1]
                    total[2] += s1[2] - s0[2]
                out.append(Interval(b0, b, (total[0], total[1], total[2]),
                                    (b - b0) * self.block_ticks, valid))
            b0 = b
        if b0 is not None and b0 != self._boundary:
            self._boundary = b0
            for t, span in zip(tables, spans):
                for old in range(span[0], b0):  # b0 is in every table: it is the new lowest
                    t.pop(old, None)
                span[0] = b0
        return out

    # -- team geometry ---------------------------------------------------------------------------------
    def _add_edge_value(self, a: int, j: int, block: int, e: Vec2 | None) -> None:
        """a's raw ẑ_aj of `block`; pairs it with j's ẑ_ja of the same block (stage 4)."""
        key = (a, j) if a < j else (j, a)
        if key not in self._graph:
            self._graph.add(key)
            self._coeffs = None
            self._team_coeffs = None
        values = self._edge_values.setdefault((a, j), {})
        values[block] = e
        if len(values) > _EDGE_BLOCKS:
            # Only a newer record of a adds values (merge), so blocks come in increasing order
            # and the first key is the oldest: no min() over the table on every record.
            del values[next(iter(values))]
        other = self._edge_values.get((j, a), {}).get(block)
        if e is None or other is None:
            return
        have = self._paired.get(key)
        if have is None or block > have[0]:
            mine, theirs = (e, other) if a < j else (other, e)
            self._paired[key] = (block, (0.5 * (mine[0] - theirs[0]), 0.5 * (mine[1] - theirs[1])))

    def edge_estimates(self) -> list[tuple[float, int, Vec2]]:
        """(c_e, block, ē_e at that block's last tick) for every edge of the team's graph, of the
        newest block both its ends reported: ẑ_i = Σ c_e ē_e once each ē_e is brought to the
        present. Empty until the whole graph is known."""
        if len(self.latest) < self.n:
            return []
        if self._coeffs is None:
            self._coeffs = centroid_coefficients(self.me, sorted(self.latest), self._graph)
        out: list[tuple[float, int, Vec2]] = []
        paired = self._paired
        for edge, c in self._coeffs.items():
            both = paired.get(edge)
            if both is None:
                return []
            out.append((c, both[0], both[1]))
        return out


    def team_edge_estimates(self) -> tuple[list[tuple[int, Vec2]],
                                           list[dict[tuple[int, int], float]]]:
        """Every agent's centroid offset in the same terms as `edge_estimates`: the edges'
        (block, ē_e) and, per agent a of the team, its coefficients c^a_e (ẑ_a = Σ_e c^a_e ē_e).
        For the controller's Σ_a ‖ẑ_a‖² (docs/control.md). Empty until the graph is known."""
        if len(self.latest) < self.n:
            return [], []
        if self._team_coeffs is None:
            team = sorted(self.latest)
            self._team_coeffs = [centroid_coefficients(a, team, self._graph) for a in team]
        paired = self._paired
        values: list[tuple[int, Vec2]] = []
        edges = list(self._team_coeffs[0]) if self._team_coeffs else []
        for edge in edges:
            both = paired.get(edge)
            if both is None:
                return [], []
            values.append(both)
        return values, [{e: c.get(e, 0.0) for e in edges} for c in self._team_coeffs]


def _valid_window(epoch: int, block: int, n_sums: int) -> bool:
    """A record's window of block sums as some configuration makes it: at least one, at most
    `MAX_RECORD_BLOCKS`, none before its epoch (a window other than ours is fine: an agent of
    another --batch, `EstimatorConfig.for_batch`)."""
    return 1 <= n_sums <= MAX_RECORD_BLOCKS and block - n_sums + 1 >= epoch


def _newer(epoch: int, block: int, than: Record) -> bool:
    """(epoch, block) after `than`'s, compared without building tuples (compiled, a tuple
    comparison boxes all four)."""
    return epoch > than.epoch or (epoch == than.epoch and block > than.block)


def centroid_coefficients(me: int, agents: Sequence[int],
                          edges: Iterable[tuple[int, int]]) -> dict[tuple[int, int], float]:
    """c_e for ẑ_me = Σ_e c_e z_e, z_(a,b) = p_a - p_b, e = (a, b) with a < b: the least-squares
    positions of the graph with Σ p = 0 (the fixed point of stage 5). Unitless.

    With L the Laplacian and x = (L + 11ᵀ/n)⁻¹ e_me, c_(a,b) = x_a - x_b (the 11ᵀ/n term adds the
    same constant to every x, which cancels). An edge to an unknown agent is ignored."""
    index = {a: pos for pos, a in enumerate(agents)}
    n = len(agents)
    if me not in index or n == 0:
        return {}
    known = [(a, b) for a, b in sorted(set(edges)) if a in index and b in index and a != b]
    M = [[1.0 / n] * n for _ in range(n)]
    for a, b in known:
        ia, ib = index[a], index[b]
        M[ia][ia] += 1.0
        M[ib][ib] += 1.0
        M[ia][ib] -= 1.0
        M[ib][ia] -= 1.0
    rhs = [0.0] * n
    rhs[index[me]] = 1.0
    x = _solve(M, rhs)
    return {(a, b): x[index[a]] - x[index[b]] for a, b in known}


def _solve(M: list[list[float]], rhs: list[float]) -> list[float]:
    """Gaussian elimination with partial pivoting (M is small: one row per agent)."""
    n = len(rhs)
    a = [[*row, rhs[i]] for i, row in enumerate(M)]
    for col in range(n):
        piv = max(range(col, n), key=lambda r: abs(a[r][col]))
        a[col], a[piv] = a[piv], a[col]
        p = a[col][col]
        for r in range(n):
            if r != col and a[r][col]:
                f = a[r][col] / p
                for c in range(col, n + 1):
                    a[r][c] -= f * a[col][c]
    return [a[r][n] / a[r][r] for r in range(n)]
