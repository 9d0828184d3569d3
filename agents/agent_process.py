"""The agent process (`agents agent <i>`): one estimator, its neighbours over Zenoh.

It subscribes only to its own measurement key and its neighbours' share keys (neighbour-only
communication is enforced here: Zenoh's gossip makes the transport a full mesh), steps once per
measurement, and publishes its share and its estimate. Each neighbour's messages pass through the
fault model of link j→i at arrival (DESIGN.md: faults apply at the receiver), judged on rig time so
that scheduled partitions happen at the same tick as offline.

Tick discipline. Measurement k is stepped with the neighbour shares of ticks ≤ k-1 that have been
delivered — exactly what the offline replay's in-process network provides — so with faults off a
live run and the replay of its recorded measurements agree.

Edges. A neighbour whose liveliness token disappears (crash) or whose shares stop arriving for
`silence_s` while measurements keep coming (a frozen process) loses its edge at once; the
estimator recomputes its Metropolis weights from the degrees it knows. The edge returns with the
neighbour's token or its next share.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from agents.estimator import AgentEstimator, preset
from agents.estimator.messages import Share
from agents.latency import LatencyHistogram
from agents.processes import parent_watch
from agents.wire import estimate_to_wire, measurement_from_wire, share_from_wire, share_to_wire
from topologies import Topology
from transport import keys
from transport.bridge import Publisher, Received, declare_alive, subscribe_to_queue, watch_alive
from transport.codec import MessageError, RejectCounter, decode_or_count
from transport.fault_delivery import DelayedDelivery
from transport.fault_spec import FaultSpecError, parse_fault_change
from transport.faults import FaultPlan, LinkModel
from transport.session import open_session, peer_config

log = logging.getLogger(__name__)


@dataclass
class AgentOptions:
    agent: int
    topology: Topology
    estimator: str = "default"
    rate_hz: float = 500.0
    namespace: str = "rospo"
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    plan: FaultPlan = field(default_factory=FaultPlan)
    silence_s: float = 0.08
    health_period_s: float = 0.2


class AgentNode:
    """The asyncio side of one agent: everything here runs on the loop thread."""

    def __init__(self, opts: AgentOptions, session: Any, loop: asyncio.AbstractEventLoop) -> None:
        self.opts = opts
        self.loop = loop
        self.session = session
        self.i = opts.agent
        topo = opts.topology
        self.neighbours = topo.neighbours(self.i)
        cfg = preset(opts.estimator).with_rate(opts.rate_hz)
        self.ts = cfg.ts
        self.estimator = AgentEstimator(self.i, self.neighbours, topo.n, cfg)
        ns = opts.namespace
        self.share_pub = Publisher(session, keys.share_key(ns, self.i), "share", express=True)
        self.estimate_pub = Publisher(session, keys.estimate_key(ns, self.i), "estimate",
                                      express=True)
        self.rejects = RejectCounter(f"agent {self.i}")
        self.neighbour_rejects = {j: RejectCounter(f"agent {self.i} from {j}")
                                  for j in self.neighbours}
        self.links = {j: LinkModel(opts.plan, j, self.i) for j in self.neighbours}
        self.delivery = {j: DelayedDelivery(loop, self.links[j], self._delivered)
                         for j in self.neighbours}
        self.pending: list[Share] = []
        self.received = Counter()  # raw arrivals per neighbour
        self.last_arrival: dict[int, float] = {}
        self.down: dict[int, str] = {}  # neighbour -> why its edge is dropped
        self.alive: set[int] = set()
        self.latency = LatencyHistogram()
        self.ticks = 0
        self.late_ticks = 0
        self.missed_ticks = 0
        self.last_k: int | None = None
        self.last_meas_at = 0.0
        self.last_health = 0.0
        self.stopped = asyncio.Event()
        self.stop_reason = ""
        self._subs: list[Any] = []

    # -- wiring --------------------------------------------------------------------------------
    def start(self) -> None:
        ns, loop = self.opts.namespace, self.loop
        self._subs.append(subscribe_to_queue(self.session, keys.meas_key(ns, self.i), loop,
                                             self._on_meas))
        for j in self.neighbours:
            self._subs.append(subscribe_to_queue(
                self.session, keys.share_key(ns, j), loop,
                lambda r, j=j: self._on_share(j, r)))
        self._subs.append(subscribe_to_queue(self.session, keys.faults_key(ns), loop,
                                             self._on_faults))
        self._subs.append(subscribe_to_queue(self.session, keys.stop_key(ns), loop,
                                             self._on_stop))
        self._subs.append(watch_alive(self.session, keys.alive_agents_wildcard(ns), loop,
                                      self._on_alive))
        self.token = declare_alive(self.session, keys.alive_agent_key(ns, self.i))
        self._watchdog = loop.create_task(self._silence_watchdog())

    def close(self) -> None:
        self._watchdog.cancel()
        for d in self.delivery.values():
            d.close()
        for sub in self._subs:
            sub.close()
        self.share_pub.close()
        self.estimate_pub.close()
        with contextlib.suppress(Exception):
            self.token.undeclare()

    # -- inputs --------------------------------------------------------------------------------
    def _on_meas(self, r: Received) -> None:
        msg = decode_or_count("meas", r.payload, self.rejects, r.key)
        if msg is None:
            return
        k = msg["k"]
        if self.last_k is not None and k <= self.last_k:
            self.rejects.add("old measurement", f"k={k} after {self.last_k}")
            return
        if self.last_k is not None and k > self.last_k + 1:
            self.missed_ticks += k - self.last_k - 1
        self.last_k = k
        self.last_meas_at = self.loop.time()
        self._step(msg)

    def _on_share(self, j: int, r: Received) -> None:
        msg = decode_or_count("share", r.payload, self.neighbour_rejects[j], r.key)
        if msg is None:
            return
        try:
            share = share_from_wire(j, msg)
        except (ValueError, TypeError, KeyError) as exc:
            self.neighbour_rejects[j].add("bad share", str(exc))
            return
        now = self.loop.time()
        self.received[j] += 1
        self.last_arrival[j] = now
        if self.down.get(j) == "silent":
            self._restore(j, "its shares arrive again")
        self.delivery[j].submit(share, now, share.t)

    def _delivered(self, share: Share) -> None:
        self.pending.append(share)

    def _on_faults(self, r: Received) -> None:
        msg = decode_or_count("faults", r.payload, self.rejects, r.key)
        if msg is None:
            return
        topo = self.opts.topology
        try:
            change = parse_fault_change(msg["spec"], agents=topo.agents, edges=topo.edges)
        except FaultSpecError as exc:
            self.rejects.add("bad fault change", str(exc))
            return
        at = self.estimator.t or 0.0
        self.opts.plan = self.opts.plan.with_update(change, at=at)
        for link in self.links.values():
            link.set_plan(self.opts.plan)
        log.info("agent %d: faults changed at t=%.3f: %s", self.i, at, change.describe())

    def _on_stop(self, r: Received) -> None:
        msg = decode_or_count("stop", r.payload, self.rejects, r.key)
        self.stop(msg["reason"] if msg else "stop message")

    def stop(self, reason: str) -> None:
        if not self.stopped.is_set():
            self.stop_reason = reason
            self.stopped.set()

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            _kind, j = keys.parse_key(self.opts.namespace, key)
        except keys.KeyExprError:
            return
        if j is None or j not in self.neighbours:
            return
        if alive:
            self.alive.add(j)
            if self.down.get(j) == "gone":
                self._restore(j, "its liveliness token is back")
        else:
            self.alive.discard(j)
            self._drop(j, "gone", "its liveliness token disappeared")

    async def _silence_watchdog(self) -> None:
        period = min(0.01, self.opts.silence_s / 4)
        while True:
            await asyncio.sleep(period)
            now = self.loop.time()
            if now - self.last_meas_at > self.opts.silence_s:
                continue  # the rig is not ticking: silence says nothing about the neighbours
            for j in self.neighbours:
                seen = self.last_arrival.get(j)
                if j not in self.down and seen is not None and now - seen > self.opts.silence_s:
                    self._drop(j, "silent", f"no share for {1e3 * (now - seen):.0f} ms")

    def _drop(self, j: int, why: str, detail: str) -> None:
        if j in self.down:
            return
        self.down[j] = why
        self.estimator.drop_neighbour(j)
        log.warning("agent %d: edge to %d dropped: %s", self.i, j, detail)

    def _restore(self, j: int, detail: str) -> None:
        if self.down.pop(j, None) is not None:
            self.estimator.add_neighbour(j)
            log.warning("agent %d: edge to %d restored: %s", self.i, j, detail)

    # -- the tick --------------------------------------------------------------------------------
    def _step(self, msg: dict[str, Any]) -> None:
        meas = measurement_from_wire(msg)
        k = meas.k
        inbox = [s for s in self.pending if s.k < k]
        if len(inbox) != len(self.pending):
            self.pending = [s for s in self.pending if s.k >= k]  # early: wait for the next tick
        else:
            self.pending = []
        share, est = self.estimator.step(meas, inbox)
        self._publish(self.share_pub, share_to_wire(share))
        out = estimate_to_wire(est)
        wall = msg.get("wall")
        if wall is not None:
            lat = time.time() - wall
            self.latency.add(lat)
            out["lat_ms"] = lat * 1e3
            late = lat > self.ts
            out["late"] = late
            self.late_ticks += late
        self.ticks += 1
        now = self.loop.time()
        if now - self.last_health >= self.opts.health_period_s:
            self.last_health = now
            out["health"] = self.health()
        self._publish(self.estimate_pub, out)

    def _publish(self, pub: Publisher, msg: dict[str, Any]) -> None:
        """Publish; a message that does not fit its schema (a bug) is counted, not fatal."""
        try:
            pub.put(msg)
        except MessageError as exc:
            self.rejects.add(f"unpublishable {pub.kind}", exc.reason)

    def health(self) -> dict[str, Any]:
        """Counters for the supervisor's table and the run summary."""
        stale = {j: self.estimator.counters[j]["stale"] for j in self.neighbours}
        links = {}
        for j, link in self.links.items():
            links[f"{j}->{self.i}"] = replace(link.stats(), stale=stale[j]).to_dict()
        return {
            "ticks": self.ticks, "late_ticks": self.late_ticks, "missed_ticks": self.missed_ticks,
            "latency_ms": self.latency.to_dict(), "cpu_s": time.process_time(),
            "rejected": self.rejects.total + sum(r.total for r in self.neighbour_rejects.values()),
            "neighbours": {str(j): {"up": j not in self.down, "received": self.received[j],
                                    "stale": stale[j],
                                    "rejected": self.neighbour_rejects[j].total}
                           for j in self.neighbours},
            "links": links,
        }


async def run_agent(opts: AgentOptions) -> int:
    loop = asyncio.get_running_loop()
    config = peer_config(connect=list(opts.connect) or None, config_file=opts.zenoh_config)
    with open_session(config) as session:
        node = AgentNode(opts, session, loop)
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, node.stop, f"signal {sig.name}")
        node.start()
        watch = loop.create_task(parent_watch(lambda: node.stop("supervisor gone")))
        log.info("agent %d up: neighbours %s", opts.agent, list(node.neighbours))
        try:
            await node.stopped.wait()
            # A last health report, so the supervisor's summary has the final counts.
            node.estimate_pub.put({**_last_estimate(node), "health": node.health(), "final": True})
        finally:
            watch.cancel()
            node.close()
    log.info("agent %d stopped: %s", opts.agent, node.stop_reason)
    return 0


def _last_estimate(node: AgentNode) -> dict[str, Any]:
    est = node.estimator
    return {"v": 1, "k": est.k or 0, "t": est.t or 0.0, "omega": None, "z": None, "z_c": None,
            "J": None, "m": None, "v_c": None, "f_mean": None, "eta": None, "d": None,
            "phase": "stopped"}


def main(opts: AgentOptions) -> int:
    return asyncio.run(run_agent(opts))
