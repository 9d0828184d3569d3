"""Larger batches under load: the live system's fallback when the machine cannot keep up
(docs/design.md, "Overload").

Most of what a tick costs the live system goes per message, not per tick (a wake-up, a decode,
a publish per process), so when ticks come late the cheapest thing to give up is message rate:
the rig doubles the ticks per measurement sample, and the agents follow, since every measurement
names its batch (`"b"`) and an agent shares once per batch of the measurements it gets.

Judged on two signals, in rig ticks: the rig's own late ticks over a window (the simulated rig,
an ordinary process competing with the agents for the CPU; the real one runs under SCHED_FIFO
and is late for reasons of its own devices, which fewer messages do not cure), and the load
reports of agents (`NS/agent/<i>/load`: a fifth of a second of their ticks late). After the
start and after each growth the judgement waits `settle_ticks`, for the backlog to drain at the new rate.
Batches only grow; a run that needed them keeps them (the summary says so).

Sans-I/O: ticks, lateness and reports in, the batch of each tick out. A new batch starts at the
first tick aligned on it (k mod B = 0), which ends a batch of the old size too (B only doubles),
so every agent sees the switch at the same tick.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from transport.codec import MAX_BATCH

log = logging.getLogger(__name__)


@dataclass
class GrowthOptions:
    """When to grow (counts in rig ticks)."""

    late_frac: float = 0.2
    """The rig's own ticks late over a window at least this often means overloaded."""
    own_ticks: bool = True
    """Whether the rig's own late ticks count (the simulated rig's do, the real rig's not)."""
    window_ticks: int = 500
    """The rig judges its own lateness over windows of this many ticks (1 s at 500 Hz)."""
    settle_ticks: int = 1000
    """After the start and after a growth, judge nothing for this many ticks."""
    max_batch: int = MAX_BATCH
    """Never more ticks per sample than this (a batch's velocities must fit one share)."""

    @classmethod
    def at_rate(cls, rate_hz: float, window_s: float = 1.0, settle_s: float = 2.0,
                own_ticks: bool = True, max_batch: int = MAX_BATCH) -> GrowthOptions:
        """Windows of `window_s` and settling of `settle_s` (s) at `rate_hz` ticks a second."""
        return cls(window_ticks=max(1, round(window_s * rate_hz)),
                   settle_ticks=max(1, round(settle_s * rate_hz)), own_ticks=own_ticks,
                   max_batch=max_batch)


class BatchGrowth:
    """The rig's batch: `batch_for(k)` tick by tick, grown by `tick_done` and `agent_load`."""

    def __init__(self, batch: int, options: GrowthOptions | None = None) -> None:
        self.options = options or GrowthOptions()
        self.batch = batch
        self.target = batch
        self.changes: list[tuple[int, int, str]] = []  # (first tick, batch, why)
        self._why = ""
        self._judge_from = self.options.settle_ticks
        self._ticks = 0
        self._late = 0

    def batch_for(self, k: int) -> int:
        """The batch of tick k (asked in increasing k, any number of times for one k)."""
        if self.target != self.batch and k % self.target == 0:
            self.batch = self.target
            self.changes.append((k, self.batch, self._why))
            log.warning("batches of %d ticks from tick %d on: %s", self.batch, k, self._why)
        return self.batch

    def tick_done(self, k: int, late: bool) -> bool:
        """The rig's tick k went out, `late` or not; True if that asked for a larger batch."""
        if k < self._judge_from or not self.options.own_ticks:
            return False
        self._ticks += 1
        self._late += late
        if self._ticks < self.options.window_ticks:
            return False
        frac = self._late / self._ticks
        self._ticks = self._late = 0
        if frac < self.options.late_frac:
            return False
        return self._grow(k, f"{100 * frac:.0f} % of the rig's ticks late")

    def agent_load(self, k: int, agent: int, late: float, batch: int, since: int) -> bool:
        """Agent `agent` said, at rig tick k, that `late` (0-1) of its ticks from tick `since`
        on, at `batch`, were late; True if that asked for a larger batch. A report about a
        batch already grown past, or about ticks of the settling (an agent behind is still
        working off the start's backlog), asks nothing."""
        if k < self._judge_from or since < self._judge_from or batch < self.target:
            return False
        return self._grow(k, f"agent {agent}: {100 * late:.0f} % of its ticks late")

    def _grow(self, k: int, why: str) -> bool:
        nxt = 2 * self.target
        if nxt > self.options.max_batch:
            return False
        self.target = nxt
        self._why = why
        self._judge_from = k + self.options.settle_ticks
        self._ticks = self._late = 0
        return True
