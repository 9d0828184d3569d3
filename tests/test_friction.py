"""Mass and inertia through wheel friction (issue 14, docs/friction.md): the friction model of
stages 9 and 11 against simulated ground truth, its reports, and the options that make and
switch it."""

from __future__ import annotations

import math
import random
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from agents.estimator import DEFAULT, THESIS
from agents.estimator.mass import FilteredMassRegression
from agents.estimator.messages import Estimate
from agents.formats.csvfiles import EST_COLUMNS, EST_EXTRA_COLUMNS, estimate_line
from agents.formats.wire import estimate_from_wire, estimate_to_wire
from agents.runtime.accuracy import case_params
from agents.runtime.replay import replay
from agents.runtime.scoring import worst
from agents.runtime.simulate import simulate_load
from hardware.sim.platform import WheelFriction
from transport import codec
from transport.faults import FaultPlan, LinkFaults

COEFFS = ("viscous", "coulomb", "rot_viscous", "rot_coulomb")
TS = 0.002


def run_with_friction(topology: str, load: str | int, friction: WheelFriction | None,
                      noise: float, *, model: str = "on", plan: FaultPlan | None = None,
                      seconds: float = 60.0) -> tuple[dict[str, float], dict[str, float]]:
    """Worst agent's error per quantity over the last 5 s (max without noise, RMS with it), and
    per friction coefficient its worst relative error over the same window (inf if missing)."""
    topo, params = case_params(topology, load)
    sim = simulate_load(params, topo.agents, duration_s=seconds, rate_hz=500.0,  # type: ignore[attr-defined]
                        vel_noise_std=noise, seed=7, friction=friction)
    start = seconds - 5.0
    coeff_err = dict.fromkeys(COEFFS, 0.0)

    def note(e: Estimate) -> None:
        if friction is None or e.t < start:
            return
        for name in COEFFS:
            got, true = getattr(e, name), getattr(friction, name)
            err = math.inf if got is None else abs(got - true) / true
            coeff_err[name] = max(coeff_err[name], err)

    cfg = replace(DEFAULT, friction=model)
    result = replay(sim.ticks, topo, cfg, plan=plan, truths=sim.truths,  # type: ignore[arg-type]
                    on_estimate=note)
    assert result.windows is not None
    return worst(result.windows.values(), "max" if noise == 0 else "rms"), coeff_err


# -- the presets ------------------------------------------------------------------------------------
def test_the_default_preset_models_friction_and_the_thesis_does_not() -> None:
    assert DEFAULT.friction == "on" and THESIS.friction == "off"
    with pytest.raises(ValueError, match="friction"):
        replace(DEFAULT, friction="maybe")


# -- stage 11 alone ---------------------------------------------------------------------------------
def smooth_sign(v: tuple[float, float], v_s: float) -> tuple[float, float]:
    speed = math.hypot(*v)
    if speed == 0.0:
        return (0.0, 0.0)
    g = math.tanh(speed / v_s) / speed
    return (g * v[0], g * v[1])


def test_stage_11_identifies_mass_viscous_and_coulomb_friction() -> None:
    m, beta, k_c, v_s = 4.0, 1.2, 0.6, DEFAULT.friction_v_smooth
    reg = FilteredMassRegression(tau_s=1.0, friction="coulomb", period_s=0.02, v_smooth=v_s)
    v = [0.0, 0.0]
    for k in range(int(40 / TS)):
        t = k * TS
        f = (2.0 * math.sin(1.1 * t) + 0.8, 1.5 * math.cos(0.7 * t))
        reg.update((v[0], v[1]), f, TS)
        s = smooth_sign((v[0], v[1]), v_s)
        for c in (0, 1):
            v[c] += TS * (f[c] - beta * v[c] - k_c * s[c]) / m
    assert reg.mass == pytest.approx(m, rel=2e-3)
    got_beta, got_kc = reg.lin_friction(DEFAULT.friction_report_frac)
    assert got_beta == pytest.approx(beta, rel=0.02)
    assert got_kc == pytest.approx(k_c, rel=0.02)


def test_stage_11_reports_no_friction_terms_it_cannot_tell_apart() -> None:
    """At constant speed β v_C and K_c s(v_C) are the same direction and size ratio at every
    instant: no motion tells them apart. The mass is still determined (the force turning v_C),
    the two friction coefficients are reported as None."""
    m, beta, k_c, v_s = 3.0, 1.0, 0.5, DEFAULT.friction_v_smooth
    reg = FilteredMassRegression(tau_s=1.0, friction="coulomb", period_s=0.02, v_smooth=v_s)
    rng = random.Random(2)
    speed, w = 0.15, 0.8
    for k in range(int(30 / TS)):
        t = k * TS
        v = (speed * math.cos(w * t), speed * math.sin(w * t))
        a = (-w * v[1], w * v[0])
        s = smooth_sign(v, v_s)
        f = tuple(m * a[c] + beta * v[c] + k_c * s[c] for c in (0, 1))
        reg.update((v[0] + rng.gauss(0, 1e-4), v[1] + rng.gauss(0, 1e-4)), f, TS)  # type: ignore[arg-type]
    assert reg.mass == pytest.approx(m, rel=0.01)
    assert reg.lin_friction(DEFAULT.friction_report_frac) == (None, None)


# -- the whole estimator on simulated loads ---------------------------------------------------------
# Friction values other than the benchmark's (benchmarks/friction.py), about half of the force.
LINE4_FRICTION = WheelFriction(viscous=0.6, coulomb=0.8, rot_viscous=0.15, rot_coulomb=0.12)
RING5_FRICTION = WheelFriction(viscous=1.5, coulomb=0.5, rot_viscous=0.3, rot_coulomb=0.1)


def test_line4_with_friction_meets_the_low_noise_targets() -> None:
    err, coeff = run_with_friction("line4", "rospo", LINE4_FRICTION, 0.002)
    assert err["J"] <= 0.05 and err["m"] <= 0.05, err
    assert err["z_c"] <= 0.015 and err["v_c"] <= 0.02, err
    assert all(e <= 0.15 for e in coeff.values()), coeff


def test_ring5_with_friction_meets_the_noisy_targets() -> None:
    err, coeff = run_with_friction("ring:5", 2, RING5_FRICTION, 0.005)
    assert err["J"] <= 0.10 and err["m"] <= 0.10, err
    assert err["z_c"] <= 0.015 and err["v_c"] <= 0.02, err
    assert coeff["rot_viscous"] <= 0.15 and coeff["rot_coulomb"] <= 0.15, coeff


def test_friction_through_100ms_delay_and_30_percent_loss() -> None:
    plan = FaultPlan(default=LinkFaults(delay=0.1, drop=0.3), seed=3)
    err, _ = run_with_friction("line4", "rospo", LINE4_FRICTION, 0.005, plan=plan)
    assert err["J"] <= 0.10 and err["m"] <= 0.10, err


def test_the_frictionless_model_is_what_friction_breaks() -> None:
    """`friction = "off"` is today's model, and on a load with friction it is far off: the
    reason for the default."""
    err, _ = run_with_friction("line4", "rospo", LINE4_FRICTION, 0.002, model="off",
                               seconds=30.0)
    assert err["J"] > 0.5


# -- where the estimates go -------------------------------------------------------------------------
def estimate(**friction: float | None) -> Estimate:
    return Estimate(1, 10, 0.02, 0.9, (0.1, 0.2), (0.0, 0.1), 0.61, 5.3, (0.01, 0.0),
                    (0.1, 0.0), 0.02, {2: 0.7}, "complete", **friction)


def test_friction_goes_on_the_wire_as_optional_fields() -> None:
    full = estimate(viscous=1.0, coulomb=0.5, rot_viscous=0.22, rot_coulomb=0.1)
    msg = codec.decode("estimate", codec.encode("estimate", estimate_to_wire(full)))
    back = estimate_from_wire(1, msg)
    assert (back.viscous, back.coulomb, back.rot_viscous, back.rot_coulomb) == (1.0, 0.5, 0.22,
                                                                                 0.1)
    none = estimate_to_wire(estimate())
    assert not set(COEFFS) & set(none)  # absent until estimated: an old message, an old reader
    assert estimate_from_wire(1, codec.decode("estimate", codec.encode("estimate", none))
                              ).viscous is None


def test_friction_columns_come_after_the_contracts() -> None:
    assert EST_EXTRA_COLUMNS == COEFFS
    cells = estimate_line(estimate(viscous=1.0, rot_coulomb=0.1)).strip().split(",")
    assert len(cells) == len(EST_COLUMNS) + len(EST_EXTRA_COLUMNS)
    assert cells[len(EST_COLUMNS):] == ["1", "", "", "0.1"]


# -- the command line -------------------------------------------------------------------------------
def agents(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agents", *args], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize(("args", "message"), [
    (("--load-friction", "1,2,3"), "four numbers"),
    (("--load-friction", "1,x,3,4"), "coulomb 'x' is not a number"),
    (("--load-friction", "1,0.5,-0.2,0.1"), "rot_viscous must be a finite number >= 0"),
])
def test_sim_refuses_bad_friction_in_one_line(tmp_path: Path, args: tuple[str, ...],
                                              message: str) -> None:
    done = agents("sim", str(tmp_path / "m.csv"), "--duration", "1s", *args)
    assert done.returncode != 0
    assert message in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_replay_generates_friction_and_switches_the_model(tmp_path: Path) -> None:
    done = agents("replay", "--generate", "--duration", "2s", "--load-friction", "rospo",
                  "--friction", "off", "--summary", str(tmp_path / "run.json"))
    assert done.returncode == 0, done.stderr
    assert '"friction": "off"' in (tmp_path / "run.json").read_text()
    bad = agents("replay", "--generate", "--duration", "1s", "--friction", "maybe")
    assert bad.returncode != 0 and "--friction must be 'on' or 'off'" in bad.stderr
    alone = agents("replay", str(tmp_path / "none.csv"), "--load-friction", "1,1,1,1")
    assert alone.returncode != 0 and "--load-friction needs --generate" in alone.stderr


def test_sim_takes_the_loads_friction_under_either_name(tmp_path: Path) -> None:
    for name in ("--load-friction", "--friction"):
        out = tmp_path / f"{name.strip('-')}.csv"
        done = agents("sim", str(out), "--duration", "1s", name, "1,0.5,0.2243,0.1")
        assert done.returncode == 0, done.stderr
    assert (tmp_path / "load-friction.csv").read_bytes() == (tmp_path / "friction.csv").read_bytes()
    plain = tmp_path / "plain.csv"
    assert agents("sim", str(plain), "--duration", "1s").returncode == 0
    assert plain.read_bytes() != (tmp_path / "friction.csv").read_bytes()  # the feed-forward
