"""A share through the wire: encoded, validated, decoded back to the same Share; a relayed record
the receiver already has is left out, and that changes nothing in the receiver's ledger."""

from __future__ import annotations

import json
import math
import random
import struct

import msgpack
import pytest

from agents.estimator.ledger import Ledger, Record
from agents.estimator.messages import Share
from agents.formats.wire import share_as_version_1, share_from_wire, share_to_wire
from transport import codec


def _record(origin: int, block: int, rng: random.Random) -> Record:
    sums = tuple((rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-1, 1)) for _ in range(4))
    return Record(origin, block, 0, sums, True, {origin + 1: (0.1 * origin, 0.2), origin + 2: None})


def _share(records: tuple[Record, ...]) -> Share:
    return Share(2, 1234, 2.468, (0.01, -0.02), 2, {1: (0.3, 0.1), 3: None}, (0.05, 0.04),
                 ((1.0, 2.0, 0.5),), 0.4, 4, ledger=records)


def _through_wire(share: Share, known: Ledger | None = None) -> Share:
    payload = codec.encode("share", share_to_wire(share))
    return share_from_wire(share.sender, codec.decode("share", payload), known)


def test_a_share_survives_the_wire() -> None:
    rng = random.Random(1)
    sent = _share(tuple(_record(a, 40 + a, rng) for a in range(1, 5)))
    got = _through_wire(sent)
    for name in ("sender", "k", "t", "vel", "deg", "zij", "z", "consensus", "omega", "ready"):
        assert getattr(got, name) == getattr(sent, name), name
    assert [(r.origin, r.block, r.epoch, r.sums, r.ready, r.edges) for r in got.ledger] == \
        [(r.origin, r.block, r.epoch, r.sums, r.ready, r.edges) for r in sent.ledger]


def test_known_records_are_left_out_and_the_ledger_ends_the_same() -> None:
    rng = random.Random(2)
    full, filtered = Ledger(1, 4), Ledger(1, 4)
    history = {a: [_record(a, b, rng) for b in range(10, 30)] for a in range(2, 5)}
    left_out = 0
    for step in range(60):
        # Each relay: every origin's record of some recent block, often one already known.
        relay = tuple(history[a][min(19, step // 3 + rng.randrange(-1, 2))] for a in range(2, 5))
        share = _share(relay)
        whole, pruned = _through_wire(share), _through_wire(share, filtered)
        left_out += len(whole.ledger) - len(pruned.ledger)
        assert full.merge(whole.ledger) == filtered.merge(pruned.ledger)
        assert {a: (r.block, r.sums) for a, r in full.latest.items()} == \
            {a: (r.block, r.sums) for a, r in filtered.latest.items()}
        assert [(i.first, i.last, i.total) for i in full.intervals()] == \
            [(i.first, i.last, i.total) for i in filtered.intervals()]
    assert left_out > 20  # the filter did work: relays repeat what is known


def test_relaying_what_came_in_sends_the_same_bytes() -> None:
    """A record decoded from a share and relayed again goes out in the wire form it came in
    (kept, not rebuilt): the relay's payload is byte for byte that of building it afresh, also
    after a newer record of the same origin replaced it."""
    rng = random.Random(3)
    for block in (50, 51, 52):
        sent = _share(tuple(_record(a, block + a, rng) for a in range(1, 5)))
        first = codec.encode("share", share_to_wire(sent))
        got = share_from_wire(2, codec.decode("share", first))
        assert [(r.origin, r.block, r.sums) for r in got.ledger] == \
            [(r.origin, r.block, r.sums) for r in sent.ledger]  # not an older block's form
        relay = _share(got.ledger)
        fresh = _share(tuple(Record(r.origin, r.block, r.epoch, r.sums, r.ready, dict(r.edges))
                             for r in got.ledger))
        assert codec.encode("share", share_to_wire(relay)) == first
        assert codec.encode("share", share_to_wire(fresh)) == first


def _ledger_view(share: Share) -> list[tuple]:
    return [(r.origin, r.block, r.epoch, r.sums, r.ready, r.edges) for r in share.ledger]


def test_ledger_sums_travel_packed_and_version_1_lists_still_read() -> None:
    """Share version 3 packs each record's sums as float64 bytes (exact); a version-1 share,
    as older agents sent and recordings store, with the sums as lists reads the same."""
    rng = random.Random(3)
    sent = _share(tuple(_record(a, 40 + a, rng) for a in range(1, 5)))
    wire = codec.decode("share", codec.encode("share", share_to_wire(sent)))
    assert wire["v"] == codec.PACKED_SHARE_VERSION
    assert all(type(item[4]) is bytes and len(item[4]) == 4 * 24 for item in wire["ledger"])
    v1 = share_as_version_1(wire)
    assert v1["v"] == 1 and all(type(item[4]) is list for item in v1["ledger"])
    json.dumps(v1)  # what a recording stores
    from_v1 = share_from_wire(2, codec.decode("share", codec.encode("share", v1)))
    assert _ledger_view(from_v1) == _ledger_view(share_from_wire(2, wire)) == _ledger_view(sent)
    assert share_as_version_1(share_to_wire(_share(()))) == share_to_wire(_share(()))


def test_a_packed_sum_that_is_not_finite_is_refused() -> None:
    """The codec checks packed sums for whole blocks only; the unpacking refuses NaN and inf,
    in a share and in what a recording would store."""
    rng = random.Random(4)
    for bad in (math.nan, math.inf, -math.inf):
        wire = codec.decode("share", codec.encode("share", share_to_wire(
            _share((_record(3, 7, rng),)))))
        item = wire["ledger"][0]
        item[4] = item[4][:24] + struct.pack("<d", bad) + item[4][32:]
        wire = codec.decode("share", codec.encode("share", wire))  # the codec lets it through
        with pytest.raises(ValueError, match="not finite"):
            share_from_wire(2, wire)
        with pytest.raises(ValueError, match="not finite"):
            share_as_version_1(wire)


def test_a_share_of_an_unknown_version_is_refused() -> None:
    """Versions 1 and 3 are a share's; a meas stays at 1 (an older reader, whose check is
    version 1 for every kind, refuses a packed share by its version, not by its sums)."""
    rng = random.Random(5)
    msg = share_to_wire(_share((_record(3, 7, rng),)))
    with pytest.raises(codec.MessageError, match="unsupported version"):
        codec.decode("share", msgpack.packb({**msg, "v": 4}))
    meas = {**codec.example("meas"), "v": codec.PACKED_SHARE_VERSION}
    with pytest.raises(codec.MessageError, match="unsupported version"):
        codec.decode("meas", msgpack.packb(meas))
