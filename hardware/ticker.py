"""A periodic thread on an absolute schedule, for the rig's 500 Hz ticks and 1 kHz ESC commands.

asyncio alone wakes up to a millisecond late (epoll rounds its timeouts), so a small thread sleeps
until just before each deadline `t0 + j·period - lead` (`time.monotonic()`) and calls `fire()`,
which must only hand off to the event loop and return. After a stall it skips to the next future
deadline: the loop sees one late tick, never a burst.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class PeriodicThread:
    def __init__(self, period_s: float, t0: float, fire: Callable[[], None], *,
                 lead_s: float = 0.0, name: str = "ticker") -> None:
        self._period = period_s
        self._t0 = t0
        self._fire = fire
        self._lead = lead_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def _run(self) -> None:
        j = 0
        monotonic = time.monotonic
        while True:
            target = self._t0 + j * self._period - self._lead
            remaining = target - monotonic()
            while remaining > 0:
                if self._stop.wait(remaining):
                    return
                remaining = target - monotonic()
            if self._stop.is_set():
                return
            try:
                self._fire()
            except RuntimeError:  # the event loop is closed
                return
            j = max(j + 1, math.floor((monotonic() + self._lead - self._t0) / self._period) + 1)
