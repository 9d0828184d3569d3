"""The supervisor's feed (agents/apps/supervisor.py, RunFeed) over a real Zenoh router: the rig
sends its truth less often than the agents send estimates (hardware.process.TRUTH_FLUSH_S), so
an estimate that arrives before its tick's truth waits for it instead of going unscored."""

from __future__ import annotations

import asyncio
import uuid

import pytest
from test_run_state import AGENTS, estimate, truth_messages
from waiting import eventually

from agents.apps.supervisor import RunFeed
from agents.formats.run_state import RunState
from agents.formats.wire import estimate_to_wire
from transport import codec, keys
from transport.bridge import Publisher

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
