"""Offline replay: one estimator per agent on a virtual clock, neighbours' messages through the
in-process network (`transport.network`), the same fault models as a live run.

Each tick k: every agent collects what the network has delivered by t_k, steps its estimator
with its own measurement, then its share is sent at t_k — so on an ideal network a message is seen
exactly one tick after it was produced, as DESIGN.md specifies.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from agents.estimator import AgentEstimator, EstimatorConfig
from agents.estimator.messages import Estimate, Share
from agents.runtime.scoring import ErrorWindow, estimate_errors
from agents.runtime.tick import Tick
from hardware.sim.load import Truth
from topologies import Topology
from transport.faults import FaultPlan, LinkStats
from transport.network import InProcessNetwork

log = logging.getLogger(__name__)


class ReplayError(ValueError):
    """Input that replay cannot use (one line)."""


@dataclass
class ReplayResult:
    ticks: int
    final: dict[int, Estimate]
    windows: dict[int, ErrorWindow] | None
    links: dict[str, LinkStats]
    estimators: dict[int, AgentEstimator] = field(repr=False, default_factory=dict)

    @property
    def duration_s(self) -> float:
        ts = [e.t for e in self.final.values()]
        return max(ts) if ts else 0.0


def replay(ticks: Iterable[Tick], topo: Topology, config: EstimatorConfig, *,
           plan: FaultPlan | None = None, truths: Sequence[Truth] | None = None,
           window_s: float = 5.0,
           on_estimate: Callable[[Estimate], None] | None = None,
           on_tick: Callable[[int], None] | None = None) -> ReplayResult:
    """Run the estimators over `ticks`; score against `truths` (one per tick) if given."""
    estimators = {i: AgentEstimator(i, topo.neighbours(i), topo.n, config) for i in topo.agents}
    net = InProcessNetwork(topo.edges, plan or FaultPlan(), agents=topo.agents)
    windows = None
    if truths is not None:
        if not truths:
            raise ReplayError("the truth file has no rows")
        start = truths[-1].t - window_s
        windows = {i: ErrorWindow(start) for i in topo.agents}
    index = {a: pos for pos, a in enumerate(topo.agents)}
    final: dict[int, Estimate] = {}
    count = 0
    agents = [(i, estimators[i]) for i in topo.agents]
    for tick in ticks:
        t = tick.t
        inboxes = [[msg for _, msg in net.deliver(i, t)] for i, _ in agents]
        shares: list[Share] = []
        truth = None
        if truths is not None:
            if tick.k >= len(truths):
                raise ReplayError(f"the truth file ends before tick {tick.k} (t={t})")
            truth = truths[tick.k]
            if not math.isclose(truth.t, t, rel_tol=0.0, abs_tol=1e-6):
                raise ReplayError(f"truth time {truth.t} does not match measurement time {t} "
                                  f"at tick {tick.k}")
        by_agent = tick.by_agent
        for (i, estimator), inbox in zip(agents, inboxes):
            share, est = estimator.step(by_agent[i], inbox)  # type: ignore[arg-type]
            shares.append(share)
            final[i] = est
            if windows is not None and truth is not None:
                windows[i].add(t, estimate_errors(est, truth, index[i]))
            if on_estimate is not None:
                on_estimate(est)
        for share in shares:
            net.send(share.sender, t, share)
        count += 1
        if on_tick is not None:
            on_tick(count)
    if count == 0:
        raise ReplayError("no ticks to replay")
    for i, est in estimators.items():  # staleness is judged by the receiver, as live
        for j, counter in est.counters.items():
            if counter["stale"]:
                net.mark_stale(j, i, counter["stale"])
    return ReplayResult(count, final, windows, net.stats(), estimators)
