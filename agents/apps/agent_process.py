"""The agent process (`agents agent <i>`): one estimator, its neighbours over Zenoh.

It subscribes only to its own measurement key and its neighbours' share keys (neighbour-only
communication is enforced here: Zenoh's gossip makes the transport a full mesh), steps once per
measurement, and publishes its share (one per batch of ticks: `AgentRuntime.outgoing`) and its
estimate (every `estimate_every`-th tick: 100 Hz by default, what a table, a plot or a recording
needs; every tick with 1). The shares of one wake-up go out in one sample; the estimates wait
for one sample every ESTIMATE_FLUSH_S (they are telemetry: the table samples them four times a
second, and each carries its own tick and latency). Each
neighbour's messages pass through the fault model of link j→i at arrival (docs/design.md: faults
apply at the receiver), judged on rig time so that scheduled partitions happen at the same tick
as offline.

Tick discipline, fault links, edges and counters are the runtime's
(`agents.runtime.agent_runtime`, the same object offline replay drives): this module only turns
Zenoh samples into its events, on the monotonic clock, and publishes what it returns.

One thread. Zenoh's callbacks queue every sample (`transport.inbox.ThreadInbox`) and the
process's main thread takes them out, steps, and publishes — no event loop: at 1 500 samples a
second an asyncio hand-off (self-pipe write, epoll wake-up, pipe read per sample) cost more CPU
than the estimator itself. Shares are not handed over at all: the agent drains them from Zenoh's
ring channels when it wakes, so a tick costs one wake-up (the measurement's), not three.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.control.trajectory import parse_trajectory
from agents.estimator import EstimatorConfig, preset
from agents.estimator.messages import Measurement
from agents.formats.wire import estimate_to_wire, measurement_from_wire, share_from_wire, share_to_wire
from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions
from agents.runtime.control_link import ControlLink, ControlOptions
from hardware.processes import supervisor_gone
from hardware.realtime import freeze_startup_heap
from topologies import Topology
from transport import keys
from transport.bridge import Publisher, Received, declare_alive
from transport.codec import MessageError, RejectCounter, decode_batch_or_count, decode_or_count
from transport.fault_spec import FaultSpecError, parse_fault_change
from transport.faults import FaultPlan
from transport.inbox import ThreadInbox
from transport.session import open_session, peer_config

log = logging.getLogger(__name__)


ESTIMATE_FLUSH_S = 0.05
"""Estimates (and the health they carry) go out in one sample at most this often (s, wall
clock): at --batch 8 a wake-up is 16 ms, and a sample per wake-up cost the agents and the
supervisor a tenth of the run's CPU (README, "Live") for nothing a 4 Hz table or a recording
needs sooner. Shares, which the estimator waits for, still leave on every wake-up."""

DESIRED_EVERY = 10
"""A closed-loop agent publishes what it tracks every this many ticks (50 Hz at 500 Hz)."""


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
    batch_ticks: int = 1
    control: ControlOptions | None = None  # closed loop: run the controller, publish commands


class AgentNode:
    """One agent's Zenoh inputs and outputs around its runtime; all on the consumer thread."""

    # The silence watchdog runs on every measurement sample (it only judges neighbours while
    # the rig ticks); this timer only covers an idle loop, so it costs no wake-ups per tick.
    WATCHDOG_S = 0.05

    def __init__(self, opts: AgentOptions, session: Any) -> None:
        self.opts = opts
        self.session = session
        self.i = opts.agent
        topo = opts.topology
        self.neighbours = topo.neighbours(self.i)
        cfg = opts.config or preset(opts.estimator).with_rate(opts.rate_hz)
        self.runtime = AgentRuntime(self.i, self.neighbours, topo.n, cfg, opts.plan,
                                    RuntimeOptions(silence_s=opts.silence_s, wait_s=opts.wait_s,
                                                   batch_ticks=opts.batch_ticks,
                                                   # a second, as the rig's own window
                                                   load_window_ticks=max(1, round(opts.rate_hz))))
        self.estimator = self.runtime.estimator
        ns = opts.namespace
        self.command_pub: Publisher | None = None
        self.desired_pub: Publisher | None = None
        if opts.control is not None:
            c = opts.control
            self.runtime.control = ControlLink(self.estimator, topo.agents,
                                               parse_trajectory(c.trajectory), c.controller,
                                               oracle=c.oracle)
            self.command_pub = Publisher(session, keys.command_key(ns, self.i), "command")
            self.desired_pub = Publisher(session, keys.desired_key(ns, self.i), "desired")
        # Our own messages, 1 000 a second: receivers validate them, the encoder need not.
        self.share_pub = Publisher(session, keys.share_key(ns, self.i), "share", validate=False)
        self.estimate_pub = Publisher(session, keys.estimate_key(ns, self.i), "estimate",
                                      validate=False)
        self.ack_pub = Publisher(session, keys.faults_ack_key(ns, self.i), "faults_ack")
        self.load_pub = Publisher(session, keys.load_key(ns, self.i), "load")
        self.acks: dict[str, dict[str, Any]] = {}  # fault change id -> our answer
        self.inbox = ThreadInbox()
        self.rejects = self.runtime.rejects
        self.neighbour_rejects = {j: RejectCounter(f"agent {self.i} from {j}")
                                  for j in self.neighbours}
        self.last_health = 0.0
        self._desired_slot = -1
        self._estimates: list[dict[str, Any]] = []  # computed, not yet published
        self._estimates_since = 0.0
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
        if self.opts.control is not None and self.opts.control.oracle:
            inbox.subscribe(s, keys.truth_key(ns), "truth")
        inbox.watch_alive(s, keys.alive_agents_wildcard(ns), "alive")
        self.token = declare_alive(s, keys.alive_agent_key(ns, self.i))

    def close(self) -> None:
        self.inbox.close()
        self.share_pub.close()
        self.estimate_pub.close()
        self.ack_pub.close()
        self.load_pub.close()
        for pub in (self.command_pub, self.desired_pub):
            if pub is not None:
                pub.close()
        with contextlib.suppress(Exception):
            self.token.undeclare()

    def run(self) -> None:
        """The consumer loop: samples as they come, timers in between."""
        runtime = self.runtime
        next_watch = time.monotonic() + self.WATCHDOG_S
        next_parent = time.monotonic() + 0.5
        while not self.stopped:
            now = time.monotonic()
            deadline = next_watch
            held = runtime.deadline()
            if held is not None:
                deadline = min(deadline, held)
            # A held measurement waits for shares: then they must wake us.
            for tag, item in self.inbox.take(max(deadline - now, 0.0),
                                             quiet_wakes=held is not None):
                if self.stopped:
                    break
                self._dispatch(tag, item)
            now = time.monotonic()
            self._step_ready(now)
            if self._estimates and now - self._estimates_since >= ESTIMATE_FLUSH_S:
                self.flush_estimates()
            if now >= next_watch:
                next_watch = now + self.WATCHDOG_S
                runtime.check_silence(now)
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
        elif tag == "truth":
            self._on_truth(item)

    # -- inputs --------------------------------------------------------------------------------
    def _on_meas(self, r: Received) -> None:
        now = time.monotonic()
        self.runtime.check_silence(now)
        for msg in decode_batch_or_count("meas", r.payload, self.rejects, r.key):
            self.runtime.measurement(measurement_from_wire(msg), now, msg.get("wall"))
        self._step_ready(now)

    def _on_share(self, j: int, r: Received) -> None:
        rejects = self.neighbour_rejects[j]
        now = time.monotonic()
        ledger = self.runtime.estimator.ledger
        for msg in decode_batch_or_count("share", r.payload, rejects, r.key):
            try:
                share = share_from_wire(j, msg, ledger)
            except (ValueError, TypeError, KeyError) as exc:
                rejects.add("bad share", str(exc))
                continue
            self.runtime.share(share, now)
        if self.runtime.held:
            self._step_ready(now)

    def _on_truth(self, r: Received) -> None:
        """The oracle's inputs: the newest truth of the batch."""
        control = self.runtime.control
        msgs = decode_batch_or_count("truth", r.payload, self.rejects, r.key)
        if control is not None and msgs:
            control.observe_truth(msgs[-1])

    def _on_faults(self, r: Received) -> None:
        msg = decode_or_count("faults", r.payload, self.rejects, r.key)
        if msg is None:
            return
        change_id = msg.get("id")
        if change_id is not None and change_id in self.acks:  # a repeat: answer again
            self._publish(self.ack_pub, self.acks[change_id])
            return
        topo = self.opts.topology
        est = self.estimator
        ack: dict[str, Any] = {"v": 1, "k": est.k or 0, "t": est.t or 0.0, "spec": msg["spec"]}
        if change_id is not None:
            ack["id"] = change_id
        try:
            change = parse_fault_change(msg["spec"], agents=topo.agents, edges=topo.edges)
        except FaultSpecError as exc:
            # Judged against this run's topology: say why, so `agents faults set` can tell.
            self.rejects.add("bad fault change", str(exc))
            ack.update(ok=False, reason=str(exc))
        else:
            ack.update(ok=True, t=self.runtime.faults_changed(change))
        if change_id is not None:
            self.acks[change_id] = ack
        self._publish(self.ack_pub, ack)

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
        if j is not None:
            self.runtime.neighbour_alive(j, alive)

    # -- the tick --------------------------------------------------------------------------------
    def _step_ready(self, now: float) -> None:
        """Step every measurement that is ready; their shares go out together (one sample for
        a batch, or for the backlog of a host that fell behind: batches grow by themselves)."""
        runtime = self.runtime
        held = runtime.next_step(now)
        shares: list[dict[str, Any]] = []
        estimates: list[dict[str, Any]] = []
        while held is not None:
            wire = self._step(held.meas, held.extra, estimates)
            if wire is not None:
                shares.append(wire)
            held = runtime.next_step(time.monotonic())
        if shares:
            self._publish_batch(self.share_pub, shares)
            self._publish_command()
        if estimates:
            if not self._estimates:
                self._estimates_since = now
            self._estimates += estimates  # out from the loop (`run`), every ESTIMATE_FLUSH_S
            load = runtime.load_report()
            if load is not None:
                self._report_load(*load)

    def flush_estimates(self) -> None:
        """Publish the estimates computed since the last sample, in one sample."""
        if self._estimates:
            self._publish_batch(self.estimate_pub, self._estimates)
            self._estimates = []

    def _report_load(self, late: float, ticks: int, batch: int) -> None:
        """Tell the rig that a fifth of a second of our ticks were late: it then sends larger
        batches, which cost less per tick (docs/design.md, "Overload")."""
        est = self.estimator
        log.warning("agent %d: %.0f %% of the last second's ticks late at batches of %d ticks",
                    self.i, 100 * late, batch)
        self._publish(self.load_pub, {"v": 1, "k": est.k or 0, "t": est.t or 0.0,
                                      "late": late, "n": ticks, "b": batch})

    def _publish_command(self) -> None:
        """Closed loop: the command of the newest tick stepped (once per wake: the rig applies
        the newest it has), and now and then what it tracks."""
        command, pub = self.runtime.command, self.command_pub
        if command is None or pub is None:
            return
        k = self.estimator.k or 0
        self._publish(pub, {"v": 1, "k": k, "t": command.t, "f": [command.f[0], command.f[1]],
                            "w": command.weight, "mode": command.mode})
        if self.desired_pub is not None and k // DESIRED_EVERY != self._desired_slot:
            self._desired_slot = k // DESIRED_EVERY
            d = command.desired
            self._publish(self.desired_pub, {"v": 1, "k": k, "t": command.t,
                                             "v_d": [d.v[0], d.v[1]], "omega_d": d.omega,
                                             "a_d": [d.a[0], d.a[1]], "omega_dot_d": d.omega_dot,
                                             "mode": command.mode, "w": command.weight})

    def _step(self, meas: Measurement, wall: float | None,
              estimates: list[dict[str, Any]]) -> dict[str, Any] | None:
        """One tick: step; returns the share to send (on a batch's last tick: it carries the
        batch), and adds the estimate to `estimates` when it is due (they go out with the
        wake's shares, one sample for all)."""
        runtime = self.runtime
        share, est = runtime.step(meas)
        out_share = runtime.outgoing(share)
        wire = share_to_wire(out_share) if out_share is not None else None
        # Latency: from the rig's publication of the measurement to ours of the share, every
        # tick (the estimate goes out with it, or on every `estimate_every`-th tick).
        lat = None
        late = False
        if wall is not None:
            lat = time.time() - wall
            late = runtime.latency_observed(lat)
        now = time.monotonic()
        health = now - self.last_health >= self.opts.health_period_s
        if not health and meas.k % self.opts.estimate_every:
            return wire
        out = estimate_to_wire(est)
        if lat is not None:
            out["lat_ms"] = lat * 1e3
            out["late"] = late
        if health:
            self.last_health = now
            out["health"] = self.health()
        estimates.append(out)
        return wire

    def _publish_batch(self, pub: Publisher, msgs: list[dict[str, Any]]) -> None:
        try:
            pub.put_batch(msgs)
        except MessageError as exc:
            self.rejects.add(f"unpublishable {pub.kind}", exc.reason)

    def _publish(self, pub: Publisher, msg: dict[str, Any]) -> None:
        """Publish; a message that does not fit its schema (a bug) is counted, not fatal."""
        try:
            pub.put(msg)
        except MessageError as exc:
            self.rejects.add(f"unpublishable {pub.kind}", exc.reason)

    def health(self) -> dict[str, Any]:
        """Counters for the supervisor's table and the run summary."""
        out = self.runtime.health({j: r.total for j, r in self.neighbour_rejects.items()})
        out["cpu_s"] = time.process_time()
        return out


def run_agent(opts: AgentOptions) -> int:
    config = peer_config(connect=list(opts.connect) or None, config_file=opts.zenoh_config)
    with open_session(config) as session:
        node = AgentNode(opts, session)
        def on_signal(signum: int, _frame: object) -> None:
            node.stop(f"signal {signal.Signals(signum).name}")

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, on_signal)
        freeze_startup_heap()  # before the liveliness token lets the rig start ticking
        node.start()
        log.info("agent %d up: neighbours %s", opts.agent, list(node.neighbours))
        try:
            node.run()
            node.flush_estimates()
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
