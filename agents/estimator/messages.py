"""What goes into and comes out of one agent's estimator step.

These are the transport-free counterparts of the `meas`, `share` and `estimate` messages of
docs/design.md; the agent process and the replay engine convert them to and from the wire.

Each class writes its `__init__` out, with @dataclass(init=False) for the rest: a compiled build
(mypyc) compiles a written `__init__`, while the one @dataclass generates stays interpreted, and
a live agent builds a handful of these every tick. `tests/test_message_types.py` holds the
written signatures to the fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agents.estimator.ledger import Record
from agents.estimator.planar import Vec2


@dataclass(slots=True, init=False)
class Measurement:
    """Agent i's own data at tick k: force `f` (N) it applies and the velocity `vel` (m/s) of its
    contact point, both world frame; `tau` (N·m) a torque it applies (0 for ROSPO's turrets);
    `batch` the ticks of its batch when the rig says (it grows them under load), 0 when not."""

    k: int
    t: float
    f: Vec2
    vel: Vec2
    tau: float = 0.0
    batch: int = 0

    def __init__(self, k: int, t: float, f: Vec2, vel: Vec2, tau: float = 0.0,
                 batch: int = 0) -> None:
        self.k = k
        self.t = t
        self.f = f
        self.vel = vel
        self.tau = tau
        self.batch = batch


@dataclass(slots=True, init=False)
class Share:
    """What agent `sender` tells its neighbours after its step at tick k.

    vel:   its contact velocity at tick k (stage 1 pairs it with the receiver's own of the same tick)
    deg:   its current degree (Metropolis weights, stages 5, 7, 8)
    zij:   its raw edge estimates ẑ_(sender, j) at tick k, for stage 4's antisymmetrisation
    z:     its centroid estimate ẑ_i (stage 5)
    consensus: its dynamic-consensus states (f_x, f_y, η) per cascade stage (stages 7-8); on the
           wire stage 1 travels as `xf`, `xeta` and stage s ≥ 2 as `aux["x<s>"]`
    omega: its filtered angular-rate estimate (informative; None until known)
    ready: readiness hop count h_i = 0 until the sender's edges are ready, then
           1 + min_j h_j (capped at n): h_i ≥ r means every agent within r-1 hops is ready, so
           h_i = n says the whole graph has learnt its geometry and downstream stages can start
    flux:  consensus "balanced": its cumulative consensus flux Φ_(sender, j) toward each
           neighbour j as of tick k, stages flattened (aux["phi<j>"]); on balancing ticks only
    zflux: with `centroid_balance`: its cumulative centroid flux Φ_(sender, j) toward each
           neighbour (aux["zphi<j>"])
    aux:   states of robust consensus variants (name -> floats)
    ledger: team "ledger": the newest record of every agent the sender has heard of (its own
           included), on relay ticks only (ledger.py)
    past:  (k, v_x, v_y) of the earlier ticks of the sender's batch, oldest first (m/s): with
           batches of B ticks one share goes out per batch, that of its last tick, and stage 1
           still pairs every tick's velocity (AgentRuntime.outgoing packs them)
    """

    sender: int
    k: int
    t: float
    vel: Vec2
    deg: int
    zij: dict[int, Vec2 | None] = field(default_factory=dict)
    z: Vec2 | None = None
    consensus: tuple[tuple[float, ...], ...] = ()
    omega: float | None = None
    ready: int = 0
    aux: dict[str, tuple[float, ...]] = field(default_factory=dict)
    flux: dict[int, tuple[float, ...]] = field(default_factory=dict)
    zflux: dict[int, Vec2] = field(default_factory=dict)
    ledger: tuple[Record, ...] = ()
    past: tuple[tuple[int, float, float], ...] = ()

    def __init__(self, sender: int, k: int, t: float, vel: Vec2, deg: int,
                 zij: dict[int, Vec2 | None] | None = None, z: Vec2 | None = None,
                 consensus: tuple[tuple[float, ...], ...] = (), omega: float | None = None,
                 ready: int = 0, aux: dict[str, tuple[float, ...]] | None = None,
                 flux: dict[int, tuple[float, ...]] | None = None,
                 zflux: dict[int, Vec2] | None = None, ledger: tuple[Record, ...] = (),
                 past: tuple[tuple[int, float, float], ...] = ()) -> None:
        self.sender = sender
        self.k = k
        self.t = t
        self.vel = vel
        self.deg = deg
        self.zij = {} if zij is None else zij
        self.z = z
        self.consensus = consensus
        self.omega = omega
        self.ready = ready
        self.aux = {} if aux is None else aux
        self.flux = {} if flux is None else flux
        self.zflux = {} if zflux is None else zflux
        self.ledger = ledger
        self.past = past


@dataclass(slots=True, init=False)
class Estimate:
    """Agent i's estimates after its step at tick k; a quantity not yet estimated is None.

    omega rad/s; z = ẑ_i = p_i - p_G (m); z_c = ẑ_C = p_G - p_C (m); J kg·m²; m kg; v_c m/s;
    f_mean N; eta N·m (η̃ = n · mean η_i); d: signed edge lengths d_ij (m) per neighbour;
    phase: "kinematic" → "centroid" → "dynamic" → "complete".
    Friction of m v̇_C = f̃ - β v_C - K_c s(v_C), J ω̇ = τ_C - b ω - K_ω s(ω) (docs/friction.md),
    None until identifiable or with friction "off": viscous β N·s/m, coulomb K_c N,
    rot_viscous b N·m·s/rad, rot_coulomb K_ω N·m.
    """

    agent: int
    k: int
    t: float
    omega: float | None
    z: Vec2 | None
    z_c: Vec2 | None
    J: float | None
    m: float | None
    v_c: Vec2 | None
    f_mean: Vec2 | None
    eta: float | None
    d: dict[int, float | None]
    phase: str
    viscous: float | None = None
    coulomb: float | None = None
    rot_viscous: float | None = None
    rot_coulomb: float | None = None

    def __init__(self, agent: int, k: int, t: float, omega: float | None, z: Vec2 | None,
                 z_c: Vec2 | None, J: float | None, m: float | None, v_c: Vec2 | None,
                 f_mean: Vec2 | None, eta: float | None, d: dict[int, float | None],
                 phase: str, viscous: float | None = None, coulomb: float | None = None,
                 rot_viscous: float | None = None, rot_coulomb: float | None = None) -> None:
        self.agent = agent
        self.k = k
        self.t = t
        self.omega = omega
        self.z = z
        self.z_c = z_c
        self.J = J
        self.m = m
        self.v_c = v_c
        self.f_mean = f_mean
        self.eta = eta
        self.d = d
        self.phase = phase
        self.viscous = viscous
        self.coulomb = coulomb
        self.rot_viscous = rot_viscous
        self.rot_coulomb = rot_coulomb
