"""One agent's estimator: all 11 stages, holding only agent i's own state.

Each tick k the caller passes agent i's measurement and whatever neighbour messages have arrived
since the last tick; the step returns the message to share and the estimates. No I/O, clocks or
threads: the same object runs inside a live agent process and inside offline replay.

Time alignment. Neighbour j's share of tick k_j carries v_j(k_j); stage 1 pairs it with agent i's
own v_i(k_j) from a short history, never with a newer one. Consensus and centroid states of the
neighbours are the ones of their last share (k-1 on an ideal network). With rotation compensation,
everything that rotates with the body — neighbours' ẑ_j, edge vectors — is brought to the current
tick by the rigid rotation ω̂Δt before use, so staleness costs no lag.

Two steps, by `EstimatorConfig.team`, sharing stages 1-4, 6 and 10:
* "ledger" (default, `_step_ledger`): stage 5 from the flooded edge graph, stages 7-8 as exact
  team sums over past intervals (ledger.py), stages 9 and 11 behind the tick (lagged.py);
* "consensus" (the thesis, `_step_consensus`): stage 5 and stages 7-8 iterated once per tick with
  the neighbours' newest states (centroid.py, consensus.py), stages 9 and 11 at the tick.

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
from agents.estimator.consensus import DynamicConsensus, new_consensus
from agents.estimator.edge import EdgeEstimator
from agents.estimator.lagged import LaggedStages
from agents.estimator.ledger import Ledger, Record
from agents.estimator.mass import MassRegression, new_mass_regression
from agents.estimator.messages import Estimate, Measurement, Share
from agents.estimator.observer import CoMObserver, new_observer
from agents.estimator.omega import RatePredictor, RateTracker
from agents.estimator.planar import ZERO, Vec2, rotate
from agents.estimator.velocity import com_velocity

log = logging.getLogger(__name__)

HISTORY_TICKS = 2048  # own-velocity / edge-vector history for tick pairing (4 s at 500 Hz,
# as lagged.LAG_TICKS: a neighbour that far behind, a host working off a backlog, still pairs)
_MISSING = object()
_SHARE_ORDER = attrgetter("sender", "k")
_OMEGA_SAMPLE_SPREAD_S = 0.1  # stage 6 averages the edges sampled within this of the newest
_NO_EDGES: dict[int, Vec2 | None] = {}

# Stage 4's pass over the neighbours (team "consensus"): own raw ẑ_ij per neighbour, (W_ij, share)
# of the neighbours heard from, stage 5's terms (W_ij, ẑ_j now, ẑ_ij) and the same with the share,
# all own edges ready, the smallest hop count heard.
_NeighbourPass = tuple[dict[int, Vec2 | None], list[tuple[float, Share]],
                       list[tuple[float, Vec2, Vec2]], list[tuple[float, Vec2, Vec2, Share]],
                       bool, int]


class AgentEstimator:
    """The decentralized estimator of agent `agent_id`.

    neighbours: ids of its graph neighbours (it may lose and regain them later)
    n_agents:   n, assumed known (f̃ = n f_mean, η̃ = n mean η)
    """

    __slots__ = (
        "_first_contact",
        "_hist",
        "_neighbour_set",
        "_obs_cache",
        "_obs_queue",
        "_obs_time",
        "_observer_reported",
        "_omega_new",
        "_omega_sample_t",
        "_rot_c",
        "_rot_dt",
        "_rot_rate",
        "_rot_s",
        "_u_prev",
        "centroid_balance",
        "cfg",
        "consensus",
        "counters",
        "edges",
        "edges_ready_at",
        "i",
        "k",
        "lagged",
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
        # Stage 6: the Kalman predictor on per-edge samples (default), or the α-β tracker on their
        # mean (also the thesis's pass-through, omega_filter_hz = 0).
        self.omega_tracker: RatePredictor | RateTracker = \
            RatePredictor(config.omega_jerk_psd, config.omega_noise_floor, config.omega_models) \
            if config.omega_predictor == "kalman" and config.omega_filter_hz > 0.0 \
            else RateTracker(config.omega_filter_hz, config.omega_damping)
        self._omega_new: list[tuple[float, float]] | None = \
            [] if isinstance(self.omega_tracker, RatePredictor) else None
        self.omega_raw: float | None = None
        self._omega_sample_t: float | None = None
        self.edges_ready_at: float | None = None
        self.ready_hops = 0
        self.network_ready_at: float | None = None
        # Team "ledger": exact team sums over past intervals, stages 9 and 11 fed behind the tick.
        self.ledger: Ledger | None = None
        self.lagged: LaggedStages | None = None
        if config.team == "ledger":
            self.ledger = Ledger(agent_id, n_agents, block_ticks=config.ledger_block_ticks,
                                 window=config.ledger_window)
            self.lagged = LaggedStages(config, n_agents, self.ledger)
        # Team "consensus": the iterations' states, and stages 9 and 11 at the tick.
        self.centroid_balance = CentroidBalance() if config.centroid_balance else None
        self.consensus: DynamicConsensus | None = None
        self._rot_rate = self._rot_dt = self._rot_s = 0.0
        self._rot_c = 1.0
        self._u_prev: tuple[float, float, float] | None = None
        self._obs_queue: deque[tuple[float, float, tuple[float, float, float], float]] = deque()
        self._obs_time = 0.0
        self.observer: CoMObserver | None = None
        self.mass: MassRegression | None = None
        self._observer_reported = False
        self._obs_cache: tuple[float, Vec2 | None, float | None] = (-1.0, None, None)

    # -- graph changes (live: a neighbour crashed, froze or came back) ---------------------------
    def drop_neighbour(self, j: int) -> None:
        if j in self.neighbours:
            self.neighbours.remove(j)
            self._neighbour_set.discard(j)
            self._reset_edge_balances(j)
            self.views.pop(j, None)
            log.info("agent %d: edge to %d dropped", self.i, j)

    def add_neighbour(self, j: int) -> None:
        if j not in self.neighbours:
            self.neighbours.append(j)
            self.neighbours.sort()
            self._neighbour_set.add(j)
            self._reset_edge_balances(j)
            # The edge geometry is rigid: keep what was learnt, restart the fit segment.
            self.edges.setdefault(j, EdgeEstimator(self.cfg))
            self.counters.setdefault(j, Counter())
            log.info("agent %d: edge to %d restored", self.i, j)

    def _reset_edge_balances(self, j: int) -> None:
        if self.consensus is not None:
            self.consensus.reset_edge(j)
        if self.centroid_balance is not None:
            self.centroid_balance.reset_edge(j)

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

    def _phase(self, m: float | None, observer: CoMObserver | None) -> str:
        return ("complete" if m is not None else "dynamic" if observer is not None
                else "centroid" if self.edges_ready_at is not None else "kinematic")

    # -- shared stages: 1 (pairing by tick), 4 (antisymmetrisation), 6 (ω) ------------------------
    def _remember(self, k: int, t: float, vel: Vec2) -> None:
        # Raw edge vectors are added later in the step, once computed.
        self._hist[k % HISTORY_TICKS] = (k, t, vel, _NO_EDGES)

    def _past(self, k: int) -> tuple[int, float, Vec2, dict[int, Vec2 | None]] | None:
        entry = self._hist[k % HISTORY_TICKS]
        return entry if entry is not None and entry[0] == k else None

    def _receive(self, inbox: Sequence[Share]) -> None:
        """Stage 1 for every new neighbour message, in tick order: ż_ij = v_i - v_j (m/s) with
        the own velocity of the message's tick, into the edge's stages 2-3; a batch's share
        brings the velocities of its earlier ticks too (`Share.past`), paired first."""
        if len(inbox) > 1:
            inbox = sorted(inbox, key=_SHARE_ORDER)
        views = self.views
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
            edge = self.edges[j]
            if share.past:
                after = view.k if view is not None else -1
                for k_p, vx, vy in share.past:
                    if after < k_p < share.k:  # in order, newer than what we have: else a bad peer
                        after = k_p
                        self._pair(j, edge, k_p, vx, vy)
                    else:
                        self.counters[j]["old"] += 1
            vel = share.vel
            self._pair(j, edge, share.k, vel[0], vel[1])

    def _pair(self, j: int, edge: EdgeEstimator, k: int, vx: float, vy: float) -> None:
        """Stage 1 for neighbour j's velocity (vx, vy) m/s of tick k, if we still have ours."""
        mine = self._past(k)
        if mine is None:
            self.counters[j]["unpaired"] += 1
            return
        _, t_s, v_i, _ = mine
        edge.add_sample(t_s, (v_i[0] - vx, v_i[1] - vy))
        new = self._omega_new
        if new is not None and edge.ready and edge.omega_t == t_s and edge.omega is not None:
            new.append((t_s, edge.omega))  # stage 6's term of this very tick (fresh ω_ij)

    def _antisymmetric_edge(self, j: int, view: Share, own_now: Vec2 | None,
                            t: float) -> Vec2 | None:
        """Stage 4: ẑ_ij ← (ẑ_ij - ẑ_ji)/2 (m), pairing the neighbour's ẑ_ji with our own ẑ_ij of
        the same tick, then brought to time t along the edge's own rotation (identical at both
        ends)."""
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

    def _rate_sample(self) -> tuple[bool, float | None]:
        """Stage 6: when the edges brought a new sample, their mean ω (`omega_raw`, rad/s) into
        the tracker. Only edges sampled within _OMEGA_SAMPLE_SPREAD_S of the newest count: one
        whose samples stopped (cut, lost, far later than the others) would hold the mean at its
        old ω. Returns (new sample?, its instant). The Kalman predictor instead gets every edge's
        new sample at its own tick, oldest first: the mean dates a late edge's ω at the newest
        edge's tick, ω̇ × the difference off (mrad/s under jitter)."""
        new = self._omega_new
        if new:
            new.sort()
            for t_s, omega in new:
                self.omega_tracker.update(t_s, omega)
            new.clear()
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
        if self._omega_new is None:
            self.omega_tracker.update(sample_t, self.omega_raw)
        return True, sample_t

    # -- the step with team "ledger" (delay-tolerant, default) ------------------------------------
    def _step_ledger(self, meas: Measurement, inbox: Sequence[Share]) -> tuple[Share, Estimate]:
        """Stages 1-4 and 6 as in the consensus step (pairing by tick); stage 5 from the ledger's
        edge graph; stages 7-8 as exact team sums over past intervals, on which stages 9 and 11
        run behind the tick (lagged.py); stage 10 and the reported ẑ_C at the present
        (docs/delay-tolerance.md)."""
        cfg, ledger, lag = self.cfg, self.ledger, self.lagged
        assert ledger is not None and lag is not None
        k, t = meas.k, meas.t
        dt = t - self.t if self.t is not None else cfg.ts
        self._remember(k, t, meas.vel)
        changed = self._receive_records(ledger, inbox) if inbox else False
        # The body's turn over the tick just ended, [t - dt, t], is ω(t - dt/2) dt to O(dt³):
        # ω̂ at t would put every rotated state ω̇ dt/2 ahead (0.4 mrad/s with the default
        # excitation — the size of the rest of ω̂'s error once it is predicted over the delay).
        omega_prev = self.omega_tracker.at(t - 0.5 * dt)
        rate = omega_prev if omega_prev is not None else 0.0
        lag.turn(rate, dt)
        raw = {j: self.edges[j].z_at(t) for j in self.neighbours}  # stage 4, own ends
        self._hist[k % HISTORY_TICKS] = (k, t, meas.vel, raw)
        new_omega, sample_t = self._rate_sample()
        if new_omega and sample_t is not None and self.omega_raw is not None:
            lag.note_omega_sample(sample_t, self.omega_raw)
        omega_hat = self.omega_tracker.present(t)
        z = self._ledger_centroid(lag, rate, dt, changed)
        own = self._own_record(ledger, meas, z, raw)
        centroid_ok = self._ledger_readiness(ledger, t)
        if centroid_ok:
            lag.start_observer(t)

        # Stages 9 and 11 behind the tick, on the completed intervals; then stage 10 with what
        # they know now (v̂_C joins this tick's history entry).
        rate_now = omega_hat if omega_hat is not None else 0.0
        lag.record_tick(k, t, rate_now, None)
        self.k, self.t = k, t
        if own is not None or changed:
            lag.feed(ledger.intervals())
        z_c, J = lag.reported_com(omega_hat)
        v_c = com_velocity(meas.vel, omega_hat, z, z_c) \
            if z_c is not None and omega_hat is not None else None
        if v_c is not None:
            lag.record_tick(k, t, rate_now, v_c)
        m = lag.mass_estimate()
        beta, k_c, b, k_w = lag.friction_estimate()

        mean = lag.mean
        relay = ledger.relay() if k % cfg.ledger_relay_every == cfg.ledger_relay_every - 1 else ()
        share = Share(sender=self.i, k=k, t=t, vel=meas.vel, deg=len(self.neighbours), zij=raw,
                      z=self.z, omega=omega_hat, ready=self.ready_hops, ledger=relay)
        estimate = Estimate(
            agent=self.i, k=k, t=t, omega=omega_hat,
            z=self.z if centroid_ok else None, z_c=z_c, J=J, m=m, v_c=v_c,
            f_mean=(mean[0] / self.n, mean[1] / self.n) if mean is not None else None,
            eta=mean[2] if mean is not None and centroid_ok else None,
            d={j: self.edges[j].d for j in self.neighbours}, phase=self._phase(m, lag.observer),
            viscous=beta, coulomb=k_c, rot_viscous=b, rot_coulomb=k_w)
        return share, estimate

    def _receive_records(self, ledger: Ledger, inbox: Sequence[Share]) -> bool:
        """Stage 1 for the inbox, and the ledger records its shares relay merged into the own
        view of the team. Returns whether anything new arrived."""
        self._receive(inbox)
        changed = False
        for share in inbox:
            if share.ledger and share.sender in self._neighbour_set:
                changed = ledger.merge(share.ledger) or changed
        return changed

    def _ledger_centroid(self, lag: LaggedStages, rate: float, dt: float, changed: bool) -> Vec2:
        """Stage 5 (docs/delay-tolerance.md): the least-squares centroid offset ẑ_i (m) of the
        team's edge graph, recomputed when new records came, turned by ω̂ dt otherwise.
        Returns ẑ_i, (0, 0) while unknown."""
        if self.z is not None and rate:
            self.z = rotate(self.z, rate * dt)
        if changed or self.z is None:
            self.z = lag.centroid() or self.z
        return self.z if self.z is not None else ZERO

    def _own_record(self, ledger: Ledger, meas: Measurement, z: Vec2,
                    raw: dict[int, Vec2 | None]) -> Record | None:
        """Stages 7-8 contributions: f_i (N) and η_i = ẑ_i⊥ᵀ f_i + τ_i (N·m) into the own running
        sums; returns the own record when this tick ends a block."""
        f = meas.f
        eta_i = -z[1] * f[0] + z[0] * f[1] + meas.tau
        if self.edges_ready_at is None and self.neighbours and \
                all(self.edges[j].ready for j in self.neighbours):
            self.edges_ready_at = meas.t
        return ledger.add_own(meas.k, f, eta_i, self.edges_ready_at is not None, raw)

    def _ledger_readiness(self, ledger: Ledger, t: float) -> bool:
        """Phase gates with team "ledger": own edges ready, then every agent's (their records
        say so), then stage 5's settling time. Returns whether ẑ_i is used downstream."""
        if self.network_ready_at is None and ledger.team_ready:
            self.network_ready_at = t
        ready_at = self.network_ready_at
        self.ready_hops = self.n if ready_at is not None else \
            (1 if self.edges_ready_at is not None else 0)
        return ready_at is not None and t - ready_at >= self.cfg.centroid_settle_s

    # -- the step with team "consensus" (the thesis's iterations) ---------------------------------
    def _step_consensus(self, meas: Measurement, inbox: Sequence[Share]) -> tuple[Share, Estimate]:
        """Stages 1-11 with one iteration per tick of stage 5 (centroid) and stages 7-8 (dynamic
        consensus) on the neighbours' newest states; exact only on an instantaneous network."""
        k, t = meas.k, meas.t
        dt = t - self.t if self.t is not None else self.cfg.ts
        self._remember(k, t, meas.vel)
        if inbox:
            self._receive(inbox)
        self._set_rotation(t, dt)
        raw, heard, terms, terms_views, all_ready, hops = self._neighbour_pass(k, t)
        self._hist[k % HISTORY_TICKS] = (k, t, meas.vel, raw)
        z = self._centroid_iteration(k, t, dt, terms, terms_views, all_ready)
        new_omega, sample_t = self._rate_sample()
        omega_hat = self.omega_tracker.present(t)
        cons = self._consensus_iteration(k, meas, z, heard)
        mean = cons.value
        n = self.n
        f_total = (n * mean[0], n * mean[1])
        eta_total = n * mean[2]
        centroid_ok = self._hop_readiness(t, all_ready, hops)
        z_c, J = self._observer_at_tick(t, dt, omega_hat, new_omega, sample_t,
                                        (f_total[0], f_total[1], eta_total), centroid_ok)
        v_c = com_velocity(meas.vel, omega_hat, z, z_c) \
            if z_c is not None and omega_hat is not None else None  # stage 10
        m = self._mass_at_tick(v_c, f_total, dt)
        frac = self.cfg.friction_report_frac
        b, k_w = self.observer.rot_friction(frac) \
            if self.observer is not None and self._observer_reported else (None, None)
        beta, k_c = self.mass.lin_friction(frac) \
            if self.mass is not None and m is not None else (None, None)
        self.k, self.t = k, t
        share = Share(sender=self.i, k=k, t=t, vel=meas.vel, deg=len(self.neighbours), zij=raw,
                      z=self.z, consensus=cons.states(), omega=omega_hat, ready=self.ready_hops,
                      flux=cons.shared_flux(self.neighbours, k), zflux=self._centroid_flux(k))
        estimate = Estimate(
            agent=self.i, k=k, t=t, omega=omega_hat,
            z=self.z if centroid_ok else None, z_c=z_c, J=J, m=m, v_c=v_c,
            f_mean=(mean[0], mean[1]), eta=eta_total if centroid_ok else None,
            d={j: self.edges[j].d for j in self.neighbours}, phase=self._phase(m, self.observer),
            viscous=beta, coulomb=k_c, rot_viscous=b, rot_coulomb=k_w)
        return share, estimate

    def _set_rotation(self, t: float, dt: float) -> None:
        """The rigid rotation that brings past states to this tick: ω̂(t) (rad/s; 0 without
        rotation compensation or before stage 6 has a sample) and its cos/sin over one tick of
        dt (s), the age of nearly everything brought forward."""
        omega_prev = self.omega_tracker.at(t)
        rate = omega_prev if (self.cfg.rotation_compensation and omega_prev is not None) else 0.0
        self._rot_rate, self._rot_dt = rate, dt
        self._rot_c, self._rot_s = (math.cos(rate * dt), math.sin(rate * dt)) if rate else (1.0, 0.0)

    def _turned(self, v: Vec2, age: float) -> Vec2:
        """v brought forward by the rigid rotation ω̂·age (age in s)."""
        if age == self._rot_dt:
            c, s = self._rot_c, self._rot_s
        else:
            c, s = math.cos(self._rot_rate * age), math.sin(self._rot_rate * age)
        return (c * v[0] - s * v[1], s * v[0] + c * v[1])

    def _neighbour_pass(self, k: int, t: float) -> _NeighbourPass:
        """One pass over the neighbours: stage 4 (own raw ẑ_ij and the antisymmetric edge vector,
        m), the Metropolis weights W_ij = 1/(1 + max(d_i, d_j)) of stages 5 and 7-8, stage 5's
        terms with ẑ_j brought to this tick, and the readiness hop count (Share.ready)."""
        deg = len(self.neighbours)
        raw: dict[int, Vec2 | None] = {}
        heard: list[tuple[float, Share]] = []
        terms: list[tuple[float, Vec2, Vec2]] = []
        terms_views: list[tuple[float, Vec2, Vec2, Share]] = []
        all_ready = deg > 0
        hops = self.n
        rotating = bool(self._rot_rate)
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
                zj = self._turned(view.z, t - view.t) if rotating else view.z
                terms.append((w, zj, e))
                terms_views.append((w, zj, e, view))
        return raw, heard, terms, terms_views, all_ready, hops

    def _centroid_iteration(self, k: int, t: float, dt: float,
                            terms: list[tuple[float, Vec2, Vec2]],
                            terms_views: list[tuple[float, Vec2, Vec2, Share]],
                            all_ready: bool) -> Vec2:
        """Stage 5 (Aragues et al., centroid.py): ẑ_i ← W_ii ẑ_i + Σ_j W_ij (ẑ_j + ẑ_ij) (m), every
        state brought to this tick by the rigid rotation, then each edge's flux balanced
        (`centroid_balance`). A late joiner (restarted while the others ran) starts from a
        neighbour's state and the edge between them, ẑ_i = ẑ_j + ẑ_ij, instead of 0: Σ ẑ stays
        ≈ 0. Returns ẑ_i, (0, 0) while unknown."""
        if self.z is not None:
            own = self._turned(self.z, dt) if self._rot_rate else self.z
            self.z = centroid_step(own, terms)
            if self.centroid_balance is not None:
                self.z = self._balanced_centroid(self.centroid_balance, k, t, self.z, own,
                                                 terms_views)
        elif all_ready and terms:
            _, zj, e = terms[0]
            self.z = (zj[0] + e[0], zj[1] + e[1])
            log.info("agent %d joined a running network: ẑ_i taken from a neighbour", self.i)
        return self.z if self.z is not None else ZERO

    def _balanced_centroid(self, bal: CentroidBalance, k: int, t: float, z: Vec2, own: Vec2,
                           terms_views: list[tuple[float, Vec2, Vec2, Share]]) -> Vec2:
        """Stage 5's flux balance (centroid.py): accumulate each edge's flux
        φ_ij = W_ij (ẑ_j + ẑ_ij - ẑ_i) (m) and add to ẑ_i the repairs of the mismatches the
        neighbours' reported totals reveal."""
        rate = self._rot_rate
        bal.turn(rate * self._rot_dt)
        zx, zy = z
        for w, zj, e, view in terms_views:
            j = view.sender
            bal.add_flux(j, (w * (zj[0] + e[0] - own[0]), w * (zj[1] + e[1] - own[1])), k)
            if view.zflux:
                repair = bal.correction(j, view.zflux.get(self.i), view.k, rate, t - view.t)
                if repair is not None:
                    zx, zy = zx + repair[0], zy + repair[1]
        return (zx, zy)

    def _centroid_flux(self, k: int) -> dict[int, Vec2]:
        """Stage 5's cumulative edge fluxes to share at tick k (Share.zflux; balancing ticks)."""
        zflux: dict[int, Vec2] = {}
        if self.centroid_balance is not None:
            for j in self.neighbours:
                zphi = self.centroid_balance.flux(j, k)
                if zphi is not None:
                    zflux[j] = zphi
        return zflux

    def _consensus_iteration(self, k: int, meas: Measurement, z: Vec2,
                             heard: list[tuple[float, Share]]) -> DynamicConsensus:
        """Stages 7-8 (consensus.py): one dynamic average consensus iteration on
        r_i = (f_x N, f_y N, η_i N·m), η_i = ẑ_i⊥ᵀ f_i + τ_i; it starts at r_i on the first tick."""
        f = meas.f
        r: tuple[float, ...] = (f[0], f[1], -z[1] * f[0] + z[0] * f[1] + meas.tau)
        cons = self.consensus
        if cons is None:
            cons = self.consensus = new_consensus(self.cfg, r)
        else:
            cons.step(k, r, [(view.sender, w, view.consensus,
                              view.flux.get(self.i) if view.flux else None, view.k)
                             for w, view in heard])
        return cons

    def _hop_readiness(self, t: float, all_ready: bool, hops: int) -> bool:
        """Phase gates with team "consensus": own edges ready, then every agent's (the hop count
        h_i = 1 + min_j h_j reaches n, see Share.ready), then stage 5's settling time. Returns
        whether ẑ_i is used downstream."""
        n = self.n
        if self.edges_ready_at is None and all_ready:
            self.edges_ready_at = t
        self.ready_hops = 0 if self.edges_ready_at is None else min(n, 1 + hops)
        if self.network_ready_at is None and self.ready_hops >= n:
            self.network_ready_at = t
        return self.network_ready_at is not None and \
            t - self.network_ready_at >= self.cfg.centroid_settle_s

    def _observer_at_tick(self, t: float, dt: float, omega_hat: float | None, new_omega: bool,
                          sample_t: float | None, u: tuple[float, float, float],
                          centroid_ok: bool) -> tuple[Vec2 | None, float | None]:
        """Stage 9 with team "consensus" (observer.py): started once ẑ_i has settled; the interval
        [t_(k-1), t_k] is queued with the previous tick's inputs u = (f̃x N, f̃y N, η̃ N·m) held
        over it and run on the clock of the ω samples (`_advance_observer`). Returns (ẑ_C m,
        Ĵ kg·m²) once reported, ẑ_C brought from the observer's instant to this tick."""
        cfg = self.cfg
        if centroid_ok and self.observer is None and omega_hat is not None:
            self.observer = new_observer(cfg, omega_hat)
            self._obs_time = self.t if self.t is not None else t
        obs = self.observer
        if obs is not None and omega_hat is not None:
            if self._u_prev is not None and self.t is not None:
                self._obs_queue.append((self.t, dt, self._u_prev, omega_hat))
            self._advance_observer(obs, new_omega, sample_t)
            if not self._observer_reported and obs.elapsed >= cfg.observer_min_s and \
                    obs.inertia_rel_std < cfg.observer_report_std:
                self._observer_reported = True
        self._u_prev = u
        if obs is None or not self._observer_reported:
            return None, None
        if self._obs_cache[0] != obs.elapsed:  # the observer moves once per block
            self._obs_cache = (obs.elapsed, obs.z_c, obs.inertia)
        _, z_c, J = self._obs_cache
        behind = t - self._obs_time + obs.pending_s
        if z_c is not None and behind and omega_hat is not None:
            z_c = rotate(z_c, omega_hat * behind)
        return z_c, J

    def _advance_observer(self, obs: CoMObserver, new_omega: bool,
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

    def _mass_at_tick(self, v_c: Vec2 | None, f_total: Vec2, dt: float) -> float | None:
        """Stage 11 with team "consensus" (mass.py): the regression of m v̇_C = f̃ fed this tick's
        v̂_C (m/s) and f̃ (N); m̂ (kg) once it has run mass_min_s."""
        if v_c is None:
            return None
        if self.mass is None:
            self.mass = new_mass_regression(self.cfg, self.n)
        self.mass.update(v_c, f_total, dt)
        return self.mass.mass if self.mass.elapsed >= self.cfg.mass_min_s else None
