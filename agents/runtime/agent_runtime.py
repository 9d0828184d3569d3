"""One agent's runtime: its tick discipline around the estimator, sans-I/O (docs/design.md, "Processes
and time").

Everything an agent does between the network and its estimator, driven by events on a clock the
driver hands in: measurements and neighbours' shares as they physically arrive, liveliness
changes, fault changes, the silence watchdog. No sockets, no clocks, no decoding: the live agent
process (`agents.apps.agent_process`) feeds it from Zenoh on the monotonic clock, offline replay
(`agents.runtime.replay`) from a file on rig time. Same events in, same estimates out — the unit
test `tests/test_runtime.py` checks it byte for byte under several fault settings.

Tick discipline. Measurement k is stepped with the neighbours' shares of ticks before its batch
(batches of `batch_ticks` ticks, or of the size the measurement names when the rig grew it under
load: docs/design.md, "Overload"; 1: ticks < k) that the fault model of their link
(`transport.delivery`) delivers by t_k (rig time: t_send + the drawn delay). Before stepping, the
runtime holds the measurement until every active neighbour's share of the previous batch's last
tick has physically arrived, at most `wait_s` on the driver's clock, so that the host's own
scheduling does not masquerade as network delay. When the wait runs out (an overloaded host, a
neighbour gone quiet) the step goes ahead with what is there, and is counted; the estimator is
delay-tolerant, so such a step costs accuracy only through what it did not see yet.

Edges. A neighbour whose liveliness token disappears, or whose shares stop arriving for
`silence_s` while measurements keep coming, loses its edge at once; it returns with its token or
its next share.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from agents.control.controller import Command
from agents.estimator import AgentEstimator, EstimatorConfig
from agents.estimator.messages import Estimate, Measurement, Share
from agents.runtime.control_link import ControlLink
from agents.runtime.latency import LatencyHistogram
from transport.checks import MAX_PAST
from transport.codec import MAX_BATCH, RejectCounter
from transport.delivery import DeliveryQueue
from transport.faults import FaultChange, FaultPlan
from transport.link_model import LinkStats

log = logging.getLogger(__name__)

LIVE_BATCH_TICKS = 8
"""The live system's fewest ticks per message by default (`live_batch_ticks`): one sample per agent
every 16 ms at 500 Hz. Beside a busy loop on a 2-core machine, line4 with recording kept every
target at 8 (latency p99 9 – 12 ms, nothing overloaded) and not at 4 (p99 past 50 ms, the rig
11 % late) in one sitting, for a quarter less CPU; on a slower day 8 missed the latency too
(README, "Live")."""


def live_batch_ticks(n_agents: int) -> int:
    """`agents up`'s default ticks per message for a team of `n_agents`: `LIVE_BATCH_TICKS`, or
    2 per agent for more than 4 (at most 64), so that a machine running the whole team handles
    about as many messages a second as with line4. Most of an agent's CPU goes per message, not
    per tick: ring:16 at 8 wanted 2.4 cores of 2 and its estimates diverged (ω 0.8 rad/s off);
    at 32 it stayed within the noisy-sensor targets, or on a slower day missed only ω's. The
    team's size, not the agents a machine runs, so that every host of a split run picks the
    same."""
    return min(MAX_BATCH, max(LIVE_BATCH_TICKS, 2 * n_agents))


@dataclass
class RuntimeOptions:
    """The tick discipline's knobs (seconds on the driver's clock)."""

    silence_s: float = 0.08
    """A neighbour silent this long, while measurements keep coming, loses its edge."""
    wait_s: float = 0.001
    """How long a measurement waits for the neighbours' previous shares."""
    batch_ticks: int = 1
    """Ticks per batch: the rig sends measurements, and agents their shares, B ticks at a time
    (batches aligned on k mod B = 0). A share then becomes visible from the next batch on. A
    measurement that names its batch (`Measurement.batch`: the rig grew it under load) is
    stepped in that one."""
    load_window_ticks: int = 500
    """Late ticks are judged over windows of this many stepped ticks (1 s at 500 Hz; a live
    agent uses a second at its rate) for `load_report`."""
    load_report_frac: float = 0.2
    """A window with at least this fraction of its ticks late is reported (`load_report`)."""


@dataclass
class Held:
    meas: Measurement
    arrived_at: float
    extra: Any = field(default=None)


class AgentRuntime:
    """Agent ``agent``'s estimator, its incoming links and its tick discipline."""

    def __init__(self, agent: int, neighbours: Sequence[int], n: int, config: EstimatorConfig,
                 plan: FaultPlan | None = None, options: RuntimeOptions | None = None) -> None:
        self.i = agent
        self.neighbours = tuple(neighbours)
        self.options = options or RuntimeOptions()
        config = config.for_batch(self.options.batch_ticks)
        self.estimator = AgentEstimator(agent, self.neighbours, n, config)
        self.ts = config.ts
        self.deliveries = DeliveryQueue(agent, self.neighbours, plan or FaultPlan())
        self.held: deque[Held] = deque()
        self.last_k: int | None = None
        self.arrived_k: dict[int, int] = {}  # newest tick physically received per neighbour
        self.received: Counter[int] = Counter()
        self.last_arrival: dict[int, float] = {}
        self.last_meas_at: float | None = None
        self.down: dict[int, str] = {}  # neighbour -> why its edge is dropped
        self.alive: set[int] = set()
        self.rejects = RejectCounter(f"agent {agent}")
        self.latency = LatencyHistogram()
        self.age = LatencyHistogram()  # the measurement's age at its step: `latency_observed`
        self.ticks = 0
        self.late_ticks = 0
        self.missed_ticks = 0
        self.waits_expired = 0
        self.control: ControlLink | None = None  # closed loop: set by the driver
        self.command: Command | None = None  # the controller's, for the tick just stepped
        self._pending: deque[Share] = deque()  # this batch's shares before its last tick
        self._step_batch = self.options.batch_ticks  # the batch of the tick last stepped
        self._step_k = 0  # and that tick
        self._window_ticks = 0
        self._window_late = 0
        self._load: tuple[float, int] | None = None  # a window's late fraction and ticks

    # -- events ---------------------------------------------------------------------------------
    def measurement(self, meas: Measurement, now: float, extra: Any = None) -> None:
        """Measurement ``meas`` arrived at ``now``; ``extra`` comes back with it from
        :meth:`next_step` (the live driver keeps the rig's publication time there)."""
        last = self.held[-1].meas.k if self.held else self.last_k
        if last is not None and meas.k <= last:
            self.rejects.add("old measurement", f"k={meas.k} after {last}")
            return
        if last is not None and meas.k > last + 1:
            self.missed_ticks += meas.k - last - 1
        self.last_meas_at = now
        self.held.append(Held(meas, now, extra))

    def share(self, share: Share, now: float) -> int:
        """A neighbour's share physically arrived at ``now``; returns how many copies its fault
        link will deliver."""
        j = share.sender
        if j not in self.neighbours:
            self.rejects.add("share from a non-neighbour", f"agent {j}")
            return 0
        self.received[j] += 1
        self.last_arrival[j] = now
        if share.k > self.arrived_k.get(j, -1):
            self.arrived_k[j] = share.k
        if self.down.get(j) == "silent":
            self._restore(j, "its shares arrive again")
        return self.deliveries.arrive(j, share.t, share.k, share)

    def neighbour_alive(self, j: int, alive: bool) -> None:
        """Neighbour ``j``'s liveliness token appeared or disappeared."""
        if j not in self.neighbours:
            return
        if alive:
            self.alive.add(j)
            if self.down.get(j) == "gone":
                self._restore(j, "its liveliness token is back")
        else:
            self.alive.discard(j)
            self._drop(j, "gone", "its liveliness token disappeared")

    def faults_changed(self, change: FaultChange) -> float:
        """Apply a fault change from the current rig time on; returns that time (s)."""
        at = self.estimator.t or 0.0
        self.deliveries.update(change, at)
        log.info("agent %d: faults changed at t=%.3f: %s", self.i, at, change.describe())
        return at

    def check_silence(self, now: float) -> None:
        """Drop the edges of neighbours silent for `silence_s` while the rig ticks."""
        silence = self.options.silence_s
        if self.last_meas_at is None or now - self.last_meas_at > silence:
            return  # the rig is not ticking: silence says nothing about the neighbours
        for j in self.neighbours:
            seen = self.last_arrival.get(j)
            if j not in self.down and seen is not None and now - seen > silence:
                self._drop(j, "silent", f"no share for {1e3 * (now - seen):.0f} ms")

    # -- the tick -------------------------------------------------------------------------------
    def batch_of(self, meas: Measurement) -> int:
        """Ticks in `meas`'s batch: what the rig says, else `batch_ticks`."""
        return meas.batch or self.options.batch_ticks

    def batch_first(self, meas: Measurement) -> int:
        """The first tick of `meas`'s batch."""
        return meas.k - meas.k % self.batch_of(meas)

    def waiting(self) -> bool:
        """Whether the next held measurement still waits for a neighbour's previous share."""
        if not self.held:
            return False
        need = self.batch_first(self.held[0].meas) - 1
        arrived, down, alive = self.arrived_k, self.down, self.alive
        for j in self.neighbours:  # a loop, not any(): this runs every tick of every agent
            got = arrived.get(j)
            if got is None:
                if j in alive and j not in down:
                    return True
            elif got < need and j not in down:
                return True
        return False

    def behind(self) -> bool:
        """Whether a measurement of a later batch than the next one is already held (then the
        next one does not wait: the host is behind)."""
        held = self.held
        if not held:
            return False
        first = held[0].meas
        return held[-1].meas.k >= self.batch_first(first) + self.batch_of(first)

    def deadline(self) -> float | None:
        """When the next held measurement stops waiting (driver's clock), if one is held."""
        return self.held[0].arrived_at + self.options.wait_s if self.held else None

    def next_step(self, now: float) -> Held | None:
        """The measurement to step now, if any: its neighbours' shares are in, its wait is over,
        or a newer measurement is already held."""
        if not self.held:
            return None
        if not self.behind() and self.waiting():
            if now < self.held[0].arrived_at + self.options.wait_s:
                return None
            self.waits_expired += 1
        held = self.held.popleft()
        self.last_k = held.meas.k
        return held

    def step(self, meas: Measurement) -> tuple[Share, Estimate]:
        """Step the estimator with ``meas`` and what the links have delivered by its time."""
        inbox = [msg for _, msg in self.deliveries.due(meas.t, self.batch_first(meas))]
        self.ticks += 1
        self._step_batch, self._step_k = self.batch_of(meas), meas.k
        share, est = self.estimator.step(meas, inbox)  # type: ignore[arg-type]
        if self.control is not None:
            self.command = self.control.after_step(share, est)
        return share, est

    def outgoing(self, share: Share) -> Share | None:
        """What to send after stepping tick ``share.k``: with batches of B ticks, one share per
        batch, that of its last tick, carrying the earlier ticks' velocities (`Share.past`, for
        stage 1) and the batch's newest ledger relay; None on the other ticks. Everything else in
        a share is state of which the receiver only keeps the newest (docs/design.md, "share").
        With the "consensus" team every share goes out.
        A batch whose last tick never came (a tick the rig dropped) rides with the next one."""
        b = self._step_batch
        # The thesis's consensus (no ledger) iterates on fluxes a share carries on its own tick
        # only: it gets every tick's share.
        if b == 1 or self.estimator.ledger is None:
            return share
        pending = self._pending
        if share.k % b != b - 1:
            if len(pending) == MAX_PAST:
                pending.popleft()
            pending.append(share)
            return None
        if pending:
            share.past = tuple([(s.k, s.vel[0], s.vel[1]) for s in pending])
            if not share.ledger:
                for earlier in reversed(pending):  # a later relay holds all an earlier one does
                    if earlier.ledger:
                        share.ledger = earlier.ledger
                        break
            pending.clear()
        return share

    def latency_observed(self, seconds: float) -> bool:
        """The driver measured rig publication → our step for the last tick; whether it was
        late: more than a batch period (a batch's ticks are stepped one after the other once it
        arrived).

        Also kept: the measurement's age at its step (s), `seconds` plus the ticks it waited in
        the rig for the rest of its batch, (B − 1 − k mod B)·Ts: a batch goes out at its last
        tick's deadline. The rig's own lateness past that deadline is in neither figure (the
        rig counts it in its late ticks)."""
        self.latency.add(seconds)
        b, k = self._step_batch, self._step_k
        self.age.add(seconds + (b - 1 - k % b) * self.ts)
        late = seconds > self.ts * b
        self.late_ticks += late
        self._window_late += late
        self._window_ticks += 1
        if self._window_ticks >= self.options.load_window_ticks:
            frac = self._window_late / self._window_ticks
            if frac >= self.options.load_report_frac:
                self._load = (frac, self._window_ticks)
            self._window_ticks = self._window_late = 0
        return late

    def load_report(self) -> tuple[float, int, int] | None:
        """(late fraction, ticks, batch) of the last window, ending at the tick last stepped,
        if it was overloaded, once: the driver tells the rig, which then sends larger batches
        (docs/design.md, "Overload")."""
        load, self._load = self._load, None
        return None if load is None else (load[0], load[1], self._step_batch)

    # -- edges ----------------------------------------------------------------------------------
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

    # -- counters -------------------------------------------------------------------------------
    def link_stats(self) -> dict[str, LinkStats]:
        """Incoming links, with the shares the estimator found stale (the receiver judges)."""
        counters = self.estimator.counters
        return {key: replace(stats, stale=counters[int(key.split("->")[0])]["stale"])
                for key, stats in self.deliveries.stats().items()}

    def health(self, neighbour_rejects: dict[int, int] | None = None) -> dict[str, Any]:
        """Counters for the supervisor's table and the run summary (docs/design.md, "health")."""
        rejected = neighbour_rejects or {}
        stale = {j: self.estimator.counters[j]["stale"] for j in self.neighbours}
        return {
            "ticks": self.ticks, "late_ticks": self.late_ticks, "missed_ticks": self.missed_ticks,
            "waits_expired": self.waits_expired,
            "latency_ms": self.latency.to_dict(), "age_ms": self.age.to_dict(),
            "rejected": self.rejects.total + sum(rejected.values()),
            "neighbours": {str(j): {"up": j not in self.down, "received": self.received[j],
                                    "stale": stale[j], "rejected": rejected.get(j, 0)}
                           for j in self.neighbours},
            "links": {key: stats.to_dict() for key, stats in self.link_stats().items()},
        }
