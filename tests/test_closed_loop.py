"""The closed loop: controller phases and safety, the rig's blending, and whole runs offline on the
simulated rig against its exact truth (the live counterpart: tests/test_live_control.py)."""

from __future__ import annotations

import math
import random
from itertools import pairwise

import pytest

from agents.control.controller import (
    BLEND,
    CONTROL,
    LEARNING,
    AgentController,
    ControllerOptions,
    readiness_hops,
)
from agents.control.law import LoadEstimate
from agents.control.trajectory import parse_trajectory
from agents.estimator import preset
from agents.runtime.closed_loop import run_closed_loop
from agents.runtime.control_link import ControlOptions
from agents.runtime.replay import replay
from agents.runtime.simulate import simulate_load
from hardware.backend import ForceCommand
from hardware.forces import K_W, SPEED_LIMITS_HZ
from hardware.sim.load import LoadParams
from hardware.sim.rig import SimRig
from topologies import load_topology
from transport.fault_spec import faults_from_cli
from transport.faults import FaultPlan

CIRCLE = "circle:0.4:31.4:0.4"  # |v^d| = 8 cm/s while turning at 0.4 rad/s


def _estimate(v=(0.0, 0.0), omega=0.0) -> LoadEstimate:
    return LoadEstimate(m=5.0, J=0.6, v_c=v, omega=omega, z_i=(0.3, 0.1), z_c=(0.05, -0.02),
                        spread=0.4, n=4)


# --- the controller alone ----------------------------------------------------------------------

def test_readiness_hops_count_complete_agents_outward():
    assert readiness_hops(False, [4, 4], 4) == 0
    assert readiness_hops(True, [None, 3], 4) == 1  # a neighbour not heard from counts 0
    assert readiness_hops(True, [2, 3], 4) == 3
    assert readiness_hops(True, [4, 4], 4) == 4  # capped at n
    assert readiness_hops(True, [], 4) == 4  # no neighbours: only itself to wait for


def test_learning_blend_control_and_a_bounded_force_rate():
    opts = ControllerOptions(blend_s=1.0, max_force_rate=5.0)
    c = AgentController(1, 4, parse_trajectory("spin:0.5"), opts)
    dt = 0.002
    # Incomplete, or complete but the team not: learning, weight 0, no force.
    assert c.step(0.0, None, None, [4]).mode == LEARNING
    cmd = c.step(dt, _estimate(), dt, [2])
    assert (cmd.mode, cmd.weight, cmd.f) == (LEARNING, 0.0, (0.0, 0.0))
    weights, forces, modes = [], [], set()
    t = 2 * dt
    for _ in range(1000):
        cmd = c.step(t, _estimate(omega=0.1), t, [4])
        weights.append(cmd.weight)
        forces.append(cmd.f)
        modes.add(cmd.mode)
        t += dt
    assert c.switched_at == pytest.approx(2 * dt)
    assert weights[0] == 0.0 and weights[-1] == 1.0
    assert all(b >= a for a, b in pairwise(weights))  # the blend only goes one way
    assert modes == {BLEND, CONTROL} and c.mode == CONTROL
    # After the first command of the blend the force moves at most max_force_rate × dt a tick.
    steps = [math.dist(a, b) for a, b in pairwise(forces)]
    assert max(steps) <= 5.0 * dt * (1 + 1e-9)
    assert any(s > 0 for s in steps)


def test_a_stale_or_missing_estimate_zeroes_the_command_at_once():
    c = AgentController(2, 3, parse_trajectory("spin:1.0"), ControllerOptions(blend_s=0.01))
    t = 0.0
    for _ in range(100):
        cmd = c.step(t, _estimate(), t, [3, 3])
        t += 0.002
    assert cmd.mode == CONTROL and cmd.f != (0.0, 0.0)
    stale = c.step(t, _estimate(), t - 0.5, [3, 3])  # an estimate 0.5 s old
    assert stale.f == (0.0, 0.0) and stale.weight == 1.0
    gone = c.step(t + 0.002, None, None, [3, 3])
    assert gone.f == (0.0, 0.0)
    assert c.stale_ticks == 2
    # Back: the force ramps up from 0 at the rate limit, no step to the law's value.
    back = c.step(t + 0.004, _estimate(), t + 0.004, [3, 3])
    assert math.hypot(*back.f) <= c.options.max_force_rate * 0.002 * (1 + 1e-9)


def test_controller_options_refuse_nonsense():
    for bad in ({"blend_s": 0.0}, {"max_force_rate": -1.0}, {"stale_s": math.nan},
                {"k_vi": -0.1}):
        with pytest.raises(ValueError):
            ControllerOptions(**bad)


# --- the rig's side -----------------------------------------------------------------------------

def test_sim_rig_blends_commands_with_its_excitation_by_weight():
    agents = (1, 2, 3, 4)
    exc_rig, rig = SimRig(agents), SimRig(agents)
    for k in range(50):  # the same open-loop start: the same state
        exc_rig.advance(k, k / 500)
        rig.advance(k, k / 500)
    excitation = exc_rig.advance(50, 0.1).meas
    mixed = rig.advance(50, 0.1, {1: ForceCommand((1.0, 2.0), 0.0),
                                  2: ForceCommand((1.0, 2.0), 0.5),
                                  3: (1.0, 2.0), 4: ForceCommand((math.nan, 0.0), 1.0)}).meas
    assert mixed[1].f == pytest.approx(excitation[1].f)
    assert mixed[2].f == pytest.approx(tuple(0.5 * a + 0.5 * b
                                             for a, b in zip((1.0, 2.0), excitation[2].f)))
    assert mixed[3].f == pytest.approx((1.0, 2.0))
    assert mixed[4].f == (0.0, 0.0)  # refused, counted
    assert rig.rejected["bad command"] == 1


def test_rospo_sim_allocation_keeps_every_turret_within_its_limits():
    """Forces far beyond a turret's 5.3 N, with a net force and torque the team can deliver:
    the rig's allocation spreads them (internal forces) instead of clipping one turret."""
    agents = (1, 2, 3, 4)
    rig = SimRig(agents, "rospo")
    f_max = K_W * SPEED_LIMITS_HZ[1] ** 2
    rig.advance(0, 0.0, {a: (0.0, 0.0) for a in agents})
    asked = {1: (7.0, 0.0), 2: (-3.0, 0.0), 3: (0.0, 0.0), 4: (0.0, 0.0)}
    sums = [0.0, 0.0]
    for k in range(1, 400):
        tick = rig.advance(k, k / 500, asked)
        for m in tick.meas.values():
            assert math.hypot(*m.f) <= f_max * 1.001
        if k >= 150:  # the rotors have spun up
            for c in (0, 1):
                sums[c] += sum(m.f[c] for m in tick.meas.values())
    # Delivered (up to the measured yaw), on average: the platform spins up to 1.4 rad/s under
    # this torque, and a turret kept just above its minimum thrust swings its direction faster
    # than its servo's 5 rad/s where its force passes near the minimum (0.7 N off at the end).
    net = [x / 250 for x in sums]
    assert net == pytest.approx([4.0, 0.0], abs=0.3)
    assert rig.limit_counts["allocation"] == 0


def test_rospo_sim_keeps_small_wandering_commands_clear_of_the_idle():
    """The circle's case on the ROSPO profile: commands of a few tenths of a newton whose
    directions wander (the law on noisy estimates). The rig's allocation lifts every turret
    above its minimum thrust with internal forces on a fixed side of its servo, so no turret
    idles (no min_thrust limit), no rotor reverses once running, and the team still delivers
    the net force asked for."""
    agents = (1, 2, 3, 4)
    rig = SimRig(agents, "rospo", seed=4)
    rng = random.Random(8)
    signs: dict[int, set[float]] = {i: set() for i in range(4)}
    net_err = []
    phase = {a: rng.uniform(0.0, 2.0 * math.pi) for a in agents}
    rate = {a: rng.uniform(1.0, 3.0) for a in agents}  # rad/s: each direction turns round
    for k in range(1500):
        t = k / 500
        asked = {a: (0.12 * math.cos(rate[a] * t + phase[a]), 0.08 * math.sin(rate[a] * t + phase[a]))
                 for a in agents}
        tick = rig.advance(k, t, asked)
        if k >= 250:  # the rotors have spun up
            for i, w in enumerate(rig.physics.rotor_hz):
                signs[i].add(math.copysign(1.0, w))
            want = [sum(f[c] for f in asked.values()) for c in (0, 1)]
            got = [sum(m.f[c] for m in tick.meas.values()) for c in (0, 1)]
            net_err.append(math.hypot(want[0] - got[0], want[1] - got[1]))
    assert rig.limit_counts["min_thrust"] == 0
    assert rig.limit_counts["allocation"] == 0
    assert all(len(s) == 1 for s in signs.values()), signs
    # what is left is the rotors' lag (τ = 50 ms) and the motor data's sampling (100 Hz), not
    # the idle's surplus (up to 0.17 N a turret: 0.12 N on average without the lift, 0.01 with)
    assert sum(net_err) / len(net_err) < 0.03


# --- whole runs, offline -----------------------------------------------------------------------

def test_contact_spread_from_the_ledger_matches_the_truth():
    topo = load_topology("ring:5")
    params = LoadParams.random(7, 5)
    run = simulate_load(params, topo.agents, duration_s=12.0, rate_hz=500.0)
    result = replay(run.ticks, topo, preset("default").with_rate(500.0))
    truth = sum(z[0] ** 2 + z[1] ** 2 for z in run.truths[-1].z)
    for est in result.estimators.values():
        assert est.lagged is not None
        assert est.lagged.contact_spread() == pytest.approx(truth, rel=1e-4)


@pytest.fixture(scope="module")
def circle_runs():
    topo = load_topology("line4")
    cfg = preset("default").with_rate(500.0)
    out = {}
    for oracle in (False, True):
        out[oracle] = run_closed_loop(topo, cfg, ControlOptions(trajectory=CIRCLE, oracle=oracle),
                                      duration_s=28.0, window_s=10.0)
    return out


def test_line4_tracks_a_circle_on_its_own_estimates(circle_runs):
    r = circle_runs[False]
    tr = r.tracking
    switched = list(r.switched_at.values())
    assert all(s is not None for s in switched) and max(switched) - min(switched) < 0.1
    assert tr["controlled_from_s"] is not None and tr["controlled_from_s"] < 18.0
    assert tr["rms_v_last"] <= 5e-3  # m/s
    assert tr["rms_omega_last"] <= 5e-3  # rad/s
    assert all(n == 0 for n in r.stale_ticks.values())
    # The estimates stayed right under control.
    for est in r.final.values():
        assert est.m == pytest.approx(5.35, rel=0.01)
        assert abs(est.J - 0.6156) <= 0.01 * 0.6156


def test_oracle_runs_the_same_law_on_the_truth(circle_runs):
    mine, best = circle_runs[False].tracking, circle_runs[True].tracking
    assert best["controlled_from_s"] == mine["controlled_from_s"]  # the same switch
    assert best["rms_v_last"] <= 5e-3 and best["rms_omega_last"] <= 5e-3
    # Within 1.5× of the oracle, or of its floor: at µm/s both are the integration's noise.
    assert mine["rms_v_last"] <= max(1.5 * best["rms_v_last"], 1e-3)
    assert mine["rms_omega_last"] <= max(1.5 * best["rms_omega_last"], 1e-3)


def test_tracking_survives_network_delay_and_loss():
    topo = load_topology("line4")
    plan = FaultPlan(default=faults_from_cli(delay="30ms", jitter="5ms", drop="0.1"), seed=3)
    r = run_closed_loop(topo, preset("default").with_rate(500.0),
                        ControlOptions(trajectory="spin:0.5"), duration_s=28.0, plan=plan,
                        window_s=8.0)
    tr = r.tracking
    assert tr["rms_v_last"] is not None, r.switched_at
    assert tr["rms_v_last"] <= 5e-3 and tr["rms_omega_last"] <= 5e-3
