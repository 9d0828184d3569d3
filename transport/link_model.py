"""One directed link's seeded fault process (`LinkModel`) and its counters (`LinkStats`).

Sans-I/O: no clock, no socket, no thread. Every time is a float in seconds handed in by the caller
(rig time), so the same model judges messages identically live and offline (docs/design.md, "Faults
(contract)"); `transport.delivery` queues what it delivers.

Semantics follow Linux netem where netem defines them:

* delay ``d`` and jitter ``j``; the random part is drawn from ``distribution``:

  - ``uniform``: ``d + j * (2u - 1)``, i.e. uniform in ``[d - j, d + j)``;
  - ``normal``: ``d + j * z``, ``z`` standard normal (Box–Muller from two uniforms): sigma = j;
  - ``pareto``: netem's own table (iproute2 ``netem/pareto.c``):
    ``d + j * (4/3) * (v**(-1/3) - 1.5)`` with ``v`` uniform in ``(0, 1]`` — a Pareto of shape 3
    shifted to mean 0, so ``d`` stays the mean delay; values range from ``d - 2j/3`` upwards.
    Unlike netem we do not cap the tail at ``d + 4j`` (an artefact of netem's 16-bit table).

  Every draw is clipped at 0 (a message is never delivered before it was sent).
* ``drop``: Bernoulli loss per message.
* ``burst``: Gilbert–Elliott with netem's parameters (``loss gemodel p r 1-h 1-k``):
  ``p`` good->bad, ``r`` bad->good, loss probability ``1-h`` in the bad state (default 1) and
  ``1-k`` in the good state (default 0). As in netem's ``loss_gilb_ell``, a message is judged by
  the state the chain is in when it arrives, then the chain steps; it starts in the good state.
  With the defaults the mean burst length is ``1/r`` and the stationary loss ``p/(p+r)``.
* ``duplicate``: probability that a surviving message is delivered twice; each copy draws its
  own delay. Loss causes are exclusive and counted by priority cut > burst > bernoulli.
* ``reorder``: with ``False`` (default) a message never overtakes an earlier one on the same link —
  its delivery time is ``max(own, latest delivery so far)``; ``True`` lets jitter reorder.

Random numbers: every link has its own ``random.Random`` (Mersenne Twister; Python guarantees that
``random()`` gives the same sequence for the same seed on every version), seeded with a 128-bit
BLAKE2b digest of ``(seed, src, dst)`` — not ``hash()``, which is salted per process. Only
``random()`` is used and every transform is ours, so no Python version can change a sequence.
A message judged by the random path consumes exactly 8 uniforms whatever the configuration, so two
plans that differ only in probabilities or delays see the same numbers message by message
(common random numbers: raising ``drop`` only adds losses). Ideal links take a fast path that draws
nothing. Scalar ``random.Random.random`` measured ~15x faster than numpy ``Generator.random``
(``benchmarks/network_throughput.py``).
"""

from __future__ import annotations

import hashlib
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from transport.faults import DROP_CAUSES, IDEAL, FaultPlan, LinkFaults


def link_seed(seed: int, src: int, dst: int) -> int:
    """128-bit seed of link src->dst's random stream: BLAKE2b of the decimal triple.

    Independent of ``PYTHONHASHSEED``, process, iteration order and Python version.
    """
    digest = hashlib.blake2b(f"rospo-faults:{seed}:{src}:{dst}".encode(), digest_size=16)
    return int.from_bytes(digest.digest(), "big")


# Delay histogram: 200 log-spaced bins per decade from 1 µs to 1000 s (relative resolution
# ±0.58% at the bin's geometric centre); delays below 1 µs count as 0, above 1000 s as 1000 s.
_HIST_MIN_S = 1e-6
_HIST_PER_DECADE = 200
_HIST_BINS = 9 * _HIST_PER_DECADE


def _bin_of(delay: float) -> int:
    return min(int(math.log10(delay / _HIST_MIN_S) * _HIST_PER_DECADE), _HIST_BINS - 1)


def _bin_centre(index: int) -> float:
    return _HIST_MIN_S * 10.0 ** ((index + 0.5) / _HIST_PER_DECADE)


@dataclass(frozen=True)
class LinkStats:
    """Snapshot of one directed link's counters; delays in seconds (``None`` before any delivery).

    ``delivered`` counts copies given a delivery time (so sent = delivered + dropped - duplicated).
    """

    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    stale: int = 0
    dropped_by: Mapping[str, int] = field(default_factory=lambda: dict.fromkeys(DROP_CAUSES, 0))
    delay_p50: float | None = None
    delay_p95: float | None = None
    delay_p99: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The run summary's per-link shape (docs/design.md, "Run summary"); delays in ms."""

        def ms(v: float | None) -> float | None:
            return None if v is None else round(v * 1e3, 4)

        return {
            "sent": self.sent,
            "delivered": self.delivered,
            "dropped": self.dropped,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "stale": self.stale,
            "delay_ms": {"p50": ms(self.delay_p50), "p95": ms(self.delay_p95),
                         "p99": ms(self.delay_p99)},
        }


_GOOD, _BAD = 0, 1


class LinkModel:
    """One directed link's seeded fault process: judges each message sent on src->dst.

    Deterministic: the same plan, seed and sequence of send times give the same delivery times in
    any process. Send times should not decrease (a message judged out of order is still judged,
    but "never overtakes" is relative to the latest delivery already given).
    """

    def __init__(self, plan: FaultPlan, src: int, dst: int) -> None:
        self.src = src
        self.dst = dst
        self._rng = random.Random(link_seed(plan.seed, src, dst))
        self._plan = plan
        self._start = math.inf  # empty cached segment: the first message resolves it
        self._end = -math.inf
        self._faults = IDEAL
        self._cut = False
        self._fast = False
        self._state = _GOOD
        self._last = -math.inf  # latest delivery time given
        self._fast_n = 0  # messages taken by the ideal fast path (delivered at once, delay 0)
        self._slow_sent = 0
        self._slow_delivered = 0
        self._dropped = dict.fromkeys(DROP_CAUSES, 0)
        self._duplicated = 0
        self._reordered = 0
        self._stale = 0
        self._zero = 0  # deliveries with delay < 1 µs on the slow path
        self._hist: dict[int, int] = {}

    @property
    def plan(self) -> FaultPlan:
        return self._plan

    def set_plan(self, plan: FaultPlan) -> None:
        """Judge from now on by ``plan`` (a live change). The random stream and the burst chain's
        state carry on: the seed is fixed when the link is created."""
        self._plan = plan
        self._start, self._end = math.inf, -math.inf

    def _resolve(self, t: float) -> None:
        seg = self._plan.segment(self.src, self.dst, t)
        self._start, self._end = seg.start, seg.end
        self._faults, self._cut = seg.faults, seg.cut
        self._fast = seg.faults.is_ideal and not seg.cut

    def transmit(self, t_send: float) -> list[float]:
        """Delivery times (s) of a message sent at ``t_send`` (s): [] dropped, two if duplicated."""
        if self._fast and self._start <= t_send < self._end and t_send >= self._last:
            self._fast_n += 1
            self._last = t_send
            return [t_send]
        if not self._start <= t_send < self._end:
            self._resolve(t_send)
            if self._fast and t_send >= self._last:
                self._fast_n += 1
                self._last = t_send
                return [t_send]
        return self._judge(t_send)

    def _judge(self, t: float) -> list[float]:
        # Exactly 8 uniforms per message, in a fixed order, whatever the settings (see module doc).
        rnd = self._rng.random
        u_trans, u_loss, u_drop, u_dup = rnd(), rnd(), rnd(), rnd()
        a1, b1, a2, b2 = rnd(), rnd(), rnd(), rnd()
        f = self._faults
        self._slow_sent += 1

        burst_lost = False
        ge = f.burst
        if ge is not None:
            if self._state == _GOOD:
                burst_lost = u_loss < ge.loss_good
                if u_trans < ge.p:
                    self._state = _BAD
            else:
                burst_lost = u_loss < ge.loss_bad
                if u_trans < ge.r:
                    self._state = _GOOD
        if self._cut:
            self._dropped["cut"] += 1
            return []
        if burst_lost:
            self._dropped["burst"] += 1
            return []
        if u_drop < f.drop:
            self._dropped["bernoulli"] += 1
            return []

        first = self._draw_delay(f, a1, b1)
        if u_dup < f.duplicate:
            self._duplicated += 1
            times = sorted((t + first, t + self._draw_delay(f, a2, b2)))
        else:
            times = [t + first]
        for i, d in enumerate(times):
            if d < self._last:
                if f.reorder:
                    self._reordered += 1
                else:
                    d = times[i] = self._last
            self._last = max(self._last, d)
            self._record_delay(d - t)
        self._slow_delivered += len(times)
        return times

    @staticmethod
    def _draw_delay(f: LinkFaults, u1: float, u2: float) -> float:
        """Delay (s) of one copy from two uniforms in [0, 1), per the module docstring."""
        if f.jitter == 0:
            return f.delay
        if f.distribution == "uniform":
            x = 2.0 * u1 - 1.0
        elif f.distribution == "normal":
            x = math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)
        else:
            x = (4.0 / 3.0) * ((1.0 - u1) ** (-1.0 / 3.0) - 1.5)
        return max(0.0, f.delay + f.jitter * x)

    def _record_delay(self, delay: float) -> None:
        if delay < _HIST_MIN_S:
            self._zero += 1
        else:
            b = _bin_of(delay)
            self._hist[b] = self._hist.get(b, 0) + 1

    def mark_stale(self, n: int = 1) -> None:
        """Count ``n`` messages of this link that the receiver found stale (too old to use)."""
        self._stale += n

    def delay_quantile(self, q: float) -> float | None:
        """Nearest-rank q-quantile (0 < q <= 1) of realised delays (s), from the histogram."""
        zero = self._zero + self._fast_n
        total = zero + sum(self._hist.values())
        if total == 0:
            return None
        rank = max(1, math.ceil(q * total))
        if rank <= zero:
            return 0.0
        seen = zero
        for b in sorted(self._hist):
            seen += self._hist[b]
            if seen >= rank:
                return _bin_centre(b)
        return _bin_centre(max(self._hist))

    def stats(self) -> LinkStats:
        """Snapshot of the counters."""
        return LinkStats(
            sent=self._slow_sent + self._fast_n,
            delivered=self._slow_delivered + self._fast_n,
            dropped=sum(self._dropped.values()),
            duplicated=self._duplicated,
            reordered=self._reordered,
            stale=self._stale,
            dropped_by=dict(self._dropped),
            delay_p50=self.delay_quantile(0.50),
            delay_p95=self.delay_quantile(0.95),
            delay_p99=self.delay_quantile(0.99),
        )
