"""The closed loop live: `agents up --control` with real processes on a real Zenoh router — every
agent learns the load, takes over from the rig's excitation and steers it along a trajectory;
the summary scores the tracking against the rig's truth and the recording carries what the
agents aimed at. Margins allow a machine half as fast (late ticks delay commands)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_live_system import start_up

from agents.formats.recording import read_recording

pytestmark = pytest.mark.slow


def test_up_control_learns_then_tracks_a_circle(tmp_path: Path) -> None:
    summary, record = tmp_path / "run.json", tmp_path / "run.mcap"
    proc, _ns, _endpoint, _logs = start_up(
        tmp_path, "--topology", "line4", "--duration", "22s", "--control",
        "--trajectory", "circle:0.4:31.4:0.4", "--summary", str(summary), "--record",
        str(record))
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    data = json.loads(summary.read_text())
    tr = data["tracking"]
    # Offline the team takes over at 11.3 s and the error is µm/s (tests/test_closed_loop.py);
    # live, late ticks delay commands and the few seconds scored here follow the blend: bounds
    # for a machine half as fast (measured beside a busy loop: a few mm/s and tens of mrad/s),
    # still far below the excitation's ±15 cm/s and ±0.6 rad/s about this trajectory.
    assert tr["controlled_from_s"] is not None and tr["controlled_from_s"] < 20.0, tr
    assert tr["samples"] > 500
    assert tr["rms_v_last"] <= 0.03, tr  # m/s
    assert tr["rms_omega_last"] <= 0.1, tr  # rad/s
    assert "control:" in out + err and "tracking" in out + err  # the final table's line
    modes: dict[int, set[str]] = {}
    commands = 0
    for topic, _t, msg in read_recording(record):
        if topic.endswith("/desired"):
            modes.setdefault(int(topic.split("/")[-2]), set()).add(msg["mode"])
        elif topic.endswith("/command"):
            commands += 1
            assert 0.0 <= msg["w"] <= 1.0
    assert set(modes) == {1, 2, 3, 4}
    assert all({"learning", "control"} <= m for m in modes.values()), modes
    assert commands > 1000
    report = subprocess.run([sys.executable, "-m", "agents", "report", str(record), "--out",
                             str(tmp_path / "report")], capture_output=True, text=True,
                            timeout=240)
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "report" / "tracking.png").stat().st_size > 10_000


def test_control_options_are_checked_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "traj.csv"
    bad.write_text("t,vcx,vcy,omega\n0,0,0,0\n1,0,x,0\n")
    for args, needle in ((["--control", "--trajectory", str(bad)], "traj.csv:3"),
                         (["--trajectory", "spin:1"], "only apply with --control"),
                         (["--control", "--trajectory", "zigzag"], "unknown trajectory"),
                         (["--control", "--k-v", "-1"], "k_v"),
                         (["--control", "--estimator", "thesis"], "team ledger")):
        done = subprocess.run([sys.executable, "-m", "agents", "up", *args], capture_output=True,
                              text=True, timeout=60)
        assert done.returncode != 0
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], done.stderr
