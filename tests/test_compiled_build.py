"""The mypyc-compiled estimator (setup.py) against its own source: byte-identical replays.

Runs only when the installed package is the compiled one (`pip install .`, as the README and CI
do); an editable or ROSPO_PURE_PYTHON=1 install has nothing to compare.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import agents.estimator.agent

ROOT = Path(__file__).resolve().parents[1]
COMPILED = not agents.estimator.agent.__file__.endswith(".py")

pytestmark = pytest.mark.skipif(not COMPILED, reason="the installed estimator is pure Python")


def python(args: list[str], cwd: Path, *, source: bool) -> subprocess.CompletedProcess[str]:
    """`python ARGS` importing the compiled install, or (`source`) the checkout's .py files."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if source:
        env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300, check=True)


def run(args: list[str], cwd: Path, *, source: bool) -> subprocess.CompletedProcess[str]:
    """`agents ...` from the compiled install, or (`source`) from the checkout's .py files."""
    return python(["-m", "agents", *args], cwd, source=source)


def which_build(cwd: Path, *, source: bool) -> str:
    return python(["-c", "import agents.estimator.agent as m, transport.delivery as n; "
                   "print(m.__file__, n.__file__)"], cwd, source=source).stdout


def test_the_receive_path_is_compiled(tmp_path: Path) -> None:
    """The modules every received message goes through load compiled, the generated validators
    included (exec'd or missing from setup.py's list, they would run interpreted)."""
    out = python(["-c", "import transport.codec as c, transport.validators as v, "
                  "transport.checks as k, agents.formats.wire as w; "
                  "print(c.__file__, v.__file__, k.__file__, w.__file__)"],
                 tmp_path, source=False).stdout.split()
    assert len(out) == 4 and all(f.endswith(".so") for f in out), out


RIG_TICKS = """
from hardware.sim.rig import SimRig
rig = SimRig([1, 2, 3, 4], "rospo", rate_hz=500.0, seed=5)
for k in range(1500):
    tick = rig.advance(k, k / 500.0, None)
    print(k, [(a, m.f, m.vel, m.tau) for a, m in sorted(tick.meas.items())], tick.truth)
"""


def test_the_simulated_rigs_physics_is_compiled_and_gives_the_same_ticks(tmp_path: Path) -> None:
    """The physics the simulated rig runs every tick loads compiled, and its `rospo` profile
    (friction, actuator lags, mocap and servo sampling, the velocity tracker) gives the same
    measurements and truth, to the last digit, as the source."""
    out = python(["-c", "import hardware.sim.load as a, hardware.sim.platform as b, "
                  "hardware.forces as c, hardware.pose_velocity as d; "
                  "print(a.__file__, b.__file__, c.__file__, d.__file__)"],
                 tmp_path, source=False).stdout.split()
    assert len(out) == 4 and all(f.endswith(".so") for f in out), out
    compiled = python(["-c", RIG_TICKS], tmp_path, source=False).stdout
    assert compiled.count("\n") == 1500
    assert compiled == python(["-c", RIG_TICKS], tmp_path, source=True).stdout


@pytest.mark.slow
@pytest.mark.parametrize("extra", [
    [],
    ["--estimator", "thesis"],
    ["--consensus", "pi", "--drop", "0.1", "--delay", "8ms", "--jitter", "3ms", "--seed", "4"],
    ["--burst", "0.02,0.3", "--duplicate", "0.05", "--reorder", "--seed", "2"],
])
def test_compiled_and_source_replays_are_byte_identical(tmp_path: Path, extra: list[str]) -> None:
    assert ".so" in which_build(tmp_path, source=False)
    assert ".so" not in which_build(tmp_path, source=True)
    sim = ["sim", "meas.csv", "--duration", "12s", "--noise", "0.005", "--seed", "3",
           "--load-friction", "rospo"]
    run(sim, tmp_path, source=True)
    if not extra:  # once: the load's physics compiled gives the same measurements
        source_sim = (tmp_path / "meas.csv").read_bytes()
        run(sim, tmp_path, source=False)
        assert (tmp_path / "meas.csv").read_bytes() == source_sim
    outputs = []
    for source in (False, True):
        est, summary = f"est-{source}.csv", f"run-{source}.json"
        run(["replay", "meas.csv", "--out", est, "--summary", summary, *extra], tmp_path,
            source=source)
        outputs.append(((tmp_path / est).read_bytes(), (tmp_path / summary).read_text()))
    (compiled_est, compiled_summary), (source_est, source_summary) = outputs
    assert compiled_est.count(b"\n") > 4 * 12 * 500
    assert compiled_est == source_est
    assert compiled_summary == source_summary
