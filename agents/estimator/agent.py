"""One agent's estimator: all 11 stages, holding only agent i's own state.

Each tick k the caller passes agent i's measurement and whatever neighbour messages have arrived
since the last tick; the step returns the message to share and the estimates. No I/O, clocks or
threads: the same object runs inside a live agent process and inside offline replay.

Time alignment. Neighbour j's share of tick k_j carries v_j(k_j); stage 1 pairs it with agent i's
own v_i(k_j) from a short history, never with a newer one. Consensus and centroid states of the
neighbours are the ones of their last share (k-1 on an ideal network). With rotation compensation,
everything that rotates with the body — neighbours' ẑ_j, edge vectors — is brought to the current
tick by the rigid rotation ω̂Δt before use, so staleness costs no lag.

Phases: "kinematic" (edges learning d_ij) → "centroid" (edges ready, ẑ_i settling) → "dynamic"
(observer of z_C, J running) → "complete" (mass available).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from operator import attrgetter
from typing import cast

from agents.estimator.centroid import CentroidBalance, centroid_step
from agents.estimator.config import EstimatorConfig
from agents.estimator.consensus import (
    BalancedCascade,
    CascadedConsensus,
    ProportionalIntegralConsensus,
)
from agents.estimator.edge import EdgeEstimator
from agents.estimator.ledger import Interval, Ledger
from agents.estimator.mass import DifferencedMassRegression, FilteredMassRegression
from agents.estimator.messages import Estimate, Measurement, Share
from agents.estimator.observer import KalmanCoMObserver, ThesisCoMObserver
from agents.estimator.omega import RateTracker
from agents.estimator.planar import ZERO, Vec2, rotate
from agents.estimator.velocity import com_velocity

log = logging.getLogger(__name__)

HISTORY_TICKS = 500  # own-velocity / edge-vector history for tick pairing (1 s at 500 Hz)
LAG_TICKS = 2048  # how far stages 9 and 11 may run behind the tick with team "ledger" (4 s)
_MISSING = object()
_SHARE_ORDER = attrgetter("sender", "k")
_ANCHOR_OMEGA_MIN = 0.2  # rad/s: below, z_i from velocities is too noisy to anchor on
_OMEGA_SAMPLE_SPREAD_S = 0.1  # stage 6 averages the edges sampled within this of the newest
_NO_EDGES: dict[int, Vec2 | None] = {}


class AgentEstimator:
    """The decentralized estimator of agent `agent_id`.

    neighbours: ids of its graph neighbours (it may lose and regain them later)
    n_agents:   n, assumed known (f̃ = n f_mean, η̃ = n mean η)
    """

    __slots__ = (
        "_fed_k",
        "_fed_theta",
        "_first_contact",
        "_hist",
        "_lag",
        "_ledger_mean",
        "_neighbour_set",
        "_obs_cache",
        "_obs_queue",
        "_obs_start_t",
        "_obs_time",
        "_observer_reported",
        "_omega_at",
        "_omega_sample_t",
        "_theta",
        "_u_prev",
        "centroid_balance",
        "cfg",
        "consensus",
        "counters",
        "edges",
        "edges_ready_at",
        "i",
        "k",
        "ledger",
        "mass",
        "n",
        "neighbours",
        "network_ready_at",
        "observer",
        "omega_raw",
        "omega_tracker",
        "ready_hops",
        "t",
        "views",
        "z",
    )

    def __init__(self, agent_id: int, neighbours: Iterable[int], n_agents: int,
                 config: EstimatorConfig) -> None:
        self.i = agent_id
        self.n = n_agents
        self.cfg = config
        self.neighbours: list[int] = sorted(neighbours)
        self._neighbour_set = set(self.neighbours)
        self.edges: dict[int, EdgeEstimator] = {j: EdgeEstimator(config) for j in self.neighbours}
        self.views: dict[int, Share] = {}
        self.counters: dict[int, Counter[str]] = {j: Counter() for j in self.neighbours}
        # Ring of the last HISTORY_TICKS ticks: (k, t, own velocity, own raw edge vectors).
        self._hist: list[tuple[int, float, Vec2, dict[int, Vec2 | None]] | None] = \
            [None] * HISTORY_TICKS
        self.k: int | None = None
        self.t: float | None = None
        # ẑ_i; None while a late joiner waits for its edges (it then takes no part in stage 5).
        self.z: Vec2 | None = ZERO
        self._first_contact = True
        self.centroid_balance = CentroidBalance() if config.centroid_balance else None
        self.consensus: (CascadedConsensus | BalancedCascade | ProportionalIntegralConsensus
                         | None) = None
        self._u_prev: tuple[float, float, float] | None = None
        self._obs_queue: deque[tuple[float, float, tuple[float, float, float], float]] = deque()
        self._obs_time = 0.0
        self.omega_tracker = RateTracker(config.omega_filter_hz, config.omega_damping)
        self.omega_raw: float | None = None
        self._omega_sample_t: float | None = None
        self.edges_ready_at: float | None = None
        self.ready_hops = 0
        self.network_ready_at: float | None = None
        self.observer: KalmanCoMObserver | ThesisCoMObserver | None = None
        self.mass: FilteredMassRegression | DifferencedMassRegression | None = None
        self._observer_reported = False
        self._obs_cache: tuple[float, Vec2 | None, float | None] = (-1.0, None, None)
        # Team "ledger": exact team sums over past intervals, stages 9 and 11 fed behind the tick.
        self.ledger = Ledger(agent_id, n_agents, block_ticks=config.ledger_block_ticks,
                             window=config.ledger_window) if config.team == "ledger" else None
        self._theta = 0.0  # ∫ω̂ dt (rad): carries past vectors to the present
        # Ring of the last LAG_TICKS ticks: (k, t, ∫ω̂ dt, ω̂, v̂_C or None).
        self._lag: list[tuple[int, float, float, float, Vec2 | None] | None] = [None] * LAG_TICKS
        self._omega_at: dict[float, float] = {}  # stage-6 ω sample by its instant
        self._obs_start_t: float | None = None
        self._fed_k: int | None = None  # stages 9 and 11 have run up to this tick's instant,
        self._fed_theta = 0.0  # when ∫ω̂ dt was this (rad)
        self._ledger_mean: tuple[float, float, float] | None = None

    # -- graph changes (live: a neighbour crashed, froze or came back) ---------------------------
    def drop_neighbour(self, j: int) -> None:
        if j in self.neighbours:
            self.neighbours.remove(j)
            self._neighbour_set.discard(j)
            if isinstance(self.consensus, BalancedCascade):
                self.consensus.reset_edge(j)
            if self.centroid_balance is not None:
                self.centroid_balance.reset_edge(j)
            self.views.pop(j, None)
            log.info("agent %d: edge to %d dropped", self.i, j)

    def add_neighbour(self, j: int) -> None:
        if j not in self.neighbours:
            self.neighbours.append(j)
            self.neighbours.sort()
            self._neighbour_set.add(j)
            if isinstance(self.consensus, BalancedCascade):
                self.consensus.reset_edge(j)
            if self.centroid_balance is not None:
                self.centroid_balance.reset_edge(j)
            # The edge geometry is rigid: keep what was learnt, restart the fit segment.
            self.edges.setdefault(j, EdgeEstimator(self.cfg))
            self.counters.setdefault(j, Counter())
            log.info("agent %d: edge to %d restored", self.i, j)

    @property
    def degree(self) -> int:
        return len(self.neighbours)

    # -- the step --------------------------------------------------------------------------------
    def step(self, meas: Measurement, inbox: Sequence[Share]) -> tuple[Share, Estimate]:
        """One tick k: agent i's measurement and the neighbours' shares that arrived since the
        last tick; returns what to share and the estimates."""
        if self.ledger is not None:
            return self._step_ledger(meas, inbox)
        return self._step_consensus(meas, inbox)

    def _step_consensus(self, meas: Measurement, inbox: Sequence[Share]) -> tuple[Share, Estimate]:
        cfg = self.cfg
        k, t = meas.k, meas.t
        dt = t - self.t if self.t is not None else cfg.ts
        self._remember(k, t, meas.vel)
        if inbox:
            self._receive(inbox)
        deg = len(self.neighbours)
        omega_prev = self.omega_tracker.at(t)
        rot_rate = omega_prev if (cfg.rotation_compensation and omega_prev is not None) else 0.0
        # The rigid rotation over one tick, which is the age of nearly everything brought forward.
        c_dt, s_dt = (math.cos(rot_rate * dt), math.sin(rot_rate * dt)) if rot_rate else (1.0, 0.0)

        def rotated(v: Vec2, age: float) -> Vec2:
            """v brought forward by the rigid rotation over `age` seconds."""
            if age == dt:
                c, s = c_dt, s_dt
            else:
                c, s = math.cos(rot_rate * age), math.sin(rot_rate * age)
            return (c * v[0] - s * v[1], s * v[0] + c * v[1])

        # One pass over the neighbours: stage 4 (raw and antisymmetric edge vectors), the
        # centroid terms of stage 5, the per-edge ω of stage 6, and the readiness hop count.
        raw: dict[int, Vec2 | None] = {}
        heard: list[tuple[float, Share]] = []
        terms = []
        terms_views: list[tuple[float, Vec2, Vec2, Share]] = []
        all_ready = deg > 0
        hops = self.n
        for j in self.neighbours:
            edge = self.edges[j]
            e_raw = raw[j] = edge.z_at(t)
            if not edge.ready:
                all_ready = False
            view = self.views.get(j)
            if view is None:
                hops = 0
                continue
            if view.k < k - 1:
                self.counters[j]["stale"] += 1  # the one-tick-late message has not arrived
            if view.ready < hops:
                hops = view.ready
            w = 1.0 / (1.0 + (deg if deg > view.deg else view.deg))
            heard.append((w, view))
            e = self._antisymmetric_edge(j, view, e_raw, t)
            if view.z is not None and e is not None:
                zj = rotated(view.z, t - view.t) if rot_rate else view.z
                terms.append((w, zj, e))
                terms_views.append((w, zj, e, view))
        self._hist[k % HISTORY_TICKS] = (k, t, meas.vel, raw)

        # Stage 5: centroid, with every state brought to this tick by the rigid rotation.
        if self.z is not None:
            own = rotated(self.z, dt) if rot_rate else self.z
            self.z = centroid_step(own, terms, cfg.centroid_leak)
            bal = self.centroid_balance
            if bal is not None:
                bal.turn(rot_rate * dt)
                zx, zy = self.z
                for w, zj, e, view in terms_views:
                    j = view.sender
                    bal.add_flux(j, (w * (zj[0] + e[0] - own[0]), w * (zj[1] + e[1] - own[1])), k)
                    if view.zflux:
                        repair = bal.correction(j, view.zflux.get(self.i), view.k, rot_rate,
                                                t - view.t)
                        if repair is not None:
                            zx, zy = zx + repair[0], zy + repair[1]
                self.z = (zx, zy)
            if cfg.centroid_anchor and self.consensus is not None and \
                    self.network_ready_at is not None and omega_prev and \
                    abs(omega_prev) > _ANCHOR_OMEGA_MIN:
                # v_i - v_G = ω Q z_i for the centroid G of a rigid body: an absolute, noisy z_i
                # from the consensus estimate of v_G, weighed in lightly. It pins Σ ẑ_i = 0 when
                # lost or late messages break the iteration's conservation.
                vg = self.consensus.value
                dvx, dvy = meas.vel[0] - vg[3], meas.vel[1] - vg[4]
                eps = cfg.centroid_anchor
                zx, zy = self.z
                self.z = ((1.0 - eps) * zx + eps * dvy / omega_prev,
                          (1.0 - eps) * zy - eps * dvx / omega_prev)
        elif all_ready and terms:
            # A late joiner (restarted while the others ran) starts from a neighbour's state and
            # the edge between them, ẑ_i = ẑ_j + ẑ_ij, instead of 0: Σ ẑ stays ≈ 0.
            _, zj, e = terms[0]
            self.z = (zj[0] + e[0], zj[1] + e[1])
            log.info("agent %d joined a running network: ẑ_i taken from a neighbour", self.i)
        z = self.z if self.z is not None else ZERO

        new_omega, sample_t = self._rate_sample()
        omega_hat = self.omega_tracker.at(t)

        # Stages 7-8: dynamic average consensus of (f_i, η_i), η_i = ẑ_i⊥ᵀ f_i + τ_i.
        f = meas.f
        r: tuple[float, ...] = (f[0], f[1], -z[1] * f[0] + z[0] * f[1] + meas.tau)
        if cfg.centroid_anchor:
            r = (*r, meas.vel[0], meas.vel[1])  # v_G = mean v_i for the centroid's anchor
        cons = self.consensus
        if cons is None:
            if cfg.consensus == "first-order":
                cons = CascadedConsensus(cfg.consensus_order, r)
            elif cfg.consensus == "balanced":
                cons = BalancedCascade(cfg.consensus_order, r)
            else:
                cons = ProportionalIntegralConsensus(
                    r, order=cfg.consensus_order, anchor=cfg.pi_anchor, gain_p=cfg.pi_gain_p,
                    gain_i=cfg.pi_gain_i)
            self.consensus = cons
        elif isinstance(cons, BalancedCascade):
            cons.step(k, r, [(view.sender, w, view.consensus,
                              view.flux.get(self.i) if view.flux else None, view.k)
                             for w, view in heard])
        else:
            cons.step(r, [(w, view.consensus) for w, view in heard])
        mean = cons.value
        n = self.n
        f_mean = (mean[0], mean[1])
        f_total = (n * mean[0], n * mean[1])
        eta_total = n * mean[2]

        # Phase gates: own edges ready, then every agent's (hop count, see Share.ready), then
        # settling of the centroid.
        if self.edges_ready_at is None and all_ready:
            self.edges_ready_at = t
        self.ready_hops = 0 if self.edges_ready_at is None else min(n, 1 + hops)
        if self.network_ready_at is None and self.ready_hops >= n:
            self.network_ready_at = t
        centroid_ok = self.network_ready_at is not None and \
            t - self.network_ready_at >= cfg.centroid_settle_s

        # Stage 9: observer of z_C and J.
        if centroid_ok and self.observer is None and omega_hat is not None:
            self.observer = self._new_observer(omega_hat)
            self._obs_time = self.t if self.t is not None else t
        obs = self.observer
        if obs is not None and omega_hat is not None:
            if self._u_prev is not None and self.t is not None:
                # The interval [t_(k-1), t_k] with the inputs held over it; the observer runs
                # at the time of its ω measurements (on a late network: behind the tick).
                self._obs_queue.append((self.t, dt, self._u_prev, omega_hat))
            self._advance_observer(obs, new_omega, sample_t)
            if not self._observer_reported and obs.elapsed >= cfg.observer_min_s and \
                    obs.inertia_rel_std < cfg.observer_report_std:
                self._observer_reported = True
        self._u_prev = (f_total[0], f_total[1], eta_total)
        z_c = J = None
        if obs is not None and self._observer_reported:
            if self._obs_cache[0] != obs.elapsed:  # the observer moves once per block
                self._obs_cache = (obs.elapsed, obs.z_c, obs.inertia)
            _, z_c, J = self._obs_cache
            # z_C turns with the body: bring the observer's estimate (of the instant it has
            # reached) to this tick.
            behind = t - self._obs_time + obs.pending_s
            if z_c is not None and behind and omega_hat is not None:
                z_c = rotate(z_c, omega_hat * behind)

        # Stage 10: v_C.
        v_c = com_velocity(meas.vel, omega_hat, z, z_c) \
            if z_c is not None and omega_hat is not None else None

        # Stage 11: mass.
        m = None
        if v_c is not None:
            if self.mass is None:
                self.mass = self._new_mass()
            self.mass.update(v_c, f_total, dt)
            if self.mass.elapsed >= cfg.mass_min_s:
                m = self.mass.mass

        phase = ("complete" if m is not None else "dynamic" if obs is not None
                 else "centroid" if self.edges_ready_at is not None else "kinematic")
        self.k, self.t = k, t
        zflux: dict[int, Vec2] = {}
        if self.centroid_balance is not None:
            for j in self.neighbours:
                zphi = self.centroid_balance.flux(j, k)
                if zphi is not None:
                    zflux[j] = zphi
        flux = {}
        if isinstance(cons, BalancedCascade):
            for j in self.neighbours:
                phi = cons.flux(j, k)
                if phi is not None:
                    flux[j] = phi
        share = Share(sender=self.i, k=k, t=t, vel=meas.vel, deg=deg, zij=raw, z=self.z,
                      consensus=tuple(cons.x), omega=omega_hat, ready=self.ready_hops,
                      flux=flux, zflux=zflux)
        estimate = Estimate(
            agent=self.i, k=k, t=t, omega=omega_hat,
            z=self.z if centroid_ok else None, z_c=z_c, J=J, m=m, v_c=v_c, f_mean=f_mean,
            eta=eta_total if centroid_ok else None,
            d={j: self.edges[j].d for j in self.neighbours}, phase=phase)
        return share, estimate

    # -- the step with team "ledger" (delay-tolerant) ----------------------------------------------
    def _step_ledger(self, meas: Measurement, inbox: Sequence[Share]) -> tuple[Share, Estimate]:
        """Stages 1-4 and 6 as in the consensus step (pairing by tick); stage 5 from the ledger's
        edge graph; stages 7-8 as exact team sums over past intervals, on which stages 9 and 11
        run behind the tick; stage 10 and the reported ẑ_C at the present (docs/delay-tolerance.md)."""
        cfg = self.cfg
        ledger = self.ledger
        assert ledger is not None
        k, t = meas.k, meas.t
        dt = t - self.t if self.t is not None else cfg.ts
        self._remember(k, t, meas.vel)
        changed = False
        if inbox:
            self._receive(inbox)
            for share in inbox:
                if share.ledger and share.sender in self._neighbour_set:
                    changed = ledger.merge(share.ledger) or changed
        omega_prev = self.omega_tracker.at(t)
        rate = omega_prev if omega_prev is not None else 0.0
        self._theta += rate * dt

        # Stage 4: raw edge vectors; stage 6: ω from the edges, when they brought a new sample.
        raw = {j: self.edges[j].z_at(t) for j in self.neighbours}
        all_ready = bool(self.neighbours) and all(self.edges[j].ready for j in self.neighbours)
        self._hist[k % HISTORY_TICKS] = (k, t, meas.vel, raw)
        new_omega, sample_t = self._rate_sample()
        if new_omega and sample_t is not None and self.omega_raw is not None:
            self._omega_at[sample_t] = self.omega_raw
        omega_hat = self.omega_tracker.at(t)

        # Stage 5: the least-squares centroid of the team's edge graph, carried to this tick.
        if self.z is not None and rate:
            self.z = rotate(self.z, rate * dt)
        if changed or self.z is None:
            self.z = self._ledger_centroid() or self.z
        z = self.z if self.z is not None else ZERO

        # Stages 7-8 contributions, and the own record at the end of a block.
        f = meas.f
        eta_i = -z[1] * f[0] + z[0] * f[1] + meas.tau
        if self.edges_ready_at is None and all_ready:
            self.edges_ready_at = t
        own = ledger.add_own(k, f, eta_i, self.edges_ready_at is not None, raw)
        if self.network_ready_at is None and ledger.team_ready:
            self.network_ready_at = t
        ready_at = self.network_ready_at
        self.ready_hops = self.n if ready_at is not None else \
            (1 if self.edges_ready_at is not None else 0)
        centroid_ok = ready_at is not None and t - ready_at >= cfg.centroid_settle_s
        if centroid_ok and self._obs_start_t is None:
            self._obs_start_t = t

        # Stages 9 (observer) and 11 (mass) behind the tick, on the completed intervals; then
        # stage 10 with what they know now (v̂_C joins this tick's history entry).
        rate_now = omega_hat if omega_hat is not None else 0.0
        self._lag[k % LAG_TICKS] = (k, t, self._theta, rate_now, None)
        self.k, self.t = k, t
        if own is not None or changed:
            for interval in ledger.intervals():
                self._feed_interval(interval)
        z_c = self._reported_com(omega_hat)
        J = self._obs_cache[2] if z_c is not None else None
        v_c = com_velocity(meas.vel, omega_hat, z, z_c) \
            if z_c is not None and omega_hat is not None else None
        if v_c is not None:
            self._lag[k % LAG_TICKS] = (k, t, self._theta, rate_now, v_c)
        m = self.mass.mass if self.mass is not None and self.mass.elapsed >= cfg.mass_min_s \
            else None

        obs = self.observer
        phase = ("complete" if m is not None else "dynamic" if obs is not None
                 else "centroid" if self.edges_ready_at is not None else "kinematic")
        mean = self._ledger_mean
        relay = ledger.relay() if k % cfg.ledger_relay_every == cfg.ledger_relay_every - 1 else ()
        share = Share(sender=self.i, k=k, t=t, vel=meas.vel, deg=len(self.neighbours), zij=raw,
                      z=self.z, omega=omega_hat, ready=self.ready_hops, ledger=relay)
        estimate = Estimate(
            agent=self.i, k=k, t=t, omega=omega_hat,
            z=self.z if centroid_ok else None, z_c=z_c, J=J, m=m, v_c=v_c,
            f_mean=(mean[0] / self.n, mean[1] / self.n) if mean is not None else None,
            eta=mean[2] if mean is not None and centroid_ok else None,
            d={j: self.edges[j].d for j in self.neighbours}, phase=phase)
        return share, estimate

    def _rate_sample(self) -> tuple[bool, float | None]:
        """Stage 6: when the edges brought a new sample, their mean ω (`omega_raw`) into the
        tracker. Only edges sampled within _OMEGA_SAMPLE_SPREAD_S of the newest count: one whose
        samples stopped (cut, lost, far later than the others) would hold the mean at its old ω.
        Returns (new sample?, its instant)."""
        edges = [self.edges[j] for j in self.neighbours]
        sample_t = max((e.last_t for e in edges if e.last_t is not None), default=None)
        if sample_t is None or sample_t == self._omega_sample_t:
            return False, sample_t
        omegas = [e.omega for e in edges if e.ready and e.omega is not None and e.last_t is not None
                  and sample_t - e.last_t <= _OMEGA_SAMPLE_SPREAD_S]
        if not omegas:
            return False, sample_t
        self.omega_raw = sum(omegas) / len(omegas)
        self._omega_sample_t = sample_t
        self.omega_tracker.update(sample_t, self.omega_raw)
        return True, sample_t

    def _theta_at(self, k: int) -> float | None:
        entry = self._lag[k % LAG_TICKS]
        return entry[2] if entry is not None and entry[0] == k else None

    def _ledger_centroid(self) -> Vec2 | None:
        """ẑ_i = Σ_e c_e ē_e with every edge vector turned from its block's last tick to now by
        the body's rotation since, ∫ω̂ dt from the own history (exact for a rigid body)."""
        assert self.ledger is not None
        terms = self.ledger.edge_estimates()
        if not terms:
            return None
        B = self.ledger.block_ticks
        x = y = 0.0
        for c, block, e in terms:
            then = self._theta_at((block + 1) * B - 1)
            if then is None:
                return None  # older than the history: keep the estimate we have
            a = self._theta - then
            ca, sa = math.cos(a), math.sin(a)
            x += c * (ca * e[0] - sa * e[1])
            y += c * (sa * e[0] + ca * e[1])
        return (x, y)

    def _reported_com(self, omega_hat: float | None) -> Vec2 | None:
        """ẑ_C of the observer (of the instant it has reached), turned to this tick."""
        obs = self.observer
        if obs is None or not self._observer_reported:
            return None
        if self._obs_cache[0] != obs.elapsed:
            self._obs_cache = (obs.elapsed, obs.z_c, obs.inertia)
        z_c = self._obs_cache[1]
        if z_c is None or self._fed_k is None:
            return z_c
        # The observer's state is at the end of its last fed tick less its open block.
        return rotate(z_c, self._theta - self._fed_theta + (omega_hat or 0.0) * obs.pending_s)

    def _feed_interval(self, interval: Interval) -> None:
        """Stages 9 and 11 over the ticks of one completed interval, with the team's mean inputs
        (f̃, η̃) of the interval held over each of its ticks; a gap (unknown inputs) is bridged."""
        cfg = self.cfg
        assert self.ledger is not None
        B = self.ledger.block_ticks
        start, stop = (interval.first + 1) * B, (interval.last + 1) * B
        if not interval.valid or interval.last - interval.first > cfg.ledger_max_gap:
            self._bridge_gap(stop)
            return
        u = interval.mean
        self._ledger_mean = u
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
            if self._obs_start_t is not None and t_m >= self._obs_start_t:
                obs = self.observer
                if obs is None:
                    obs = self.observer = self._new_observer(rot_m)
                obs.step(self._omega_at.pop(t_m, None), nxt[3], u, dt_m)
                if not self._observer_reported and obs.elapsed >= cfg.observer_min_s and \
                        obs.inertia_rel_std < cfg.observer_report_std:
                    self._observer_reported = True
            else:
                self._omega_at.pop(t_m, None)
            if v_c is not None:
                if self.mass is None:
                    self.mass = self._new_mass()
                prev = lag[(m - 1) % LAG_TICKS]
                self.mass.update(v_c, f_total, t_m - prev[1] if prev is not None else dt_m)
            self._fed_k = m + 1
        if len(self._omega_at) > LAG_TICKS:
            for key in sorted(self._omega_at)[:len(self._omega_at) - LAG_TICKS]:
                del self._omega_at[key]

    def _bridge_gap(self, to_k: int) -> None:
        """Stages 9 and 11 skip to tick `to_k` over ticks whose team inputs are unknown."""
        obs = self.observer
        entry = self._lag[to_k % LAG_TICKS]
        if entry is None or entry[0] != to_k:
            return  # not in the history (yet): the next interval bridges
        if obs is not None and isinstance(obs, KalmanCoMObserver) and self._fed_k is not None:
            obs.bridge_gap(entry[2] - self._fed_theta, entry[3])
        if self.mass is not None and isinstance(self.mass, FilteredMassRegression):
            self.mass.restart_block()
        self._fed_k, self._fed_theta = to_k, entry[2]

    # -- helpers ---------------------------------------------------------------------------------
    def _advance_observer(self, obs: KalmanCoMObserver | ThesisCoMObserver, new_omega: bool,
                          sample_t: float | None) -> None:
        """Stage 9 on the measurements' clock: run the queued intervals up to the one that
        starts at the new ω sample's time, which gets the measurement. On an ideal network
        that is the interval just queued; with late messages the observer lags (its inputs are
        then the ones of the measured instant, not the newest), and without any ω for a
        second it runs on without measurements."""
        queue = self._obs_queue
        if new_omega and sample_t is not None:
            while queue and queue[0][0] < sample_t:
                t0, dt0, u0, rot0 = queue.popleft()
                obs.step(None, rot0, u0, dt0)
                self._obs_time = t0 + dt0
            if queue and queue[0][0] == sample_t:
                t0, dt0, u0, rot0 = queue.popleft()
                obs.step(self.omega_raw, rot0, u0, dt0)
                self._obs_time = t0 + dt0
        while len(queue) > HISTORY_TICKS:
            t0, dt0, u0, rot0 = queue.popleft()
            obs.step(None, rot0, u0, dt0)
            self._obs_time = t0 + dt0

    def _remember(self, k: int, t: float, vel: Vec2) -> None:
        # Raw edge vectors are added later in the step, once computed.
        self._hist[k % HISTORY_TICKS] = (k, t, vel, _NO_EDGES)

    def _past(self, k: int) -> tuple[int, float, Vec2, dict[int, Vec2 | None]] | None:
        entry = self._hist[k % HISTORY_TICKS]
        return entry if entry is not None and entry[0] == k else None

    def _receive(self, inbox: Sequence[Share]) -> None:
        """Stage 1 for every new neighbour message, in tick order."""
        if len(inbox) > 1:
            inbox = sorted(inbox, key=_SHARE_ORDER)
        views, past = self.views, self._past
        for share in inbox:
            j = share.sender
            if j not in self._neighbour_set:
                continue
            view = views.get(j)
            if view is not None and share.k <= view.k:
                self.counters[j]["old"] += 1
                continue
            views[j] = share
            if self._first_contact:
                self._first_contact = False
                if share.ready > 0 and self.edges_ready_at is None:
                    self.z = None  # the network was running before us
            mine = past(share.k)
            if mine is None:
                self.counters[j]["unpaired"] += 1
                continue
            _, t_s, v_i, _ = mine
            vel = share.vel
            self.edges[j].add_sample(t_s, (v_i[0] - vel[0], v_i[1] - vel[1]))

    def _antisymmetric_edge(self, j: int, view: Share, own_now: Vec2 | None,
                            t: float) -> Vec2 | None:
        """Stage 4: ẑ_ij ← (ẑ_ij - ẑ_ji)/2, pairing the neighbour's ẑ_ji with our own ẑ_ij of the
        same tick, then brought to time t along the edge's own rotation (identical at both ends)."""
        theirs = view.zij.get(self.i, _MISSING)
        if theirs is _MISSING:
            return own_now
        entry = self._past(view.k)
        mine = entry[3].get(j) if entry is not None else None
        if mine is None and theirs is None:
            return None
        mx, my = mine if mine is not None else ZERO
        tx, ty = cast(Vec2, theirs) if theirs is not None else ZERO
        anti = (0.5 * (mx - tx), 0.5 * (my - ty))
        if self.cfg.rotation_compensation and t != view.t:
            anti = rotate(anti, self.edges[j].turn_rate * (t - view.t))
        return anti

    def _new_observer(self, omega0: float) -> KalmanCoMObserver | ThesisCoMObserver:
        cfg = self.cfg
        if cfg.observer == "kalman":
            return KalmanCoMObserver(
                omega0=omega0, j_init=cfg.j_init, meas_std=cfg.obs_meas_std,
                omega_q=cfg.obs_omega_q, param_memory_s=cfg.obs_param_memory_s,
                friction=cfg.rot_friction, period_s=cfg.obs_period_s)
        return ThesisCoMObserver(omega0=omega0, j_init=cfg.j_init, ke=cfg.observer_ke,
                                 k=cfg.observer_k)

    def _new_mass(self) -> FilteredMassRegression | DifferencedMassRegression:
        cfg = self.cfg
        if cfg.mass_method == "filtered":
            return FilteredMassRegression(tau_s=cfg.mass_filter_tau_s, friction=cfg.mass_friction,
                                          memory_s=cfg.mass_memory_s, period_s=cfg.mass_period_s)
        return DifferencedMassRegression(n_agents=self.n)
