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


def _env(source: bool) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if source:
        env["PYTHONPATH"] = str(ROOT)
    return env


def python(args: list[str], cwd: Path, *, source: bool) -> subprocess.CompletedProcess[str]:
    """`python ARGS` importing the compiled install, or (`source`) the checkout's .py files."""
    return subprocess.run([sys.executable, *args], cwd=cwd, env=_env(source), capture_output=True,
                          text=True, timeout=300, check=True)


def python_both(args: list[str], cwd: Path) -> tuple[str, str]:
    """`python ARGS` compiled and from source at the same time (one core each): their stdout.
    `{build}` in ARGS becomes "compiled" or "source"."""
    procs = [subprocess.Popen([sys.executable, *(a.format(build=build) for a in args)], cwd=cwd,
                              env=_env(build == "source"), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
             for build in ("compiled", "source")]
    outs = []
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-2000:]
        outs.append(out)
    return outs[0], outs[1]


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
    compiled, source = python_both(["-c", RIG_TICKS], tmp_path)
    assert compiled.count("\n") == 1500
    assert compiled == source


@pytest.fixture(scope="module")
def measurements(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 s of line4 with friction, simulated by the source and by the compiled build: the load's
    physics compiled gives the same measurements, to the byte."""
    out = tmp_path_factory.mktemp("sim")
    python_both(["-m", "agents", "sim", "meas-{build}.csv", "--duration", "12s", "--noise", "0.005",
                 "--seed", "3", "--load-friction", "rospo"], out)
    assert (out / "meas-compiled.csv").read_bytes() == (out / "meas-source.csv").read_bytes()
    return out / "meas-source.csv"


@pytest.mark.slow
@pytest.mark.parametrize("extra", [
    [],
    ["--estimator", "thesis"],
    ["--consensus", "pi", "--drop", "0.1", "--delay", "8ms", "--jitter", "3ms", "--seed", "4"],
    ["--burst", "0.02,0.3", "--duplicate", "0.05", "--reorder", "--seed", "2"],
])
def test_compiled_and_source_replays_are_byte_identical(measurements: Path, tmp_path: Path,
                                                        extra: list[str]) -> None:
    assert ".so" in which_build(tmp_path, source=False)
    assert ".so" not in which_build(tmp_path, source=True)
    python_both(["-m", "agents", "replay", str(measurements), "--out", "est-{build}.csv",
                 "--summary", "run-{build}.json", *extra], tmp_path)
    outputs = [((tmp_path / f"est-{b}.csv").read_bytes(), (tmp_path / f"run-{b}.json").read_text())
               for b in ("compiled", "source")]
    (compiled_est, compiled_summary), (source_est, source_summary) = outputs
    assert compiled_est.count(b"\n") > 4 * 12 * 500
    assert compiled_est == source_est
    assert compiled_summary == source_summary
