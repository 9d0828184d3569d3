"""The closed loop offline: the simulated rig, every agent's runtime and controller, on rig time.

What `agents up --control` runs live, as one deterministic loop (no processes, no clocks): at each
tick the rig applies the commands it has, every agent steps its estimator and controller with
what its links delivered (the fault model of `transport.delivery`, as in replay), and at the end
of a batch each agent's newest command goes to the rig, applied `command_delay_ticks` later (1:
the next tick, as live, where the rig computes a batch once the agents' commands of the previous
one are in). Used by the closed-loop benchmark and tests, against the rig's exact truth.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agents.control.controller import CONTROL
from agents.control.trajectory import parse_trajectory
from agents.estimator import EstimatorConfig
from agents.estimator.messages import Estimate, Measurement, Share
from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions, live_batch_ticks
from agents.runtime.control_link import ControlLink, ControlOptions
from agents.runtime.tracking import TrackingScore
from hardware.backend import ForceCommand
from hardware.sim.load import LoadParams
from hardware.sim.rig import SimRig
from topologies import Topology
from transport.faults import FaultPlan

log = logging.getLogger(__name__)


@dataclass
class ClosedLoopResult:
    """tracking: the summary's block (agents.runtime.tracking); final: each agent's last
    estimate; switched_at: when each agent's controller took over (rig time, s; None: never);
    trace: (t, v_C, ω, v_C^d, ω^d, all agents in control) every `trace_every` ticks."""

    tracking: dict[str, Any]
    final: dict[int, Estimate]
    switched_at: dict[int, float | None]
    stale_ticks: dict[int, int]
    trace: list[tuple[float, tuple[float, float], float, tuple[float, float], float, bool]] = \
        field(default_factory=list, repr=False)


def run_closed_loop(topo: Topology, config: EstimatorConfig, control: ControlOptions, *,
                    duration_s: float, profile: str = "ideal", rate_hz: float = 500.0,
                    batch_ticks: int | None = None, plan: FaultPlan | None = None, seed: int = 1,
                    params: LoadParams | None = None, command_delay_ticks: int = 1,
                    window_s: float = 20.0, trace_every: int = 50,
                    on_tick: Callable[[int, int], None] | None = None) -> ClosedLoopResult:
    """Run `duration_s` of rig time in closed loop on the simulated rig (`profile` "ideal" or
    "rospo"); `plan` the agents' network faults. `on_tick(done, total)` for progress."""
    if command_delay_ticks < 1:
        raise ValueError("commands take at least one tick to reach the rig")
    rig = SimRig(topo.agents, profile, rate_hz=rate_hz, seed=seed, params=params)
    if batch_ticks is None:
        batch_ticks = live_batch_ticks(topo.n)  # as `agents up --control` would
    options = RuntimeOptions(batch_ticks=batch_ticks)
    trajectory = parse_trajectory(control.trajectory)
    runtimes: dict[int, AgentRuntime] = {}
    links: dict[int, ControlLink] = {}
    for i in topo.agents:
        rt = AgentRuntime(i, topo.neighbours(i), topo.n, config, plan or FaultPlan(), options)
        rt.control = links[i] = ControlLink(rt.estimator, topo.agents, trajectory,
                                            control.controller, oracle=control.oracle)
        runtimes[i] = rt
    fan_out = {i: [runtimes[j] for j in topo.neighbours(i)] for i in topo.agents}
    score = TrackingScore(window_s=window_s)
    pending: deque[tuple[int, dict[int, ForceCommand]]] = deque()
    applied: dict[int, Any] = {}
    final: dict[int, Estimate] = {}
    trace: list[tuple[float, tuple[float, float], float, tuple[float, float], float, bool]] = []
    n_ticks = round(duration_s * rate_hz)
    for k in range(n_ticks):
        t = k / rate_hz
        while pending and pending[0][0] <= k:
            applied.update(pending.popleft()[1])
        tick = rig.advance(k, t, applied)
        truth: dict[str, Any] = {**(tick.truth or {}), "t": t, "k": k}
        shares: list[Share] = []
        sent: dict[int, ForceCommand] = {}
        in_control = True
        for i, rt in runtimes.items():
            if control.oracle:
                links[i].observe_truth(truth)
            m = tick.meas[i]
            rt.measurement(Measurement(k, t, m.f, m.vel, m.tau), t)
            held = rt.next_step(t)
            assert held is not None  # on rig time every share is in: never waits
            share, est = rt.step(held.meas)
            out = rt.outgoing(share)
            if out is not None:
                shares.append(out)
            final[i] = est
            command = rt.command
            assert command is not None
            in_control = in_control and command.mode == CONTROL
            if k % batch_ticks == batch_ticks - 1:
                sent[i] = ForceCommand(command.f, command.weight)
        for share in shares:
            for receiver in fan_out[share.sender]:
                receiver.share(share, t)
        if sent:
            pending.append((k + command_delay_ticks, sent))
        d = trajectory.desired(t)
        v_c = truth["v_c"]
        score.add(t, (v_c[0], v_c[1]), truth["omega"], d.v, d.omega, in_control)
        if k % trace_every == 0:
            trace.append((t, (v_c[0], v_c[1]), truth["omega"], d.v, d.omega, in_control))
        if on_tick is not None:
            on_tick(k + 1, n_ticks)
    score.saturated = dict(rig.limit_counts)
    return ClosedLoopResult(
        tracking=score.to_dict(), final=final,
        switched_at={i: link.controller.switched_at for i, link in links.items()},
        stale_ticks={i: link.controller.stale_ticks for i, link in links.items()}, trace=trace)
