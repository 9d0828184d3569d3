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
    run(["sim", "meas.csv", "--duration", "12s", "--noise", "0.005", "--seed", "3"], tmp_path,
        source=True)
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
