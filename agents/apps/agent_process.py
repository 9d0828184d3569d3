"""The agent process (`agents agent <i>`): one estimator, its neighbours over Zenoh.

It subscribes only to its own measurement key and its neighbours' share keys (neighbour-only
communication is enforced here: Zenoh's gossip makes the transport a full mesh), steps once per
measurement, and publishes its share (every tick) and its estimate (every `estimate_every`-th
tick: 100 Hz by default, what a table, a plot or a recording needs; every tick with 1). Each
neighbour's messages pass through the fault model of link j→i at arrival (DESIGN.md: faults
apply at the receiver), judged on rig time so that scheduled partitions happen at the same tick
as offline.

Tick discipline. Measurement k is stepped with the neighbour shares of ticks ≤ k-1 whose delivery
time on the fault model (rig time: t_send + the link's drawn delay) is ≤ t_k — exactly what the
offline replay's in-process network delivers. Before stepping, the agent waits (at most
`wait_s`) until every active neighbour's share of tick k-1 has physically arrived, so the host's
own scheduling jitter does not masquerade as network delay: with faults off a live run and the
replay of its recorded measurements agree, and with faults on they see the same deliveries.

One thread. Zenoh's callbacks queue every sample (`transport.inbox.ThreadInbox`) and the
process's main thread takes them out, steps, and publishes — no event loop: at 1 500 samples a
second an asyncio hand-off (self-pipe write, epoll wake-up, pipe read per sample) cost more CPU
than the estimator itself. Shares are not handed over at all: the agent drains them from Zenoh's
ring channels when it wakes, so a tick costs one wake-up (the measurement's), not three.

Edges. A neighbour whose liveliness token disappears (crash) or whose shares stop arriving for
`silence_s` while measurements keep coming (a frozen process) loses its edge at once; the
estimator recomputes its Metropolis weights from the degrees it knows. The edge returns with the
neighbour's token or its next share.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import os
import signal
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from agents.estimator import AgentEstimator, EstimatorConfig, preset
from agents.estimator.messages import Share
from agents.formats.wire import estimate_to_wire, measurement_from_wire, share_from_wire, share_to_wire
from agents.runtime.latency import LatencyHistogram
from hardware.processes import supervisor_gone
from topologies import Topology
from transport import keys
from transport.bridge import Publisher, Received, declare_alive
from transport.codec import MessageError, RejectCounter, decode_or_count
from transport.fault_spec import FaultSpecError, parse_fault_change
from transport.faults import FaultPlan, LinkModel
from transport.inbox import ThreadInbox
from transport.session import open_session, peer_config

log = logging.getLogger(__name__)


@dataclass
class AgentOptions:
    agent: int
    topology: Topology
    estimator: str = "default"
    config: EstimatorConfig | None = None  # overrides `estimator` (e.g. a --consensus choice)
    rate_hz: float = 500.0
    namespace: str = "rospo"
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    plan: FaultPlan = field(default_factory=FaultPlan)
    silence_s: float = 0.08
    wait_s: float = 0.001
    estimate_every: int = 5
    health_period_s: float = 0.2


class AgentNode:
    """One agent's inputs, estimator and outputs; everything runs on the consumer thread."""

    WATCHDOG_S = 0.01

    def __init__(self, opts: AgentOptions, session: Any) -> None:
        self.opts = opts
        self.session = session
        self.i = opts.agent
        topo = opts.topology
        self.neighbours = topo.neighbours(self.i)
        cfg = opts.config or preset(opts.estimator).with_rate(opts.rate_hz)
        self.ts = cfg.ts
        self.estimator = AgentEstimator(self.i, self.neighbours, topo.n, cfg)
        ns = opts.namespace
        # Our own messages, 1 000 a second: receivers validate them, the encoder need not.
        self.share_pub = Publisher(session, keys.share_key(ns, self.i), "share", validate=False)
        self.estimate_pub = Publisher(session, keys.estimate_key(ns, self.i), "estimate",
                                      validate=False)
        self.inbox = ThreadInbox()
        self.rejects = RejectCounter(f"agent {self.i}")
        self.neighbour_rejects = {j: RejectCounter(f"agent {self.i} from {j}")
                                  for j in self.neighbours}
        self.links = {j: LinkModel(opts.plan, j, self.i) for j in self.neighbours}
        self.in_flight: list[tuple[float, int, Share]] = []  # (delivery rig time, seq, share)
        self._seq = 0
        self.arrived_k: dict[int, int] = {}  # newest tick physically received per neighbour
        self.meas_queue: deque[tuple[float, dict[str, Any]]] = deque()
        self.waits_expired = 0
        self.received: Counter[int] = Counter()  # raw arrivals per neighbour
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
        self.stopped = False
        self.stop_reason = ""

    # -- wiring --------------------------------------------------------------------------------
    def start(self) -> None:
        ns, inbox, s = self.opts.namespace, self.inbox, self.session
        inbox.subscribe(s, keys.meas_key(ns, self.i), "meas")
        for j in self.neighbours:
            # Quiet: a share is needed at the next measurement, not at once (transport.inbox).
            inbox.subscribe(s, keys.share_key(ns, j), f"share {j}", quiet=True)
        inbox.subscribe(s, keys.faults_key(ns), "faults")
        inbox.subscribe(s, keys.stop_key(ns), "stop")
        inbox.watch_alive(s, keys.alive_agents_wildcard(ns), "alive")
        self.token = declare_alive(s, keys.alive_agent_key(ns, self.i))

    def close(self) -> None:
        self.inbox.close()
        self.share_pub.close()
        self.estimate_pub.close()
        with contextlib.suppress(Exception):
            self.token.undeclare()

    def run(self) -> None:
        """The consumer loop: samples as they come, timers in between."""
        next_watch = time.monotonic() + self.WATCHDOG_S
        next_parent = time.monotonic() + 0.5
        while not self.stopped:
            now = time.monotonic()
            deadline = next_watch
            if self.meas_queue:
                deadline = min(deadline, self.meas_queue[0][0] + self.opts.wait_s)
            # A held measurement waits for shares: then they must wake us.
            for tag, item in self.inbox.take(max(deadline - now, 0.0),
                                             quiet_wakes=bool(self.meas_queue)):
                if self.stopped:
                    break
                self._dispatch(tag, item)
            now = time.monotonic()
            if self.meas_queue:
                self._try_step()
            if now >= next_watch:
                next_watch = now + self.WATCHDOG_S
                self._silence_watchdog(now)
            if now >= next_parent:
                next_parent = now + 0.5
                if supervisor_gone():
                    self.stop("supervisor gone")

    def _dispatch(self, tag: str, item: Any) -> None:
        if tag == "meas":
            self._on_meas(item)
        elif tag.startswith("share "):
            self._on_share(int(tag[6:]), item)
        elif tag == "alive":
            self._on_alive(*item)
        elif tag == "faults":
            self._on_faults(item)
        elif tag == "stop":
            self._on_stop(item)

    # -- inputs --------------------------------------------------------------------------------
    def _on_meas(self, r: Received) -> None:
        msg = decode_or_count("meas", r.payload, self.rejects, r.key)
        if msg is None:
            return
        k = msg["k"]
        last = self.meas_queue[-1][1]["k"] if self.meas_queue else self.last_k
        if last is not None and k <= last:
            self.rejects.add("old measurement", f"k={k} after {last}")
            return
        if last is not None and k > last + 1:
            self.missed_ticks += k - last - 1
        self.last_meas_at = now = time.monotonic()
        self.meas_queue.append((now, msg))
        self._try_step()

    def _on_share(self, j: int, r: Received) -> None:
        msg = decode_or_count("share", r.payload, self.neighbour_rejects[j], r.key)
        if msg is None:
            return
        try:
            share = share_from_wire(j, msg)
        except (ValueError, TypeError, KeyError) as exc:
            self.neighbour_rejects[j].add("bad share", str(exc))
            return
        self.received[j] += 1
        self.last_arrival[j] = time.monotonic()
        if share.k > self.arrived_k.get(j, -1):
            self.arrived_k[j] = share.k
        if self.down.get(j) == "silent":
            self._restore(j, "its shares arrive again")
        # Judged by link j→i on rig time: delivered for the first step whose t_k ≥ t_send + delay.
        for when in self.links[j].transmit(share.t):
            heapq.heappush(self.in_flight, (when, self._seq, share))
            self._seq += 1
        if self.meas_queue:
            self._try_step()

    def _try_step(self) -> None:
        """Step queued measurements once their neighbours' previous shares are in (or the wait
        has expired, or a newer measurement is already queued)."""
        while self.meas_queue:
            arrived_at, msg = self.meas_queue[0]
            k = msg["k"]
            waiting = len(self.meas_queue) == 1 and any(
                self.arrived_k.get(j, -1) < k - 1 for j in self.neighbours
                if j not in self.down and (j in self.arrived_k or j in self.alive))
            if waiting and time.monotonic() < arrived_at + self.opts.wait_s:
                return
            if waiting:
                self.waits_expired += 1
            self.meas_queue.popleft()
            self.last_k = k
            self._step(msg)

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
        if not self.stopped:
            self.stop_reason = reason
            self.stopped = True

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

    def _silence_watchdog(self, now: float) -> None:
        if now - self.last_meas_at > self.opts.silence_s:
            return  # the rig is not ticking: silence says nothing about the neighbours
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
        k, t = meas.k, meas.t
        inbox: list[Share] = []
        later: list[tuple[float, int, Share]] = []
        heap = self.in_flight
        while heap and heap[0][0] <= t:
            entry = heapq.heappop(heap)
            if entry[2].k < k:
                inbox.append(entry[2])
            else:
                later.append(entry)
        for entry in later:  # a neighbour already at tick k: its share is for our next step
            heapq.heappush(heap, entry)
        share, est = self.estimator.step(meas, inbox)
        self._publish(self.share_pub, share_to_wire(share))
        # Latency: from the rig's publication of the measurement to ours of the share, every
        # tick (the estimate goes out with it, or on every `estimate_every`-th tick).
        wall = msg.get("wall")
        lat = None
        if wall is not None:
            lat = time.time() - wall
            self.latency.add(lat)
            self.late_ticks += lat > self.ts
        self.ticks += 1
        now = time.monotonic()
        health = now - self.last_health >= self.opts.health_period_s
        if not health and k % self.opts.estimate_every:
            return
        out = estimate_to_wire(est)
        if lat is not None:
            out["lat_ms"] = lat * 1e3
            out["late"] = lat > self.ts
        if health:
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
            "waits_expired": self.waits_expired,
            "latency_ms": self.latency.to_dict(), "cpu_s": time.process_time(),
            "rejected": self.rejects.total + sum(r.total for r in self.neighbour_rejects.values()),
            "neighbours": {str(j): {"up": j not in self.down, "received": self.received[j],
                                    "stale": stale[j],
                                    "rejected": self.neighbour_rejects[j].total}
                           for j in self.neighbours},
            "links": links,
        }


def run_agent(opts: AgentOptions) -> int:
    config = peer_config(connect=list(opts.connect) or None, config_file=opts.zenoh_config)
    with open_session(config) as session:
        node = AgentNode(opts, session)
        def on_signal(signum: int, _frame: object) -> None:
            node.stop(f"signal {signal.Signals(signum).name}")

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, on_signal)
        node.start()
        log.info("agent %d up: neighbours %s", opts.agent, list(node.neighbours))
        try:
            node.run()
            # A last health report, so the supervisor's summary has the final counts.
            node.estimate_pub.put({**_last_estimate(node), "health": node.health(), "final": True})
        finally:
            node.close()
    log.info("agent %d stopped: %s", opts.agent, node.stop_reason)
    return 0


def _last_estimate(node: AgentNode) -> dict[str, Any]:
    est = node.estimator
    return {"v": 1, "k": est.k or 0, "t": est.t or 0.0, "omega": None, "z": None, "z_c": None,
            "J": None, "m": None, "v_c": None, "f_mean": None, "eta": None, "d": None,
            "phase": "stopped"}


def main(opts: AgentOptions) -> int:
    profile_dir = os.environ.get("ROSPO_PROFILE")  # developers: cProfile each agent process
    if not profile_dir:
        return run_agent(opts)
    import cProfile

    profiler = cProfile.Profile(time.thread_time)  # CPU time of the consumer thread
    try:
        return profiler.runcall(run_agent, opts)
    finally:
        profiler.dump_stats(os.path.join(profile_dir, f"agent-{opts.agent}.prof"))
