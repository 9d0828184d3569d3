"""The ledger's merge looks only at the blocks it lacks, and a receiver skips records it holds:
both exact. Checked against a plain reference that tries every block of every record, on relays
that come late, twice, out of order, with losses long enough to leave gaps, and restarts."""

from __future__ import annotations

import random

import pytest

from agents.estimator.ledger import _MAX_BLOCKS, MAX_RECORD_BLOCKS, Ledger, Record
from agents.estimator.messages import Share
from agents.formats.wire import share_from_wire, share_to_wire
from transport import codec


class ReferenceSums:
    """Team sums the obvious way: every block of every record at or after the boundary that is
    not there yet goes in; an interval ends at each block that every agent has."""

    def __init__(self, n: int, block_ticks: int) -> None:
        self.n, self.block_ticks = n, block_ticks
        self.latest: dict[int, tuple[int, int]] = {}
        self.tables: dict[int, dict[int, tuple[int, tuple[float, float, float]]]] = {}
        self.boundary: int | None = None

    def merge(self, records: tuple[Record, ...]) -> bool:
        changed = False
        for rec in records:
            have = self.latest.get(rec.origin)
            if not rec.sums or len(rec.sums) > MAX_RECORD_BLOCKS or \
                    rec.block - len(rec.sums) + 1 < rec.epoch:
                continue
            if have is None and len(self.latest) >= self.n:
                continue
            if have is None or (rec.epoch, rec.block) > have:
                self.latest[rec.origin] = (rec.epoch, rec.block)
                changed = True
            table = self.tables.setdefault(rec.origin, {})
            floor = -1 if self.boundary is None else self.boundary
            for age, s in enumerate(rec.sums):
                b = rec.block - age
                if b >= floor and b not in table:
                    table[b] = (rec.epoch, s)
                    changed = True
            if len(table) > _MAX_BLOCKS:
                for old in sorted(table)[:len(table) - _MAX_BLOCKS]:
                    del table[old]
        return changed

    def intervals(self) -> list[tuple[int, int, tuple[float, float, float], int, bool]]:
        tables = list(self.tables.values())
        if len(tables) < self.n or not all(tables):
            return []
        top = min(max(t) for t in tables)
        b0 = self.boundary
        out = []
        for b in range(min(min(t) for t in tables) if b0 is None else b0 + 1, top + 1):
            if not all(b in t for t in tables):
                continue
            if b0 is not None:
                total, valid = [0.0, 0.0, 0.0], True
                for t in tables:
                    first, (e1, s1) = t.get(b0), t[b]
                    if first is None or first[0] != e1:
                        valid = False
                        break
                    for c in range(3):
                        total[c] += s1[c] - first[1][c]
                out.append((b0, b, tuple(total), (b - b0) * self.block_ticks, valid))
            b0 = b
        if b0 is not None and b0 != self.boundary:
            self.boundary = b0
            for t in tables:
                for old in [x for x in t if x < b0]:
                    del t[old]
        return out


def _records(rng: random.Random, n: int, blocks: int, window: int) -> list[list[Record]]:
    """Each agent's record of every block it lived through: running sums of random forces,
    `window` newest first; now and then an agent restarts (a new epoch, its sums from zero)."""
    out: list[list[Record]] = []
    for a in range(1, n + 1):
        mine: list[Record] = []
        epoch, run, hist = 0, [0.0, 0.0, 0.0], []
        for b in range(blocks):
            if b > 10 and rng.random() < 0.01:  # restart: a few blocks silent, then anew
                epoch, run, hist = b, [0.0, 0.0, 0.0], []
            for c in range(3):
                run[c] += rng.uniform(-1, 1)
            hist.insert(0, (run[0], run[1], run[2]))
            del hist[window:]
            if b - epoch >= 0:
                mine.append(Record(a, b, epoch, tuple(hist), True, {a % n + 1: (0.1, 0.2)}))
        out.append(mine)
    return out


def _relays(rng: random.Random, records: list[list[Record]], blocks: int, *,
            joins_at: int = 0, outage: tuple[int, int] = (0, 0)):
    """What one receiver gets, block by block: each agent's record of a random recent block
    (late by up to 12 blocks, like the long way round a ring), twice now and then, sometimes
    none for a stretch long enough to leave a gap in the window. The last agent is first heard
    of at block `joins_at` (until then no interval: the others' tables fill from any side), and
    is silent over `outage` (the others' tables grow to their bound meanwhile)."""
    by_block = [{r.block: r for r in mine} for mine in records]
    silent = [0] * len(records)
    silent[-1] = joins_at
    for now in range(20, blocks):  # the receiver joins a team already running
        if now == outage[0] and outage[1] > outage[0]:
            silent[-1] = outage[1] - outage[0]
        relay: list[Record] = []
        for a, have in enumerate(by_block):
            if silent[a]:
                silent[a] -= 1
                continue
            if rng.random() < 0.02:
                silent[a] = rng.randrange(5, 40)
            for _ in range(rng.choice((1, 1, 1, 2))):
                rec = have.get(now - rng.randrange(0, 13))
                if rec is not None:
                    relay.append(rec)
        rng.shuffle(relay)
        yield tuple(relay)


def _share(records: tuple[Record, ...]) -> Share:
    return Share(2, 1234, 2.468, (0.01, -0.02), 2, {1: None}, None, (), None, 0, ledger=records)


@pytest.mark.parametrize("seed,window,blocks,joins_at,outage", [
    (1, 4, 600, 0, (0, 0)), (2, 13, 600, 40, (0, 0)), (3, 32, 600, 60, (0, 0)),
    (4, 4, 1500, 30, (200, 1300))])
def test_merge_and_skipping_held_records_match_the_reference(
        seed: int, window: int, blocks: int, joins_at: int, outage: tuple[int, int]) -> None:
    rng = random.Random(seed)
    n = 5
    records = _records(rng, n, blocks, window)
    ledger, reference = Ledger(1, n, window=window), ReferenceSums(n, 10)
    skipped = 0
    intervals = []
    for relay in _relays(rng, records, blocks, joins_at=joins_at, outage=outage):
        payload = codec.decode("share", codec.encode("share", share_to_wire(_share(relay))))
        kept = share_from_wire(2, payload, ledger).ledger
        skipped += len(relay) - len(kept)
        assert ledger.merge(kept) == reference.merge(relay)
        got = [(i.first, i.last, i.total, i.ticks, i.valid) for i in ledger.intervals()]
        assert got == reference.intervals()
        intervals += got
        assert {a: (r.epoch, r.block) for a, r in ledger.latest.items()} == reference.latest
    # Exercised: skipping, gaps (an interval over a block someone lacks), restarts (an interval
    # that cannot be summed), and most blocks still summed.
    assert skipped > blocks / 2
    assert any(last - first > 1 for first, last, *_ in intervals)
    assert any(not valid for *_, valid in intervals)
    assert sum(last - first for first, last, *_ in intervals) > blocks / 2


def test_a_record_held_is_one_whose_merge_changes_nothing() -> None:
    rng = random.Random(7)
    n, blocks = 4, 300
    records = _records(rng, n, blocks, 8)
    ledger, reference = Ledger(1, n, window=8), ReferenceSums(n, 10)
    held = 0
    for relay in _relays(rng, records, blocks):
        for rec in relay:
            holds = ledger.holds(rec.origin, rec.epoch, rec.block, len(rec.sums))
            changed = reference.merge((rec,))
            assert ledger.merge((rec,)) == changed
            if holds:
                held += 1
                assert not changed, rec
        assert [(i.first, i.last, i.total, i.ticks, i.valid) for i in ledger.intervals()] == \
            reference.intervals()
    assert held > blocks


def test_an_older_record_still_brings_the_blocks_before_the_first_interval() -> None:
    """Before any interval, a late record reaching further back than what is held is not held:
    its older blocks go in, and the first interval starts there (one block later it would not
    matter: the boundary is set)."""
    def rec(origin: int, block: int) -> Record:
        sums = tuple((float(b), 2.0 * b, 0.5 * b) for b in range(block, block - 4, -1))
        return Record(origin, block, 0, sums, True, {3 - origin: (0.1, 0.0)})

    ledger, reference = Ledger(1, 2, window=4), ReferenceSums(2, 10)
    first = (rec(1, 41),)  # blocks 38-41: a gapless table
    assert ledger.merge(first) == reference.merge(first)
    assert ledger.intervals() == reference.intervals() == []  # agent 2 not heard of yet
    late = (rec(2, 39), rec(1, 38))  # 36-39, and agent 1's 35-38, older than its latest
    assert not ledger.holds(1, 0, 38, 4)
    payload = codec.decode("share", codec.encode("share", share_to_wire(_share(late))))
    kept = share_from_wire(2, payload, ledger).ledger
    assert [(r.origin, r.block) for r in kept] == [(2, 39), (1, 38)]
    assert ledger.merge(kept) == reference.merge(late)
    got = [(i.first, i.last, i.total, i.ticks) for i in ledger.intervals()]
    assert got == [(36, 37, (2.0, 4.0, 1.0), 10), (37, 38, (2.0, 4.0, 1.0), 10),
                   (38, 39, (2.0, 4.0, 1.0), 10)]
    assert [i[:4] for i in reference.intervals()] == got
    assert ledger.holds(1, 0, 38, 4)  # now it is held: and the boundary is past its blocks
