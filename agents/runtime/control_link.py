"""Between an agent's estimator and its controller: the law's inputs each tick (docs/control.md).

`ControlLink.after_step` takes what the estimator step returned — the share to send and the
estimate — and returns the agent's `Command`; it also writes the agent's control-readiness hop
count into the share (``aux["ctl"]`` = (c_i,), so it travels, is delayed and lost like the rest
of the share) and reads the neighbours' from their newest shares. With the integral agreement on
(`k_agree` > 0) the tuple also carries the integral states, (c_i, 1 if integrating else 0,
∫e_vx m, ∫e_vy m, ∫e_ω rad); a share with the hop count alone counts as not integrating. The
inputs of the law come from the estimate and the ledger's Σ_j ‖ẑ_j‖²
(`LaggedStages.contact_spread`) — or, for the oracle (`--control-oracle`, simulated rigs), from
the rig's truth message, so that a run can be compared with the best the law can do.

Sans-I/O, like the runtime: live and offline drive it the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from agents.control.controller import AgentController, Command, ControllerOptions
from agents.control.law import LoadEstimate
from agents.control.trajectory import Trajectory
from agents.estimator import AgentEstimator
from agents.estimator.messages import Estimate, Share


@dataclass(frozen=True)
class ControlOptions:
    """A closed-loop run's controller (docs/control.md): the trajectory spec
    (`agents.control.trajectory.parse_trajectory`), the controller's options, and whether it runs
    on the truth (the oracle)."""

    trajectory: str = "hold"
    controller: ControllerOptions = field(default_factory=ControllerOptions)
    oracle: bool = False


SPREAD_EVERY = 10
"""Σ‖ẑ_j‖² is recomputed every this many ticks: it moves with the geometry estimate only."""


class ControlLink:
    """Agent `estimator.i`'s controller fed by its estimator (or by the truth, `oracle`)."""

    def __init__(self, estimator: AgentEstimator, agents: Sequence[int], trajectory: Trajectory,
                 options: ControllerOptions | None = None, *, oracle: bool = False) -> None:
        self.estimator = estimator
        self.index = list(agents).index(estimator.i)
        self.controller = AgentController(estimator.i, estimator.n, trajectory, options)
        self.oracle = oracle
        self.truth: Mapping[str, Any] | None = None
        self._spread: float | None = None
        self.last: Command | None = None

    def observe_truth(self, truth: Mapping[str, Any]) -> None:
        """The rig's newest truth message (the oracle's inputs)."""
        self.truth = truth

    def after_step(self, share: Share, est: Estimate) -> Command:
        """The command for the tick just stepped; tags `share` with the readiness hop count and
        the integral states (module docstring)."""
        views = self.estimator.views
        ctl = self.controller
        agree = ctl.options.k_agree > 0.0
        hops: list[int | None] = []
        integrals: list[tuple[float, float, float]] = []
        for j in self.estimator.neighbours:
            view = views.get(j)
            c = view.aux.get("ctl") if view is not None else None
            hops.append(int(c[0]) if c else None)
            if agree and c is not None and len(c) >= 5 and c[1] > 0.0 and \
                    all(math.isfinite(x) for x in c[2:5]):
                integrals.append((c[2], c[3], c[4]))
        law_in = self._from_estimate(est)
        # The oracle switches when the estimator would, so both control the same stretch.
        complete = law_in is not None
        if self.oracle:
            law_in, est_t = self._from_truth() if complete else (None, None)
        else:
            est_t = est.t if law_in is not None else None
        command = ctl.step(est.t, law_in, est_t, hops, integrals)
        if agree:
            ix, iy, iw = ctl.integrals
            share.aux["ctl"] = (float(ctl.hops), 1.0 if ctl.integrating else 0.0, ix, iy, iw)
        else:  # the integrals would cross the network for nothing
            share.aux["ctl"] = (float(ctl.hops),)
        self.last = command
        return command

    def _from_estimate(self, est: Estimate) -> LoadEstimate | None:
        if est.k % SPREAD_EVERY == 0 or self._spread is None:
            lagged = self.estimator.lagged
            self._spread = lagged.contact_spread() if lagged is not None else None
        spread = self._spread
        if est.m is None or est.J is None or est.v_c is None or est.omega is None or \
                est.z is None or est.z_c is None or spread is None:
            return None
        friction = (est.viscous or 0.0, est.coulomb or 0.0, est.rot_viscous or 0.0,
                    est.rot_coulomb or 0.0)
        return LoadEstimate(m=est.m, J=est.J, v_c=est.v_c, omega=est.omega, z_i=est.z,
                            z_c=est.z_c, spread=spread, n=self.estimator.n, friction=friction)

    def _from_truth(self) -> tuple[LoadEstimate | None, float | None]:
        truth = self.truth
        if truth is None:
            return None, None
        try:
            z = truth["z"]
            zi = z[self.index]
            spread = sum(v[0] * v[0] + v[1] * v[1] for v in z)
            law_in = LoadEstimate(
                m=float(truth["m"]), J=float(truth["J"]),
                v_c=(float(truth["v_c"][0]), float(truth["v_c"][1])),
                omega=float(truth["omega"]), z_i=(float(zi[0]), float(zi[1])),
                z_c=(float(truth["z_c"][0]), float(truth["z_c"][1])), spread=spread,
                n=self.estimator.n)
            fr = truth.get("friction") or (0.0, 0.0, 0.0, 0.0)
            law_in = replace(law_in, friction=(float(fr[0]), float(fr[1]), float(fr[2]),
                                               float(fr[3])))
            t = float(truth["t"])
        except (KeyError, IndexError, TypeError, ValueError):
            return None, None
        return (law_in, t) if math.isfinite(t) else (None, None)
