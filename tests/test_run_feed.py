"""The supervisor's feed (agents/apps/supervisor.py, RunFeed) over a real Zenoh router: the rig
sends its truth less often than the agents send estimates (hardware.process.TRUTH_FLUSH_S), so
an estimate that arrives before its tick's truth waits for it instead of going unscored; and the
rig's stop message gives the run its reason even when the rig's exit is seen first."""

from __future__ import annotations

import asyncio
import sys
import time
import uuid

import pytest
from test_run_state import AGENTS, estimate, truth_messages
from waiting import eventually

from agents.apps.supervisor import RIG_REASON_WAIT_S, RunFeed, Supervisor, UpOptions
from agents.formats.run_state import RunState
from agents.formats.wire import estimate_to_wire
from hardware.processes import ManagedProcess
from topologies import load_topology
from transport import codec, keys
from transport.bridge import Publisher
from transport.faults import FaultPlan

pytestmark = pytest.mark.slow


async def test_an_estimate_ahead_of_the_truth_waits_for_it(open_peer) -> None:
    ns = f"feed{uuid.uuid4().hex[:6]}"
    rig, agent, supervisor = open_peer(), open_peer(), open_peer()
    state = RunState(AGENTS)
    feed = RunFeed(supervisor, ns, state, codec.RejectCounter("test"),
                   asyncio.get_running_loop(), lambda key, alive: None)
    truth = truth_messages(60)
    wires = [estimate_to_wire(estimate(2, k, float(truth[k]["t"]))) for k in range(0, 60, 5)]
    view = state.views[2]
    with Publisher(rig, keys.truth_key(ns), "truth") as truth_pub, \
            Publisher(agent, keys.estimate_key(ns, 2), "estimate") as estimate_pub:
        await asyncio.sleep(0.5)  # the subscriptions reach the publishers
        truth_pub.put_batch(truth[:30])
        estimate_pub.put_batch(wires[:10])  # ticks 0-45: the last four ahead of the truth

        def polled(count: int) -> bool:
            feed.poll()
            return view.count == count

        assert await eventually(lambda: polled(6))  # ticks 0-25 scored, 30-45 wait
        assert len(view.recent) == 6 and view.estimate is not None and view.estimate.k == 25
        truth_pub.put_batch(truth[30:])
        estimate_pub.put_batch(wires[10:])
        assert await eventually(lambda: polled(12))
        assert len(view.recent) == 12  # every estimate met its truth

        # The run's end: what is still ahead of the truth counts, unscored.
        estimate_pub.put(estimate_to_wire(estimate(2, 70, 0.14)))
        assert await eventually(lambda: polled(12) and bool(feed._waiting))
        feed.poll(final=True)
        assert view.count == 13 and view.estimate.k == 70 and len(view.recent) == 12
    feed.close()


async def _hardware_exits(sup: Supervisor) -> None:
    child = ManagedProcess("hardware", [sys.executable, "-c", "pass"], max_restarts=0)
    sup.children["hardware"] = child
    child.start()
    assert child.proc is not None
    await asyncio.get_running_loop().run_in_executor(None, child.proc.wait)
    sup._check_children()  # the exit is seen before any stop message
    assert sup.stop_reason is None


async def test_the_rigs_own_reason_ends_the_run_when_its_exit_is_seen_first(open_peer) -> None:
    """The hardware process sends its stop message, then exits; when the supervisor sees the exit
    before the message, the run still ends with the rig's reason, not a bare "rig stopped"."""
    ns = f"end{uuid.uuid4().hex[:6]}"
    rig, session = open_peer(), open_peer()
    sup = Supervisor(UpOptions("line4", load_topology("line4"), FaultPlan(), namespace=ns))
    sup._subscribe(session, asyncio.get_running_loop())
    with Publisher(rig, keys.stop_key(ns), "stop") as stop_pub:
        await asyncio.sleep(0.5)  # the subscription reaches the publisher
        await _hardware_exits(sup)
        stop_pub.put({"v": 1, "k": 15000, "t": 30.0, "reason": "duration reached"})
        assert await eventually(lambda: sup.state.stop_requested is not None)
        assert not await sup._watch_once(time.monotonic())
    assert sup.stop_reason == "duration reached"
    sup._feed.close()  # type: ignore[union-attr]


async def test_a_rig_that_ends_without_a_word_stops_the_run(open_peer) -> None:
    ns = f"end{uuid.uuid4().hex[:6]}"
    sup = Supervisor(UpOptions("line4", load_topology("line4"), FaultPlan(), namespace=ns))
    sup._subscribe(open_peer(), asyncio.get_running_loop())
    await _hardware_exits(sup)  # not stopped at once: the reason may still come
    await asyncio.sleep(RIG_REASON_WAIT_S)
    assert not await sup._watch_once(time.monotonic())
    assert sup.stop_reason == "rig stopped"
    sup._feed.close()  # type: ignore[union-attr]
