"""Offline replay: one agent runtime (`agents.runtime.agent_runtime`, the live agents' own) per
agent, driven on rig time from recorded or simulated measurements.

Each tick k: every agent's measurement arrives at t_k and is stepped with what its incoming fault
links have delivered by t_k; then every share arrives at its neighbours, at t_k — so on an ideal
network a message is seen exactly one tick after it was produced, as docs/design.md specifies, and a
live run whose shares all came in time sees exactly the same.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from agents.estimator import AgentEstimator, EstimatorConfig
from agents.estimator.messages import Estimate, Share
from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions
from agents.runtime.scoring import ErrorWindow, estimate_errors
from agents.runtime.tick import Tick
from hardware.sim.load import Truth
from topologies import Topology
from transport.faults import FaultPlan
from transport.link_model import LinkStats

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
           window_s: float = 5.0, batch_ticks: int = 1,
           on_estimate: Callable[[Estimate], None] | None = None,
           on_tick: Callable[[int], None] | None = None) -> ReplayResult:
    """Run the estimators over `ticks`; score against `truths` (one per tick) if given.
    `batch_ticks`: as the live run did (a share is seen from the next batch of ticks on)."""
    plan = plan or FaultPlan()
    options = RuntimeOptions(batch_ticks=batch_ticks)
    runtimes = {i: AgentRuntime(i, topo.neighbours(i), topo.n, config, plan, options)
                for i in topo.agents}
    windows = None
    if truths is not None:
        if not truths:
            raise ReplayError("the truth file has no rows")
        start = truths[-1].t - window_s
        windows = {i: ErrorWindow(start) for i in topo.agents}
    index = {a: pos for pos, a in enumerate(topo.agents)}
    final: dict[int, Estimate] = {}
    count = 0
    agents = [(i, runtimes[i]) for i in topo.agents]
    fan_out = {i: [runtimes[j] for j in topo.neighbours(i)] for i in topo.agents}
    for tick in ticks:
        t = tick.t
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
        for i, runtime in agents:
            runtime.measurement(by_agent[i], t)
            held = runtime.next_step(t)  # on rig time every previous share is in: never waits
            if held is None:
                raise ReplayError(f"tick {tick.k} of agent {i} does not follow the previous one")
            share, est = runtime.step(held.meas)
            sent = runtime.outgoing(share)
            if sent is not None:
                shares.append(sent)
            final[i] = est
            if windows is not None and truth is not None:
                windows[i].add(t, estimate_errors(est, truth, index[i]))
            if on_estimate is not None:
                on_estimate(est)
        for share in shares:
            for receiver in fan_out[share.sender]:
                receiver.share(share, t)
        count += 1
        if on_tick is not None:
            on_tick(count)
    if count == 0:
        raise ReplayError("no ticks to replay")
    links = {key: stats for runtime in runtimes.values()
             for key, stats in runtime.link_stats().items()}
    ordered = dict(sorted(links.items(), key=lambda kv: tuple(map(int, kv[0].split("->")))))
    estimators = {i: runtime.estimator for i, runtime in runtimes.items()}
    return ReplayResult(count, final, windows, ordered, estimators)
