"""Live = offline, as a deterministic property of the one agent runtime.

The same `AgentRuntime` runs in the agent process (events from Zenoh, monotonic clock) and in
replay (events from a file, rig time). Here a host is emulated event by event: measurements reach
each agent with scheduling jitter, agents step in whatever order their inputs allow, a share
reaches a neighbour after a random physical latency — sometimes before that neighbour has stepped
the same tick; with batches, one share per batch — and nothing is ever compared with a timing
margin. While every share physically arrives before the receiver's next measurement, the
runtime's wait makes the estimates byte for byte those of replay, under any fault setting. When
shares come late (an overloaded host), the runtime steps without them, counts it, and the
estimates stay valid.
"""

from __future__ import annotations

import heapq
import math
import random

import msgpack
import pytest

from agents.estimator import preset
from agents.estimator.messages import Estimate
from agents.formats.wire import estimate_to_wire
from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions
from agents.runtime.replay import replay
from agents.runtime.simulate import simulate_load
from agents.runtime.tick import Tick
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport.faults import FaultPlan, GilbertElliott, LinkFaults, Partition

TS = 0.002
PLANS = {
    "ideal": FaultPlan(),
    "delay, jitter, loss, duplicates, reordering": FaultPlan(default=LinkFaults(
        delay=0.03, jitter=0.01, drop=0.2, duplicate=0.05, reorder=True), seed=4),
    "bursts and a partition": FaultPlan(
        default=LinkFaults(delay=0.005, burst=GilbertElliott(p=0.05, r=0.3)),
        partitions=(Partition(at=2.0, until=3.0, cut=frozenset([frozenset([2, 3])])),), seed=9),
}


def simulated(topology: str, duration_s: float = 6.0) -> tuple[object, list[Tick]]:
    topo = load_topology(topology)
    run = simulate_load(LoadParams.random(3, topo.n), topo.agents, duration_s=duration_s, rate_hz=1 / TS,
                        vel_noise_std=0.002, seed=5)
    return topo, run.ticks


def packed(est: Estimate) -> bytes:
    return msgpack.packb(estimate_to_wire(est), use_bin_type=True)


def offline(topo, ticks: list[Tick], plan: FaultPlan, batch: int = 1) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {i: [] for i in topo.agents}
    replay(ticks, topo, preset("default"), plan=plan, batch_ticks=batch,
           on_estimate=lambda est: out[est.agent].append(packed(est)))
    return out


def emulated_host(topo, ticks: list[Tick], plan: FaultPlan, *, latency_s: tuple[float, float],
                  wait_s: float, seed: int, batch: int = 1,
                  ) -> tuple[dict[int, list[bytes]], dict[int, int], int]:
    """Every agent's estimates when the host delivers a message after a random physical latency
    (half the time under 0.5 ms, otherwise uniform in `latency_s`) and a measurement up to 0.3 ms
    after its batch's last tick. An agent sends the shares of one wake-up in one message. Also:
    waits that ran out per agent, and how often a measurement was held."""
    rng = random.Random(seed)
    held_back = 0
    link_free: dict[tuple[int, int], float] = {}

    def latency() -> float:
        return rng.uniform(0.0, 5e-4) if rng.random() < 0.5 else rng.uniform(*latency_s)

    runtimes = {i: AgentRuntime(i, topo.neighbours(i), topo.n, preset("default"), plan,
                                RuntimeOptions(wait_s=wait_s, batch_ticks=batch))
                for i in topo.agents}
    for i, runtime in runtimes.items():  # liveliness tokens come before the rig ticks
        for j in topo.neighbours(i):
            runtime.neighbour_alive(j, True)
    out: dict[int, list[bytes]] = {i: [] for i in topo.agents}
    events: list[tuple[float, int, str, int, object]] = []
    seq = 0

    def schedule(when: float, kind: str, agent: int, item: object) -> None:
        nonlocal seq
        heapq.heappush(events, (when, seq, kind, agent, item))
        seq += 1

    for first in range(0, len(ticks), batch):  # the rig publishes a batch after its last tick
        group = ticks[first:first + batch]
        for i in topo.agents:  # ... and each agent hears it a little later
            when = group[-1].t + rng.uniform(0.0, 3e-4)
            for tick in group:
                schedule(when, "meas", i, tick.by_agent[i])

    def step_ready(i: int, now: float) -> None:
        nonlocal held_back
        runtime = runtimes[i]
        held = runtime.next_step(now)
        held_back += held is None and bool(runtime.held)
        shares = []
        while held is not None:
            share, est = runtime.step(held.meas)
            out[i].append(packed(est))
            sent = runtime.outgoing(share)
            if sent is not None:
                shares.append(sent)
            held = runtime.next_step(now)
        if shares:
            for j in topo.neighbours(i):  # one publisher's samples keep their order (Zenoh)
                arrival = max(now + latency(), link_free.get((i, j), 0.0))
                link_free[(i, j)] = arrival
                schedule(arrival, "shares", j, shares)

    while events:
        now, _, kind, i, item = heapq.heappop(events)
        runtime = runtimes[i]
        if kind == "meas":
            runtime.measurement(item, now)  # type: ignore[arg-type]
        elif kind == "shares":
            for share in item:  # type: ignore[attr-defined]
                runtime.share(share, now)
        else:  # a held measurement's wait ran out
            pass
        step_ready(i, now)
        deadline = runtime.deadline()
        if deadline is not None and runtime.held:
            schedule(deadline, "deadline", i, None)
    return out, {i: r.waits_expired for i, r in runtimes.items()}, held_back


@pytest.mark.parametrize("name", list(PLANS))
@pytest.mark.parametrize("topology", ["line4", "ring:5"])
def test_live_host_and_replay_give_byte_identical_estimates(topology: str, name: str) -> None:
    topo, ticks = simulated(topology)
    plan = PLANS[name]
    expected = offline(topo, ticks, plan)
    # Physical latencies under a tick: shares of tick k-1 often arrive after measurement k, and
    # a neighbour's share of tick k sometimes before the receiver has stepped k.
    live, expired, held_back = emulated_host(topo, ticks, plan, latency_s=(0.0016, 0.00199),
                                             wait_s=math.inf, seed=3)
    assert set(expired.values()) == {0} and held_back > len(ticks) // 4
    for i in topo.agents:
        assert len(live[i]) == len(ticks)
        assert live[i] == expected[i], f"agent {i}: live and offline differ"


@pytest.mark.parametrize("batch", [4, 7])
def test_batched_host_and_replay_give_byte_identical_estimates(batch: int) -> None:
    """Measurements come B ticks at a time and each agent sends a wake-up's shares in one
    message: replay with the same B sees the very same deliveries."""
    topo, ticks = simulated("ring:5", duration_s=4.0)
    plan = PLANS["delay, jitter, loss, duplicates, reordering"]
    expected = offline(topo, ticks, plan, batch=batch)
    # Latencies up to a batch period (but under it): the wait now spans a batch.
    period = batch * TS
    live, expired, held_back = emulated_host(topo, ticks, plan, batch=batch, wait_s=math.inf,
                                             latency_s=(0.8 * period, 0.99 * period), seed=4)
    assert set(expired.values()) == {0} and held_back > 0
    for i in topo.agents:
        assert live[i] == expected[i], f"agent {i}: live and offline differ"
    # On an ideal network batching does change when a share is seen:
    assert offline(topo, ticks, FaultPlan(), batch=batch) != offline(topo, ticks, FaultPlan())


def test_the_wait_is_what_makes_them_identical() -> None:
    """Without waiting for the neighbours' previous shares, the same host gives other estimates
    (so the identity above is not vacuous)."""
    topo, ticks = simulated("line4", duration_s=3.0)
    expected = offline(topo, ticks, FaultPlan())
    live, expired, _ = emulated_host(topo, ticks, FaultPlan(), latency_s=(0.0016, 0.00199),
                                     wait_s=0.0, seed=3)
    assert sum(expired.values()) > 0
    assert any(live[i] != expected[i] for i in topo.agents)


def test_an_overloaded_host_steps_without_late_shares_and_stays_valid() -> None:
    """Shares 0–6 ms late on a 2 ms tick: steps go ahead after a 1 ms wait; estimates stay
    finite and close to replay's at the end."""
    topo, ticks = simulated("line4", duration_s=8.0)
    expected = offline(topo, ticks, FaultPlan())
    live, expired, _ = emulated_host(topo, ticks, FaultPlan(), latency_s=(0.002, 0.006),
                                     wait_s=0.001, seed=8)
    assert all(n > 100 for n in expired.values())
    for i in topo.agents:
        last_live = msgpack.unpackb(live[i][-1])
        last_offline = msgpack.unpackb(expected[i][-1])
        assert last_live["omega"] is not None and math.isfinite(last_live["omega"])
        assert abs(last_live["omega"] - last_offline["omega"]) < 0.02
        for a, b in zip(last_live["z"], last_offline["z"], strict=True):
            assert abs(a - b) < 0.005
