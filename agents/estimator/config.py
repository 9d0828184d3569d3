"""Every gain and threshold of the estimator, with what it trades, and the two presets.

`default` is tuned for accuracy (see README, "What buys the accuracy"); `thesis` reproduces the
choices of the thesis (differenced mass regression, RLS on direction increments, complementary-filter
sign tracking, fixed observer gains, no rotation compensation, the consensus iterations) — except its
z_C recovery error, which stays fixed (docs/algorithm.md, stage 9).

Every field is used by a preset or a command-line choice, except the two experiments kept for
comparison, grouped at the end of the docstring ("Experimental").
"""

from __future__ import annotations

import copyreg
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

WINDOW_MESSAGES = 16
"""With batches, the ledger window covers at least this many messages (`EstimatorConfig.for_batch`)."""
MAX_LEDGER_WINDOW = 32
"""... and at most this many blocks: a record of every agent must fit one share's payload."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator parameters. Units: s, m, rad, kg unless stated.

    General
      ts                 sampling time (2 ms = 500 Hz). Only used when a tick's time is missing.
      zdot_min           Th1 (thesis §4, stage 2): below this ‖ż_ij‖ (m/s) the edge direction is
                         undefined and is frozen. Higher rejects more noise but loses slow rotations.
      d_max              |d_ij| saturation (thesis: 30 m).

    Stage 3: edge length d_ij (`edge_method`)
      "arc"     (default) the edge direction's unwrapped angle φ against the arc length
                s = ∫‖ż‖dt is a straight line of slope ω/‖ż‖ = -1/d_ij; fitted by least squares per
                constant-sign segment. Both axes are integrals, so the noise is not differentiated.
      "thesis"  RLS on y(t) - y(t-1) = (Ts/d) ż(t-1) per component (thesis eqs. 4.3-4.4).
      d_min_samples      samples before an edge estimate is used at all.
      d_se_tol           "arc": an edge is ready when the standard error of |d| falls below this.
                         Smaller waits longer for a better length.
      d_steady_tol,      "thesis": the edge is ready when |d(t) - d(t-1)| < d_steady_tol for
      d_steady_samples   d_steady_samples consecutive samples (thesis: 0.002 m, 10 000 samples).
      segment_gap_s      "arc": a gap in the samples longer than this starts a new fit segment.
      direction_tau_s    "arc": time constant of the edge-direction smoother (a complementary filter
                         that predicts the turn from ‖ż‖/d and corrects with the measured direction).
                         Longer: less noise in ẑ_ij, slower recovery from a wrong d.

    Stage 3b: sign of d_ij (`sign_method`)
      "rate"    (default) sign(ω) is the sense in which the edge direction turns: the fit slope's sign
                within a segment; a flip is declared when the low-passed turn rate (time constant
                sign_tau_s) exceeds sign_rate_min (rad/s) with the opposite sign.
      "complementary"  the thesis's two complementary filters ŷ' = ±ż/|d| + kp (y - ŷ) (eq. 4.6);
                the sign whose filter tracks y better (errors low-passed with sign_tau_s) wins.
      complementary_kp   kp of eq. 4.6 (1/s).

    Stage 5: centroid
      rotation_compensation  rotate neighbours' centroid states and edge vectors to the current tick
                         with the rigid-body rotation ω̂·Δt. Without it the estimate lags the rotating
                         geometry by a few ticks (mm at 1 rad/s, much more on sparse graphs).
      centroid_balance   share each edge's cumulative centroid flux and repair the mismatch between
                         its two ends (centroid.py), keeping Σ ẑ_i = 0 under lost and late messages
                         as "balanced" consensus does for stages 7-8. No effect on an ideal network.
      centroid_settle_s  time after the agent's edges are ready before ẑ_i is used downstream.

    Stage 6: angular rate
      omega_filter_hz    natural frequency of the α-β tracking filter on the averaged per-edge ω
                         (0: no filter, as the thesis). Lower: less noise, more lag when ω̈ ≠ 0.
      omega_damping      its damping ratio.
      omega_predictor    "kalman" (default): every per-edge sample, at its own tick, into Kalman
                         filters on (ω, ω̇, ω̈) with the samples' noise learnt from them, each
                         predicting ω at the present over the samples' age — on a late network the
                         newest sample is one delay old; the one whose past predictions the exact
                         samples bear out best is reported (omega.py `RatePredictor`,
                         docs/delay-tolerance.md). "alpha-beta": the α-β tracker above on the
                         edges' mean. omega_filter_hz = 0 passes the mean through either way.
      omega_jerk_psd     "kalman": spectral density q of the white jerk ω⃛ ((rad/s³)²/s) of the
                         smoothest filter; the others have 10, 100, … times it. Larger q: sharper
                         prediction, more noise; smaller: lag where ω̈ changes.
      omega_models       "kalman": how many filters (q spans omega_jerk_psd × 10^(models-1)).
      omega_noise_floor  "kalman": the least measurement noise std (rad/s) the filters assume.

    Stage 9: observer of z_C and J (`observer`)
      "kalman"  (default) the thesis's observer structure (eq. 5.10) on the linear time-varying model
                in ξ = (z_C/J, ω, 1/J), with its correction gains computed each tick by a Kalman filter
                instead of fixed: fast where the excitation is rich, quiet under noise, and the same
                for any load size.
      "thesis"  eq. 5.10 with fixed gains k_e (observer_ke) and k (observer_k), backward Euler.
      obs_meas_std       "kalman": assumed noise of the per-edge ω measurement (rad/s). Larger: slower,
                         smoother.
      obs_omega_q        "kalman": process noise on ω̇ ((rad/s²)²/Hz), covers input errors.
      obs_period_s       "kalman": block length of the filter (inputs and ω measurements averaged
                         over it; 40 ms); the estimates move on a scale of seconds.
      j_init             initial guess of J (kg·m²), only sets where ξ̂4 starts.
      observer_min_s     observer run time before z_C and J are reported.
      observer_report_std  "kalman": and not before the filter's relative std of Ĵ is below this
                         (stage 10 and 11 start then, so they do not learn from a wrong ẑ_C).

    Stage 11: mass (`mass_method`)
      "filtered"  (default) m (v_C(k+1) - v_C(k)) = Ts f̃(k) passed through the same low-pass filter
                  (time constant mass_filter_tau_s) on both sides, then least squares for 1/m with
                  the noise on the velocity side only: nothing is differentiated.
      "differenced"  the thesis's v_C(t) = θ1 v_C(t-1) + θ2 f_mean(t-1), RLS (eqs. 5.16-5.17).
      mass_period_s  block length of the regression (sums over a block are exact).
      mass_min_s     regression time before m is reported.

    Stages 9 and 11: friction of the load (`friction`, docs/friction.md)
      "on"      (default) m v̇_C = f̃ - β v_C - K_c s(v_C), J ω̇ = τ_C - b ω - K_ω s(ω): stage 9's
                Kalman observer gets the states b/J, K_ω/J, stage 11 the unknowns β/m, K_c/m; the
                estimates of β, K_c, b, K_ω are reported once identifiable. On a frictionless load
                they converge to 0 and cost nothing measurable (README's accuracy table).
      "off"     the frictionless model of the thesis (and of this estimator before issue 14).
      friction_v_smooth  v_s (m/s) of the smooth sign s(v) = tanh(‖v‖/v_s) v/‖v‖.
      friction_w_smooth  ω_s (rad/s) of s(ω) = tanh(ω/ω_s).
      friction_report_frac  a friction coefficient is reported once its standard deviation times
                         the rms speed (viscous) or times 1 (Coulomb) is at most this fraction of
                         the rms applied force (torque about C): below, the motion has not told
                         the terms apart and the coefficient is None.

    Stages 5, 7-8: team quantities (`team`)
      "ledger"   (default) every agent floods its running sums of (f_i, η_i) and its edge vectors
                 at block boundaries (ledger.py): f̃, η̃ are exact team sums over past intervals and
                 ẑ_i the least-squares positions of the whole edge graph, whatever the delay, loss
                 or partition; stages 9 and 11 run on those intervals, behind the tick, and their
                 results are carried to the present (docs/delay-tolerance.md).
      "consensus"  the thesis's iterations (stage 5 centroid, stages 7-8 dynamic consensus below),
                 one per tick with the neighbours' newest states: exact only on an instantaneous
                 network.
      ledger_block_ticks   ticks per block of running sums (20 ms at 500 Hz).
      ledger_window      blocks of running sums in each record: a block survives the loss of
                         2·window - 1 consecutive relays on a hop.
      ledger_relay_every ticks between relays of the ledger (every share otherwise has none).
      ledger_max_gap     intervals longer than this many blocks (a partition) are not fed to the
                         observer and the mass regression, which restart their rate and filter
                         states after it instead.

    Stages 7-8: consensus (`consensus`, with team "consensus")
      "first-order"  Zhu & Martínez's dynamic average consensus (thesis §5).
      "balanced"     the cascade above, made conservative under lost and late messages: each
                     edge's cumulative flux is shared and half the mismatch between its two
                     ends is removed at each end (consensus.py). Identical to "first-order" on an
                     ideal network.
      consensus_order  stages in cascade (1 = the thesis). Each stage divides
                     the tracking error of a changing average by roughly (1 - λ₂(W))/(ω Ts), at the
                     price of one more value per message; 2 brings f̃ and η̃ from ~1 % to ~0.01 %
                     on line4.

    Experimental: no preset uses these; each is one switch, off by default, kept for comparison
    (the command line's `--consensus pi`; tests/test_estimator_stages.py for the friction terms)
      consensus "pi" Freeman et al.'s proportional-integral estimator with input feed-forward, with
                     its gains fixed (consensus.py): a lost message leaves a transient instead of
                     a permanent offset; slower to settle disagreements. For experiments under
                     loss, with team "consensus".
      mass_friction  "none" (off) | "viscous" | "coulomb": with mass_method "filtered", the extra
                     unknowns β_v/m and K/m of m v̇_C = f̃ + β_v v_C - K v_C/‖v_C‖ (docs/algorithm.md,
                     friction).
    """

    ts: float = 0.002
    zdot_min: float = math.sqrt(0.002)
    d_max: float = 30.0

    edge_method: str = "arc"
    d_min_samples: int = 250
    d_se_tol: float = 0.5e-3
    d_steady_tol: float = 0.002
    d_steady_samples: int = 10_000
    segment_gap_s: float = 0.25
    direction_tau_s: float = 0.2

    sign_method: str = "rate"
    sign_tau_s: float = 0.2
    sign_rate_min: float = 0.05
    complementary_kp: float = 5.0

    rotation_compensation: bool = True
    centroid_balance: bool = True
    centroid_settle_s: float = 1.0

    omega_filter_hz: float = 5.0
    omega_damping: float = 0.8
    omega_predictor: str = "kalman"
    omega_jerk_psd: float = 0.03
    omega_models: int = 4
    omega_noise_floor: float = 1e-4

    observer: str = "kalman"
    observer_ke: float = 1.0
    observer_k: float = 15.0
    obs_meas_std: float = 0.01
    obs_omega_q: float = 1e-5
    obs_period_s: float = 0.04
    j_init: float = 1.0
    observer_min_s: float = 3.0
    observer_report_std: float = 0.02

    mass_method: str = "filtered"
    mass_filter_tau_s: float = 1.0
    mass_period_s: float = 0.02
    mass_min_s: float = 3.0

    team: str = "ledger"
    ledger_block_ticks: int = 10
    ledger_window: int = 4
    ledger_relay_every: int = 5
    ledger_max_gap: int = 8

    consensus: str = "balanced"
    consensus_order: int = 2

    mass_friction: str = "none"

    friction: str = "on"
    friction_v_smooth: float = 0.005
    friction_w_smooth: float = 0.01
    friction_report_frac: float = 0.05

    def __post_init__(self) -> None:
        choices = {
            "edge_method": ("arc", "thesis"),
            "sign_method": ("rate", "complementary"),
            "omega_predictor": ("kalman", "alpha-beta"),
            "observer": ("kalman", "thesis"),
            "mass_method": ("filtered", "differenced"),
            "mass_friction": ("none", "viscous", "coulomb"),
            "consensus": ("first-order", "balanced", "pi"),
            "team": ("ledger", "consensus"),
            "friction": ("on", "off"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"estimator {name} must be one of {allowed}, "
                                 f"got {getattr(self, name)!r}")
        if not 1 <= self.consensus_order <= 6:
            raise ValueError("estimator consensus_order must be between 1 and 6")
        if self.ledger_block_ticks < 1 or self.ledger_window < 1 or self.ledger_relay_every < 1:
            raise ValueError("estimator ledger block, window and relay period must be at least 1")
        if self.omega_models < 1 or self.omega_jerk_psd <= 0 or self.omega_noise_floor <= 0:
            raise ValueError("estimator omega_models must be at least 1, omega_jerk_psd and "
                             "omega_noise_floor positive")
        if self.ts <= 0:
            raise ValueError("estimator ts must be positive")
        if self.friction_v_smooth <= 0 or self.friction_w_smooth <= 0:
            raise ValueError("estimator friction_v_smooth and friction_w_smooth must be positive")

    def with_rate(self, rate_hz: float) -> EstimatorConfig:
        return replace(self, ts=1.0 / rate_hz)

    def for_batch(self, batch_ticks: int) -> EstimatorConfig:
        """The configuration for messages of `batch_ticks` ticks (`AgentRuntime`): the ledger
        window grows to cover `WINDOW_MESSAGES` messages, ⌈WINDOW_MESSAGES·B / block_ticks⌉
        blocks (at most `MAX_LEDGER_WINDOW`). With batches, one share per batch carries a relay
        (`AgentRuntime.outgoing`), and a burst of L lost messages lasts L batches: the default 4
        blocks (8 relays without batches) are 5 messages at B = 8. Offline, the noise-free line4
        of benchmarks/delay_tolerance.py under bursts (20 ms, p 0.05, r 0.3) had ẑ_C 53 mm off
        with 4 blocks at B = 8 and 6.5 mm with these 13 (at B = 4: 7.4 mm with 4, 2.7 mm with 7);
        line:8 at 100 ± 20 ms and 30 % loss, B = 8: 27 mm with 4 blocks, 0.56 mm with 13."""
        if batch_ticks <= 1 or self.team != "ledger":
            return self
        blocks = -(-WINDOW_MESSAGES * batch_ticks // self.ledger_block_ticks)
        window = min(max(self.ledger_window, blocks), MAX_LEDGER_WINDOW)
        return replace(self, ledger_window=window) if window != self.ledger_window else self

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _reduce_frozen(obj: Any) -> tuple[Any, tuple[Any, ...]]:
    """Pickle/copy a frozen dataclass through its constructor (compiled with mypyc, these classes
    have no __dict__ and the default reduction's setattr hits the frozen guard)."""
    return type(obj), tuple(getattr(obj, f.name) for f in fields(obj))


copyreg.pickle(EstimatorConfig, _reduce_frozen)

DEFAULT = EstimatorConfig()

THESIS = EstimatorConfig(
    edge_method="thesis",
    sign_method="complementary",
    rotation_compensation=False,
    omega_filter_hz=0.0,
    observer="thesis",
    mass_method="differenced",
    team="consensus",
    consensus="first-order",
    consensus_order=1,
    centroid_balance=False,
    friction="off",
)

PRESETS: dict[str, EstimatorConfig] = {"default": DEFAULT, "thesis": THESIS}


def preset(name: str) -> EstimatorConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown estimator preset {name!r}: use one of {sorted(PRESETS)}") from None
