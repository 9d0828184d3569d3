"""One share per batch: with batches of B ticks an agent sends the share of the batch's last tick,
carrying the earlier ticks' velocities (`Share.past`) and the batch's newest ledger relay.

On an ideal network that loses nothing: every estimate is byte for byte what the receivers give
when they get all B shares of each batch (the neighbours keep only the newest state; stage 1 pairs
every tick's velocity either way). A bad peer's `past` is counted, not paired; the codec refuses
a malformed one at the boundary.
"""

from __future__ import annotations

import dataclasses

import msgpack
import pytest

from agents.estimator import preset
from agents.estimator.ledger import Ledger, Record
from agents.estimator.messages import Estimate, Measurement, Share
from agents.formats.wire import estimate_to_wire, share_from_wire, share_to_wire
from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions, live_batch_ticks
from agents.runtime.replay import replay
from agents.runtime.simulate import simulate_load
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport import codec


def _ticks(topology: str, seconds: float):
    topo = load_topology(topology)
    run = simulate_load(LoadParams.random(3, topo.n), topo.agents, duration_s=seconds, rate_hz=500.0,
                        vel_noise_std=0.002, seed=5)
    return topo, run.ticks


def _packed(est: Estimate) -> bytes:
    return msgpack.packb(estimate_to_wire(est), use_bin_type=True)


def _every_share_at_batch_end(topo, ticks, batch: int) -> dict[int, list[bytes]]:
    """The same loop as replay, but every tick's share reaches the neighbours (at the end of its
    batch, as one sample would)."""
    runtimes = {i: AgentRuntime(i, topo.neighbours(i), topo.n, preset("default"),
                                options=RuntimeOptions(batch_ticks=batch)) for i in topo.agents}
    out: dict[int, list[bytes]] = {i: [] for i in topo.agents}
    for tick in ticks:
        shares: list[Share] = []
        for i, runtime in runtimes.items():
            runtime.measurement(tick.by_agent[i], tick.t)
            held = runtime.next_step(tick.t)
            assert held is not None
            share, est = runtime.step(held.meas)
            out[i].append(_packed(est))
            shares.append(share)
        for share in shares:
            for j in topo.neighbours(share.sender):
                runtimes[j].share(share, tick.t)
    return out


@pytest.mark.parametrize("batch", [4, 8])
def test_one_share_per_batch_gives_the_estimates_of_every_share(batch: int) -> None:
    topo, ticks = _ticks("ring:5", 15.0)
    packed: dict[int, list[bytes]] = {i: [] for i in topo.agents}
    result = replay(ticks, topo, preset("default"), batch_ticks=batch,
                    on_estimate=lambda est: packed[est.agent].append(_packed(est)))
    assert result.final[1].m is not None  # the whole cascade ran, mass included
    every = _every_share_at_batch_end(topo, ticks, batch)
    for i in topo.agents:
        assert packed[i] == every[i], f"agent {i}"
    # ...and a link carried one sample per batch, not per tick
    stats = result.links["2->1"]
    assert stats.sent == pytest.approx(len(ticks) / batch, abs=1)


def _runtime(batch: int, team: str = "ledger") -> AgentRuntime:
    cfg = dataclasses.replace(preset("default"), team=team)
    return AgentRuntime(1, (2,), 2, cfg, options=RuntimeOptions(batch_ticks=batch))


def _outgoing(runtime: AgentRuntime, ks: range,
              relays: dict[int, tuple[Record, ...]] | None = None) -> list[Share]:
    sent = []
    for k in ks:
        meas = Measurement(k, k * 0.002, (1.0, 0.5), (0.01 * k, -0.02 * k))
        share, _ = runtime.step(meas)
        if relays is not None and share.ledger:
            relays[share.k] = share.ledger
        out = runtime.outgoing(share)
        if out is not None:
            sent.append(out)
    return sent


def test_a_batch_share_carries_the_earlier_velocities_and_the_newest_relay() -> None:
    relays: dict[int, tuple[Record, ...]] = {}
    sent = _outgoing(_runtime(8), range(40), relays)
    assert [s.k for s in sent] == [7, 15, 23, 31, 39]
    assert sent[1].past == tuple((k, 0.01 * k, -0.02 * k) for k in range(8, 15))
    assert sent[1].vel == (0.01 * 15, -0.02 * 15)
    # Ledger relays ride on ticks k % 5 == 4 (the first once block 0 ends, at 9):
    # a batch's share carries the newest relay of its ticks, its own tick's if it has one.
    assert sorted(relays) == [9, 14, 19, 24, 29, 34, 39]
    assert [s.ledger for s in sent] == [(), relays[14], relays[19], relays[29], relays[39]]


def test_unbatched_and_consensus_shares_all_go_out() -> None:
    assert [s.k for s in _outgoing(_runtime(1), range(6))] == list(range(6))
    shares = _outgoing(_runtime(4, team="consensus"), range(8))
    assert [s.k for s in shares] == list(range(8)) and all(not s.past for s in shares)


def test_a_missing_last_tick_rides_with_the_next_batch() -> None:
    runtime = _runtime(4)
    sent = _outgoing(runtime, range(3)) + _outgoing(runtime, range(4, 8))  # tick 3 never came
    assert [s.k for s in sent] == [7]
    assert [p[0] for p in sent[0].past] == [0, 1, 2, 4, 5, 6]


def test_a_bad_peers_past_is_counted_not_paired() -> None:
    runtime = _runtime(1)
    est = runtime.estimator
    for k in range(20):
        runtime.step(Measurement(k, k * 0.002, (1.0, 0.5), (0.01, 0.0)))
    good = Share(2, 10, 0.02, (0.0, 0.0), 1, past=((8, 0.0, 0.0), (9, 0.0, 0.0)))
    bad = Share(2, 15, 0.03, (0.004, 0.0), 1, past=((14, 0.0, 0.0), (12, 0.0, 0.0), (15, 0.0, 0.0),
                                                    (3, 0.0, 0.0)))
    est._receive([good])
    assert est.counters[2]["old"] == 0 and est.edges[2].last_t == 0.02
    est._receive([bad])
    assert est.counters[2]["old"] == 3  # 12 after 14, 15 not before the share's own tick, 3
    edge = est.edges[2]
    assert edge.last_t == 0.03 and edge.zdot == (0.01 - 0.004, 0.0)  # the share's own tick last


def test_past_through_the_wire_and_refused_when_malformed() -> None:
    share = Share(2, 7, 0.014, (0.07, -0.14), 1, {1: (0.3, 0.1)}, past=((4, 0.04, -0.08), (5, 0.05, 0)))
    got = share_from_wire(2, codec.decode("share", codec.encode("share", share_to_wire(share))))
    assert got.past == ((4, 0.04, -0.08), (5, 0.05, 0))
    msg = share_to_wire(share)
    for bad, reason in [([[4, 0.1]], "past"), ([[-1, 0.0, 0.0]], "past"), ([[4, "x", 0.0]], "past"),
                        ([[4, float("nan"), 0.0]], "past"), ([[k, 0.0, 0.0] for k in range(64)], "past"),
                        ({"4": [0.0, 0.0]}, "past")]:
        payload = msgpack.packb({**msg, "past": bad}, use_bin_type=True)
        with pytest.raises(codec.MessageError, match=reason):
            codec.decode("share", payload)


def test_the_ledger_window_covers_sixteen_messages_of_a_batch() -> None:
    cfg = preset("default")
    assert cfg.for_batch(1) is cfg and cfg.ledger_window == 4
    assert [cfg.for_batch(b).ledger_window for b in (2, 4, 8, 16, 64)] == [4, 7, 13, 26, 32]
    thesis = dataclasses.replace(cfg, team="consensus")
    assert thesis.for_batch(8) is thesis
    assert _runtime(8).estimator.ledger.window == 13


def test_agents_of_different_windows_take_each_others_records() -> None:
    """A multi-host run whose hosts were given different --batch: records of 4 and of 13 blocks
    both merge (only more than any configuration makes is refused)."""
    small, large = Ledger(1, 2, window=4), Ledger(2, 2, window=13)
    for k in range(200):
        for ledger in (small, large):
            record = ledger.add_own(k, (1.0, 0.0), 0.1, True, {})
            if record is not None:
                (large if ledger is small else small).merge((record,))
    assert small.rejected == large.rejected == 0
    assert len(small.latest) == len(large.latest) == 2
    assert len(large.latest[2].sums) == 13 and len(small.latest[1].sums) == 4
    too_long = Record(3, 100, 0, ((1.0, 0.0, 0.0),) * 65, True, {})
    assert not small.merge((too_long,)) and small.rejected == 1


def test_agents_up_batches_grow_with_the_team() -> None:
    assert [live_batch_ticks(n) for n in (2, 4, 5, 8, 16, 40)] == [8, 8, 10, 16, 32, 64]
