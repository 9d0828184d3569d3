"""What `agents up` prints at its end (agents.apps.supervisor): the rig's own stop reason, which
names who missed a deadline, not only the hardware process's exit status."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from agents.apps import supervisor
from agents.apps.supervisor import Supervisor, UpOptions
from topologies import load_topology
from transport.faults import FaultPlan


def end_lines(monkeypatch: pytest.MonkeyPatch, stop_reason: str, status: dict) -> str:
    out = io.StringIO()
    monkeypatch.setattr(supervisor, "err_console", Console(file=out, width=200))
    sup = Supervisor(UpOptions("line4", load_topology("line4"), FaultPlan()))
    sup.stop_reason = stop_reason
    sup.state.status = status
    sup._print_end()
    return out.getvalue()


def test_a_rig_fault_prints_the_rigs_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    why = ("rig fault: mocap: platform untracked for 0.20 s (> 0.2 s), no frame for 0.20 s: "
           "Motive did not answer: emulated rig process pid 812 was stopped")
    text = end_lines(monkeypatch, "hardware process failed (exit status 1)",
                     {"state": "stopped", "reason": why})
    assert "stopped: hardware process failed (exit status 1)" in text
    assert f"rig: {why}" in text


def test_a_reason_already_said_is_not_repeated(monkeypatch: pytest.MonkeyPatch) -> None:
    text = end_lines(monkeypatch, "rig stopped (duration reached)",
                     {"state": "stopped", "reason": "duration reached"})
    assert "rig:" not in text
    text = end_lines(monkeypatch, "interrupted (Ctrl-C)", {"state": "running"})
    assert "rig:" not in text


def test_grown_batches_are_said_with_when_and_why(monkeypatch: pytest.MonkeyPatch) -> None:
    status = {"state": "stopped", "reason": "duration reached", "k": 15000, "t": 30.0,
              "batch": 16, "batch_changes": [{"k": 1504, "batch": 16,
                                               "why": "agent 3: 42 % of its ticks late"}]}
    text = end_lines(monkeypatch, "duration reached", status)
    assert "fell back to larger batches" in text
    assert "16 ticks at 3.0 s (agent 3: 42 % of its ticks late)" in text
    assert "--fixed-batch" in text
    assert "fell back" not in end_lines(monkeypatch, "duration reached",
                                        {"state": "stopped", "k": 15000, "t": 30.0, "batch": 8})
