"""The rig's fallback to larger batches under load (hardware.batch_growth), tick by tick."""

from __future__ import annotations

from hardware.batch_growth import BatchGrowth, GrowthOptions

OPTS = GrowthOptions(late_frac=0.2, window_ticks=100, settle_ticks=200, max_batch=32)


def _run(growth: BatchGrowth, ticks: range, late_every: int = 0) -> list[int]:
    out = []
    for k in ticks:
        out.append(growth.batch_for(k))
        growth.tick_done(k, late_every > 0 and k % late_every == 0)
    return out


def test_on_time_ticks_keep_the_batch() -> None:
    growth = BatchGrowth(8, OPTS)
    assert set(_run(growth, range(5000), late_every=10)) == {8}  # 10 % late: below 20 %
    assert growth.changes == []


def test_late_ticks_double_the_batch_at_an_aligned_tick_after_settling() -> None:
    growth = BatchGrowth(8, OPTS)
    batches = _run(growth, range(2000), late_every=2)  # half the ticks late
    firsts = [k for k in range(1, 2000) if batches[k] != batches[k - 1]]
    # nothing judged during the first 200 ticks; the first window ends at tick 299, then again
    # after each growth's settling (200) and window (100): 8 -> 16 -> 32, never past the cap
    assert [batches[k] for k in firsts] == [16, 32]
    assert all(k % batches[k] == 0 for k in firsts)
    assert firsts[0] == 304 and 300 <= firsts[1] - firsts[0] <= 332
    assert [(k, b) for k, b, _ in growth.changes] == [(k, batches[k]) for k in firsts]
    assert "50 % of the rig's ticks late" in growth.changes[0][2]
    # every batch of the old size before a switch is complete
    assert all(k % 16 == 0 for k in firsts)


def test_the_real_rigs_own_late_ticks_do_not_count() -> None:
    growth = BatchGrowth(8, GrowthOptions(window_ticks=100, settle_ticks=200, own_ticks=False))
    assert set(_run(growth, range(2000), late_every=1)) == {8}
    assert growth.agent_load(2000, 1, 0.5, 8, 1500)  # its agents' reports still do


def test_agent_reports_grow_once_per_settling_and_not_for_an_old_batch() -> None:
    growth = BatchGrowth(4, OPTS)
    assert not growth.agent_load(100, 2, 0.9, 4, 100)  # still settling after the start
    assert not growth.agent_load(250, 2, 0.9, 4, 150)  # about the start: a backlog draining
    assert growth.agent_load(250, 2, 0.9, 4, 210)
    assert not growth.agent_load(260, 3, 0.9, 4, 250)  # the same overload, seen by another agent
    assert [growth.batch_for(k) for k in (250, 251, 252, 256)] == [4, 4, 4, 8]
    assert not growth.agent_load(500, 3, 0.9, 8, 440)  # about ticks of the settling
    assert not growth.agent_load(500, 3, 0.9, 4, 460)  # about the batch before: answered
    assert growth.agent_load(500, 3, 0.9, 8, 460)
    assert growth.batch_for(512) == 16
    assert growth.changes[0][:2] == (256, 8) and "agent 2: 90 %" in growth.changes[0][2]
