"""What the supervisor knows about a live run: latest estimates, truth, rig status, health.

Fed from Zenoh (through the bridge, on the supervisor's loop); read by the live table and by the
run summary. Errors against truth pair an estimate with the truth of the same tick.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

from agents.estimator.messages import Estimate
from agents.formats.wire import estimate_from_wire
from agents.runtime.scoring import estimate_errors
from agents.runtime.tracking import TrackingScore
from hardware.sim.load import Truth

TRUTH_HISTORY = 2000  # ticks of truth kept for pairing (4 s at 500 Hz)
DESIRED_FRESH_S = 0.2  # a desired message older than this: that agent is not controlling
FINAL_WINDOW_S = 5.0  # the summary's `error_max_last_5s`: the issues' "over its last 5 s"


def truth_from_wire(msg: dict[str, Any]) -> Truth:
    def vec(v: Any) -> tuple[float, float]:
        return (float(v[0]), float(v[1]))

    contacts = tuple(vec(c) for c in msg["contacts"])
    n = len(contacts)
    g = (sum(c[0] for c in contacts) / n, sum(c[1] for c in contacts) / n) if n else (0.0, 0.0)
    p_c = vec(msg["p_c"])
    z = tuple(vec(x) for x in msg["z"]) if msg.get("z") else \
        tuple((c[0] - g[0], c[1] - g[1]) for c in contacts)
    z_c = vec(msg["z_c"]) if msg.get("z_c") else (g[0] - p_c[0], g[1] - p_c[1])
    return Truth(t=msg["t"], p_c=p_c, theta=msg["theta"], v_c=vec(msg["v_c"]),
                 omega=msg["omega"], contacts=contacts, contact_velocities=(), z=z, z_c=z_c,
                 m=msg["m"], J=msg["J"])


@dataclass
class AgentView:
    estimate: Estimate | None = None
    errors: dict[str, float | None] | None = None
    health: dict[str, Any] = field(default_factory=dict)
    count: int = 0
    rate_hz: float = 0.0
    lat_ms: float | None = None
    recent: deque[tuple[float, dict[str, float | None]]] = field(default_factory=deque)
    _rate_mark: tuple[float, int] = (0.0, 0)

    def add_errors(self, t: float, errors: dict[str, float | None]) -> None:
        """Keep the errors of the last FINAL_WINDOW_S seconds of rig time."""
        self.errors = errors
        self.recent.append((t, errors))
        while self.recent and self.recent[0][0] < t - FINAL_WINDOW_S:
            self.recent.popleft()

    def peak_errors(self) -> dict[str, float | None] | None:
        """Worst error per quantity over the last FINAL_WINDOW_S s; None where the quantity
        was not estimated (or not finite) at some tick of the window — unbounded."""
        if not self.recent:
            return None
        out: dict[str, float | None] = {}
        for q in self.recent[-1][1]:
            values = [e[q] for _, e in self.recent]
            finite = [v for v in values if v is not None and math.isfinite(v)]
            out[q] = max(finite) if finite and len(finite) == len(values) else None
        return out


class RunState:
    def __init__(self, agents: tuple[int, ...]) -> None:
        self.agents = agents
        self.index = {a: i for i, a in enumerate(agents)}
        self.views = {a: AgentView() for a in agents}
        # Raw truth messages, each turned into a Truth when first paired: estimates come at
        # 100 Hz, truth at the tick rate, and converting every one was most of the
        # supervisor's truth cost.
        self._truths: OrderedDict[int, Truth | dict[str, Any]] = OrderedDict()
        self.status: dict[str, Any] = {}
        self.alive: set[str] = set()
        self.stops: list[dict[str, Any]] = []
        self.stop_requested: str | None = None
        self.rig_t = 0.0
        self.rig_k: int | None = None
        # Closed loop: each agent's newest `desired` message, and how the load tracked it.
        self.desired: dict[int, dict[str, Any]] = {}
        self.tracking = TrackingScore()

    def on_truth(self, msg: dict[str, Any]) -> None:
        k = msg["k"]
        self._truths[k] = msg
        self.rig_k, self.rig_t = k, msg["t"]
        while len(self._truths) > TRUTH_HISTORY:
            self._truths.popitem(last=False)
        if self.desired:
            tr = self.truth_at(k)
            if tr is not None:
                self._track(tr)

    def truth_at(self, k: int) -> Truth | None:
        """Tick k's truth, if still held."""
        held = self._truths.get(k)
        if held is None or isinstance(held, Truth):
            return held
        tr = self._truths[k] = truth_from_wire(held)
        return tr

    def on_desired(self, agent: int, msg: dict[str, Any]) -> None:
        """An agent's `desired` message (closed loop): what it tracks and its phase."""
        if agent in self.views:
            self.desired[agent] = msg

    def _track(self, tr: Truth) -> None:
        """Score the true v_C and ω against the desired motion, carried from the newest desired
        message to the truth's instant along its own derivatives, while every agent controls."""
        newest = max(self.desired.values(), key=lambda m: m["t"])
        controlled = len(self.desired) == len(self.agents) and all(
            m["mode"] == "control" and tr.t - m["t"] <= DESIRED_FRESH_S
            for m in self.desired.values())
        dt = tr.t - newest["t"]
        a = newest.get("a_d") or (0.0, 0.0)
        v_d = (newest["v_d"][0] + a[0] * dt, newest["v_d"][1] + a[1] * dt)
        omega_d = newest["omega_d"] + (newest.get("omega_dot_d") or 0.0) * dt
        self.tracking.add(tr.t, tr.v_c, tr.omega, v_d, omega_d, controlled)

    def on_estimate(self, agent: int, msg: dict[str, Any]) -> None:
        view = self.views.get(agent)
        if view is None:
            return
        if "health" in msg:
            view.health = msg["health"]
        if msg.get("final"):
            return
        est = estimate_from_wire(agent, msg)
        view.estimate = est
        view.count += 1
        view.lat_ms = msg.get("lat_ms")
        truth = self.truth_at(est.k)
        if truth is not None and len(truth.z) == len(self.agents):
            view.add_errors(truth.t, estimate_errors(est, truth, self.index[agent]))

    def on_status(self, msg: dict[str, Any]) -> None:
        self.status = msg
        if msg.get("state") == "stopped" and msg.get("reason"):
            self.add_stop("rig", str(msg["reason"]), msg.get("t"))

    def on_stop(self, msg: dict[str, Any]) -> None:
        reason = str(msg.get("reason", "stop"))
        if self.stop_requested is None:
            self.stop_requested = reason

    def add_stop(self, process: str, reason: str, t: float | None = None) -> None:
        entry = {"t": self.rig_t if t is None else t, "process": process, "reason": reason}
        if entry not in self.stops:
            self.stops.append(entry)

    def update_rates(self) -> None:
        now = time.monotonic()
        for view in self.views.values():
            t0, c0 = view._rate_mark
            if t0:
                view.rate_hz = (view.count - c0) / max(now - t0, 1e-9)
            view._rate_mark = (now, view.count)

    def errors_finite(self, agent: int) -> dict[str, float | None] | None:
        e = self.views[agent].errors
        if e is None:
            return None
        return {q: (None if v is None or not math.isfinite(v) else v) for q, v in e.items()}
