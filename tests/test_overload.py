"""The run summary's overload verdict (formats.summary.overload): which processes did not keep up."""

from __future__ import annotations

import pytest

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


def test_grown_batches_are_an_overload() -> None:
    s = summary({"1": 0}, rig_late=0)
    s["rig"]["batch_changes"] = [{"k": 1500, "batch": 16, "why": "agent 2: 30 % of its ticks late"},
                                 {"k": 3008, "batch": 32, "why": "agent 1: 25 % of its ticks late"}]
    assert overload(s) == ["batches grew to 32 ticks (agent 2: 30 % of its ticks late)"]


def test_missing_counts_say_nothing() -> None:
    assert overload({"agents": {"1": {"ticks": None, "late_ticks": None}}, "rig": {}}) == []
    assert overload({}) == []


def test_an_agent_reports_a_second_a_fifth_late_once() -> None:
    """AgentRuntime.load_report: windows of `load_window_ticks` stepped ticks, late = more than a
    batch period after publication; a window with a fifth of them late is reported, once."""
    from agents.estimator import preset
    from agents.estimator.messages import Measurement
    from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions

    runtime = AgentRuntime(1, (2,), 2, preset("default"),
                           options=RuntimeOptions(batch_ticks=8, wait_s=0.0))
    period = 8 * runtime.ts  # what "late" means at batches of 8

    def second(late_every: int, k0: int, batch: int = 0) -> None:
        for k in range(k0, k0 + 500):
            runtime.measurement(Measurement(k, k * runtime.ts, (0.0, 0.0), (0.0, 0.0), 0.0, batch),
                                k * runtime.ts)
            held = runtime.next_step(k * runtime.ts + 1.0)
            assert held is not None
            runtime.step(held.meas)
            runtime.latency_observed(2 * period if k % late_every == 0 else 0.5 * period)

    second(10, 0)  # 10 % late
    assert runtime.load_report() is None
    second(4, 500)  # 25 % late
    assert runtime.load_report() == (0.25, 500, 8)
    assert runtime.load_report() is None  # once
    second(4, 1008, batch=16)  # the rig grew the batch: late is now past 16 ticks
    assert runtime.load_report() is None


def test_a_measurements_age_adds_the_ticks_it_waited_for_its_batch() -> None:
    """AgentRuntime's `age_ms`: the publication → step latency plus (B − 1 − k mod B) ticks,
    the wait in the rig for the rest of the batch, by the batch each measurement names."""
    from agents.estimator import preset
    from agents.estimator.messages import Measurement
    from agents.runtime.agent_runtime import AgentRuntime, RuntimeOptions

    runtime = AgentRuntime(1, (2,), 2, preset("default"),
                           options=RuntimeOptions(batch_ticks=8, wait_s=0.0))
    ts = runtime.ts
    lat = 0.003  # 3 ms after each batch's publication

    def step(k: int, batch: int) -> None:
        runtime.measurement(Measurement(k, k * ts, (0.0, 0.0), (0.0, 0.0), 0.0, batch), k * ts)
        held = runtime.next_step(k * ts + 1.0)
        assert held is not None
        runtime.step(held.meas)
        runtime.latency_observed(lat)

    for k in range(0, 800):  # batches of 8: ages 3 + 14, 12, ..., 0 ms, each 100 times
        step(k, 8)
    health = runtime.health()
    assert health["latency_ms"]["max"] == pytest.approx(3.0)
    age = health["age_ms"]
    assert age["max"] == pytest.approx(3.0 + 7 * ts * 1e3)
    # half of the ticks waited 3 ticks or less (0, 1, 2, 3 of 0..7)
    assert age["p50"] == pytest.approx(3.0 + 3 * ts * 1e3, abs=0.011)
    for k in range(800, 1600):  # the rig grew the batch to 32: up to 31 ticks of wait
        step(k, 32)
    assert runtime.health()["age_ms"]["max"] == pytest.approx(3.0 + 31 * ts * 1e3)
