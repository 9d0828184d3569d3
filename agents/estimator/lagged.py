"""Stages 9 and 11 behind the tick, on the ledger's completed intervals (team "ledger").

The ledger (ledger.py) has the team's sums of (f, η) over an interval of blocks once every agent's
records of it have arrived: diameter × (delay + relay period) after the interval's end.
`LaggedStages` keeps the agent's own history of its last LAG_TICKS ticks — θ̂ = ∫ω̂ dt, ω̂, v̂_C and
the stage-6 ω samples — and replays each completed interval's ticks into the observer (stage 9)
and the mass regression (stage 11) with the interval's mean team inputs held over each tick: they
see exactly the inputs of an instantaneous network, only later. Whatever turns with the body — the
ledger's edge vectors of past blocks (stage 5), the observer's ẑ_C of the instant it has reached —
is carried to the present by the rotation since then, θ̂(now) - θ̂(then) (exact for a rigid body,
up to the error of ω̂ integrated over the lag). docs/delay-tolerance.md gives the derivation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from agents.estimator.config import EstimatorConfig
from agents.estimator.ledger import Interval, Ledger
from agents.estimator.mass import MassRegression, new_mass_regression
from agents.estimator.observer import CoMObserver, new_observer
from agents.estimator.planar import Vec2, rotate

LAG_TICKS = 2048  # how far stages 9 and 11 may run behind the tick (4 s at 500 Hz)


class LaggedStages:
    """Agent `ledger.me`'s stages 9 and 11 on the intervals of `ledger`, and the rotation θ̂.

    theta:     θ̂ = ∫ω̂ dt (rad) up to the current tick
    observer:  stage 9, created at the first fed tick at or after `start_observer`
    mass:      stage 11, created at the first fed tick with a v̂_C
    mean:      the team's mean inputs (f̃x N, f̃y N, η̃ N·m) of the newest fed interval
    """

    __slots__ = ("_fed_k", "_fed_theta", "_lag", "_obs_cache", "_omega_at", "_start_t", "cfg",
                 "ledger", "mass", "mean", "n", "observer", "reported", "theta")

    def __init__(self, cfg: EstimatorConfig, n_agents: int, ledger: Ledger) -> None:
        self.cfg = cfg
        self.n = n_agents
        self.ledger = ledger
        self.theta = 0.0
        # Ring of the last LAG_TICKS ticks: (k, t, θ̂, ω̂, v̂_C or None).
        self._lag: list[tuple[int, float, float, float, Vec2 | None] | None] = [None] * LAG_TICKS
        self._omega_at: dict[float, float] = {}  # stage-6 ω sample by its instant
        self._start_t: float | None = None
        self._fed_k: int | None = None  # stages 9 and 11 have run up to this tick's instant,
        self._fed_theta = 0.0  # when θ̂ was this (rad)
        self.mean: tuple[float, float, float] | None = None
        self.observer: CoMObserver | None = None
        self.mass: MassRegression | None = None
        self.reported = False  # the observer's ẑ_C and Ĵ are good enough to report
        self._obs_cache: tuple[float, Vec2 | None, float | None] = (-1.0, None, None)

    # -- the agent's own history ------------------------------------------------------------------
    def turn(self, rate: float, dt: float) -> None:
        """The body turned at ω̂ = rate (rad/s) for dt (s) since the last tick: θ̂ += ω̂ dt."""
        self.theta += rate * dt

    def note_omega_sample(self, t: float, omega: float) -> None:
        """Stage 6's ω sample (rad/s) of instant t, for the observer when it reaches t."""
        self._omega_at[t] = omega

    def record_tick(self, k: int, t: float, rate: float, v_c: Vec2 | None) -> None:
        """Tick k at t (s): θ̂ now, ω̂ (rad/s) and v̂_C (m/s, None until stage 10 has one)."""
        self._lag[k % LAG_TICKS] = (k, t, self.theta, rate, v_c)

    def start_observer(self, t: float) -> None:
        """ẑ_i has settled at t (s): stage 9 starts with the fed ticks from t on."""
        if self._start_t is None:
            self._start_t = t

    def _theta_at(self, k: int) -> float | None:
        entry = self._lag[k % LAG_TICKS]
        return entry[2] if entry is not None and entry[0] == k else None

    # -- stage 5 from the team's edge graph --------------------------------------------------------
    def centroid(self) -> Vec2 | None:
        """Stage 5: ẑ_i = Σ_e c_e ē_e (m) with every edge vector turned from its block's last tick
        to now by θ̂(now) - θ̂(then); None until the whole graph is known or when an edge vector
        is older than the history (the caller keeps the estimate it has)."""
        terms = self.ledger.edge_estimates()
        if not terms:
            return None
        B = self.ledger.block_ticks
        x = y = 0.0
        for c, block, e in terms:
            then = self._theta_at((block + 1) * B - 1)
            if then is None:
                return None
            a = self.theta - then
            ca, sa = math.cos(a), math.sin(a)
            x += c * (ca * e[0] - sa * e[1])
            y += c * (sa * e[0] + ca * e[1])
        return (x, y)

    def contact_spread(self) -> float | None:
        """S = Σ_a ‖ẑ_a‖² (m²) over the team, every agent's centroid offset from the team's edge
        graph as in `centroid` (the controller's denominator, docs/control.md); None until the
        whole graph is known. Edge vectors of different blocks are turned to the present first,
        as `centroid` does: the offsets must be those of one instant."""
        values, coeffs = self.ledger.team_edge_estimates()
        if not values:
            return None
        B = self.ledger.block_ticks
        turned: list[Vec2] = []
        for block, e in values:
            then = self._theta_at((block + 1) * B - 1)
            if then is None:
                return None
            turned.append(rotate(e, self.theta - then))
        total = 0.0
        for c in coeffs:
            x = y = 0.0
            for w, e in zip(c.values(), turned):
                x += w * e[0]
                y += w * e[1]
            total += x * x + y * y
        return total

    # -- stages 9 and 11 behind the tick -----------------------------------------------------------
    def feed(self, intervals: Iterable[Interval]) -> None:
        """Stages 9 and 11 over the completed intervals, in order."""
        for interval in intervals:
            self._feed_interval(interval)

    def _feed_interval(self, interval: Interval) -> None:
        """Stages 9 and 11 over the ticks of one completed interval, with the team's mean inputs
        ū = (f̃x N, f̃y N, η̃ N·m) of the interval held over each of its ticks; an interval of
        unknown inputs, or longer than `ledger_max_gap` blocks (a partition), is bridged."""
        cfg = self.cfg
        B = self.ledger.block_ticks
        start, stop = (interval.first + 1) * B, (interval.last + 1) * B
        if not interval.valid or interval.last - interval.first > cfg.ledger_max_gap:
            self._bridge_gap(stop)
            return
        u = interval.mean
        self.mean = u
        f_total = (u[0], u[1])
        lag = self._lag
        for m in range(start, stop):
            entry = lag[m % LAG_TICKS]
            nxt = lag[(m + 1) % LAG_TICKS]
            if entry is None or entry[0] != m or nxt is None or nxt[0] != m + 1:
                self._bridge_gap(m + 1)
                continue
            self._fed_theta = nxt[2]
            _, t_m, _, rot_m, v_c = entry
            dt_m = nxt[1] - t_m
            if self._start_t is not None and t_m >= self._start_t:
                self._observer_tick(t_m, rot_m, nxt[3], u, dt_m)
            else:
                self._omega_at.pop(t_m, None)
            if v_c is not None:
                if self.mass is None:
                    self.mass = new_mass_regression(cfg, self.n)
                prev = lag[(m - 1) % LAG_TICKS]
                self.mass.update(v_c, f_total, t_m - prev[1] if prev is not None else dt_m)
            self._fed_k = m + 1
        if len(self._omega_at) > LAG_TICKS:
            for key in sorted(self._omega_at)[:len(self._omega_at) - LAG_TICKS]:
                del self._omega_at[key]

    def _observer_tick(self, t_m: float, rate: float, rate_next: float,
                       u: tuple[float, float, float], dt_m: float) -> None:
        """Stage 9 over the past tick at t_m (s) of dt_m (s): its ω sample if it had one, the
        next tick's ω̂ (rad/s) for the rotation, the interval's inputs u; reported once it has
        run observer_min_s and (Kalman) Ĵ's relative std is below observer_report_std."""
        cfg = self.cfg
        obs = self.observer
        if obs is None:
            obs = self.observer = new_observer(cfg, rate)
        obs.step(self._omega_at.pop(t_m, None), rate_next, u, dt_m)
        if not self.reported and obs.elapsed >= cfg.observer_min_s and \
                obs.inertia_rel_std < cfg.observer_report_std:
            self.reported = True

    def _bridge_gap(self, to_k: int) -> None:
        """Stages 9 and 11 skip to tick `to_k` over ticks whose team inputs are unknown: the
        observer turns ẑ_C/J by the rotation since and restarts ω, the mass regression drops its
        open block."""
        entry = self._lag[to_k % LAG_TICKS]
        if entry is None or entry[0] != to_k:
            return  # not in the history (yet): the next interval bridges
        if self.observer is not None and self._fed_k is not None:
            self.observer.bridge_gap(entry[2] - self._fed_theta, entry[3])
        if self.mass is not None:
            self.mass.restart_block()
        self._fed_k, self._fed_theta = to_k, entry[2]

    # -- what they know now ------------------------------------------------------------------------
    def reported_com(self, omega_hat: float | None) -> tuple[Vec2 | None, float | None]:
        """(ẑ_C m, Ĵ kg·m²) once reported, else (None, None); ẑ_C is the observer's of the instant
        it has reached — the end of its last fed tick less its open block — turned to now."""
        obs = self.observer
        if obs is None or not self.reported:
            return None, None
        if self._obs_cache[0] != obs.elapsed:
            self._obs_cache = (obs.elapsed, obs.z_c, obs.inertia)
        z_c = self._obs_cache[1]
        if z_c is None:
            return None, None
        J = self._obs_cache[2]
        if self._fed_k is None:
            return z_c, J
        return rotate(z_c, self.theta - self._fed_theta + (omega_hat or 0.0) * obs.pending_s), J

    def mass_estimate(self) -> float | None:
        """Stage 11's m̂ (kg) once the regression has run mass_min_s."""
        mass = self.mass
        return mass.mass if mass is not None and mass.elapsed >= self.cfg.mass_min_s else None

    def friction_estimate(self) -> tuple[float | None, float | None, float | None, float | None]:
        """(β̂ N·s/m, K̂_c N, b̂ N·m·s/rad, K̂_ω N·m) of the friction model (docs/friction.md):
        the rotational pair once Ĵ is reported, the linear pair once m̂ is, each None while the
        motion has not made it identifiable."""
        obs = self.observer
        b = k_w = beta = k_c = None
        frac = self.cfg.friction_report_frac
        if obs is not None and self.reported:
            b, k_w = obs.rot_friction(frac)
        if self.mass_estimate() is not None and self.mass is not None:
            beta, k_c = self.mass.lin_friction(frac)
        return beta, k_c, b, k_w
