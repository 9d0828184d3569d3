"""`agents sim` and `agents replay` as a user runs them: real processes, real files."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest


def agents(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agents", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("data")
    meas, truth = d / "meas.csv", d / "truth.csv"
    done = agents("sim", str(meas), "--truth", str(truth), "--duration", "6s", "--noise", "0.005")
    assert done.returncode == 0, done.stderr
    return meas, truth


def test_sim_writes_the_contract_formats(dataset: tuple[Path, Path]) -> None:
    meas, truth = dataset
    rows = list(csv.DictReader(meas.open()))
    assert list(rows[0])[:6] == ["t", "agent", "fx", "fy", "vx", "vy"]
    assert len(rows) == 3000 * 4 and {r["agent"] for r in rows} == {"1", "2", "3", "4"}
    assert float(rows[4]["t"]) == pytest.approx(0.002)
    header = truth.open().readline().strip().split(",")
    assert header[:11] == ["t", "pcx", "pcy", "theta", "vcx", "vcy", "omega", "m", "J", "zcx",
                           "zcy"]


def test_replay_writes_estimates_and_a_summary(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    meas, truth = dataset
    est, summary = tmp_path / "est.csv", tmp_path / "run.json"
    done = agents("replay", str(meas), "--truth", str(truth), "--out", str(est),
                  "--summary", str(summary))
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(est.open()))
    assert list(rows[0]) == ["t", "agent", "omega", "zx", "zy", "zcx", "zcy", "J", "m", "vcx",
                             "vcy", "fmx", "fmy", "eta",  # the contract's, then the extensions
                             "viscous", "coulomb", "rot_viscous", "rot_coulomb"]
    assert len(rows) == 12000
    assert rows[0]["omega"] == ""  # not yet estimated at t = 0: an empty cell
    assert rows[-1]["omega"] != "" and rows[-1]["zx"] != ""
    s = json.loads(summary.read_text())
    assert s["ticks"] == 3000 and set(s["agents"]) == {"1", "2", "3", "4"}
    a1 = s["agents"]["1"]
    assert set(a1) >= {"estimate", "error", "late_ticks", "latency_ms", "cpu_s", "restarts",
                       "rejected"}
    assert a1["error"]["omega"] < 0.05 and a1["error"]["z"] < 0.01  # kinematic phase done
    assert set(s["links"]) == {"1->2", "2->1", "2->3", "3->2", "3->4", "4->3"}
    assert s["links"]["1->2"]["sent"] == 3000 and s["links"]["1->2"]["dropped"] == 0
    assert s["config"]["topology"] == "line4" and s["stops"][0]["reason"] == "end of input"
    assert "agent-steps/s" in done.stderr


def test_same_seed_same_bytes_with_faults(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    meas, _ = dataset
    outs = []
    for run, seed in enumerate(("3", "3", "4")):
        out = tmp_path / f"est{run}.csv"
        done = agents("replay", str(meas), "--out", str(out), "--seed", seed, "--drop", "0.2",
                      "--delay", "6ms", "--jitter", "3ms", "--summary", str(tmp_path / f"{run}.json"))
        assert done.returncode == 0, done.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]
    links = json.loads((tmp_path / "0.json").read_text())["links"]
    assert 0.15 < links["2->3"]["dropped"] / links["2->3"]["sent"] < 0.25


def test_generate_needs_nothing_else(tmp_path: Path) -> None:
    done = agents("replay", "--generate", "--duration", "2s", "--topology", "ring:5",
                  "--load", "random:3")
    assert done.returncode == 0, done.stderr
    assert "RMS" in done.stderr  # the error rows of the final table


GOOD = "t,agent,fx,fy,vx,vy\n0.0,1,0,0,0,0\n0.0,2,0,0,0,0\n0.002,1,0,0,0,0\n0.002,2,0,0,0,0\n"


@pytest.mark.parametrize(("text", "message"), [
    ("t,agent,fx,fy,vx\n0,1,0,0,0\n", "missing column(s) vy"),
    (GOOD.replace("0.002,2,", "0.002,7,"), ":5: agent 7 is not in the topology"),
    (GOOD.replace("0.002,1,0,0,0,0\n0.002,2", "0.001,1,0,0,0,0\n0.0,2"), "time goes backwards"),
    (GOOD.replace("0.002,1,0,0,0,0", "0.002,1,0,nan,0,0"), ":4: fy is nan"),
    (GOOD.replace("0.002,1,0,0,0,0", "0.002,1,0,x,0,0"), ":4: fy 'x' is not a number"),
    (GOOD.replace("0.0,2,0,0,0,0\n", ""), "has no row for agent(s) [2]"),
    (GOOD.replace("0.002,2,0,0,0,0", "0.002,1,0,0,0,0"), "agent 1 appears twice"),
    (GOOD.replace("0.002,1,0,0,0,0", "0.002,1,0,0,0"), ":4: 5 fields, expected 6"),
    ("", "is empty"),
])
def test_bad_measurement_files_give_one_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    done = agents("replay", str(path), "--topology", "line:2")
    assert done.returncode == 2
    assert message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("args", "message"), [
    (["--drop", "1.5"], "--drop"),
    (["--delay", "-5ms"], "--delay"),
    (["--delay", "5 parsecs"], "--delay"),
    (["--topology", "line:0"], "at least 2"),
    (["--estimator", "magic"], "unknown estimator preset"),
])
def test_bad_options_give_one_line(dataset: tuple[Path, Path], args: list[str],
                                   message: str) -> None:
    done = agents("replay", str(dataset[0]), *args)
    assert done.returncode == 2
    assert message in done.stderr and "Traceback" not in done.stderr


def test_missing_input(tmp_path: Path) -> None:
    done = agents("replay", str(tmp_path / "nope.csv"))
    assert done.returncode == 2 and "cannot read" in done.stderr
