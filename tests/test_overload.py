"""The run summary's overload verdict (formats.summary.overload): which processes did not keep up."""

from __future__ import annotations

from agents.formats.summary import OVERLOAD_LATE_FRACTION, overload


def summary(agent_late: dict[str, int], rig_late: int, ticks: int = 10_000) -> dict:
    return {"agents": {a: {"ticks": ticks, "late_ticks": late, "latency_ms": {"max": 42.0}}
                       for a, late in agent_late.items()},
            "rig": {"ticks": ticks, "late_ticks": rig_late}}


def test_a_run_that_kept_up_is_not_overloaded() -> None:
    limit = int(OVERLOAD_LATE_FRACTION * 10_000)
    assert overload(summary({"1": limit, "2": 0}, rig_late=limit)) == []


def test_late_processes_are_named_with_their_share_and_worst_latency() -> None:
    verdict = overload(summary({"1": 0, "2": 1200, "3": 600}, rig_late=2300))
    assert verdict == ["agent 2: 12 % of ticks late, worst 42 ms",
                       "agent 3: 6 % of ticks late, worst 42 ms", "rig: 23 % of ticks late"]


def test_missing_counts_say_nothing() -> None:
    assert overload({"agents": {"1": {"ticks": None, "late_ticks": None}}, "rig": {}}) == []
    assert overload({}) == []
