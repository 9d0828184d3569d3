"""Who missed a deadline, when a safety timeout stops the rig.

A safety timeout (no servo feedback for 0.5 s, the platform untracked for 0.2 s, no motor data
for 1 s) says that *something* was late, not what. Two sides can be: the **device** did not
answer (a hung Arduino, Motive stopped — or, against the emulated rig, the emulator process was
not given a CPU), or **our own loop** did not look in time (the hardware process was not
scheduled, or something blocked its event loop), in which case the answer may be sitting unread
in a buffer. The stop reason says which, from what each side can measure cheaply:

* :class:`LoopWatch` — the rig loop's own lateness over the timeout's window: the longest gap
  between two of its ticks, or how far its ticks fell behind their schedule (the event loop
  serves the device reads, the servo poll and the ticks, so a loop that ticked on time also
  read on time);
* :class:`CpuWaitProbe` — how long a process's threads waited for a CPU (the kernel's
  ``/proc/<pid>/task/<tid>/schedstat`` run-queue time), for our process and for the emulated
  rig's: "was not scheduled" is then a measurement, not a guess;
* :class:`EmulatorHealth` — whether the emulated rig process is alive and when it was last heard
  from (its truth datagrams, every 2 ms).

:func:`who_missed` turns those into the clause after the stop reason, e.g.
``servo link silent (no feedback) for 0.52 s (> 0.5 s): the servo board did not answer:
emulated rig process pid 812 was not scheduled (a thread of it waited 0.41 s for a CPU in the
last 0.5 s; ...); the rig loop was on time (late by 3 ms at most)``.

Nothing here decides a stop or changes a timeout: it only describes one that happened. Every
reading is best effort (a missing ``/proc`` file gives None, never an exception).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass

NOTABLE_GAP_S = 0.01
"""Loop gaps shorter than this are not kept (the tick is 2 ms; a stop needs tenths of a
second)."""

KEEP_S = 10.0
"""History kept, longer than any safety timeout (they are at most 10 s by the configuration)."""

LATE_FRACTION = 0.5
"""A side "missed" the deadline when it was late (loop gap, CPU wait) by at least this fraction
of the timeout: a loop that looked every few ms did look in time, whatever the device did."""


class LoopWatch:
    """When the rig loop last looked (its ticks), and how late it was over the last seconds:
    the gap since the previous look, or the tick's own lateness behind its schedule (ticks
    caught up back to back have short gaps but are late all the same)."""

    def __init__(self, notable_s: float = NOTABLE_GAP_S, keep_s: float = KEEP_S) -> None:
        self._notable = notable_s
        self._keep = keep_s
        self.last: float | None = None
        self._gaps: deque[tuple[float, float]] = deque()  # (end, length) of notable gaps

    def look(self, now: float, behind_s: float = 0.0) -> None:
        last, self.last = self.last, now
        late = max(behind_s, now - last if last is not None else 0.0)
        if late > self._notable:
            self._gaps.append((now, late))
        while self._gaps and self._gaps[0][0] < now - self._keep:
            self._gaps.popleft()

    def longest_gap(self, now: float, window_s: float) -> float:
        """The loop's worst lateness (a gap between looks, or a look behind schedule) that
        overlaps the last ``window_s``, the time since its last look included; 0 before the
        first look."""
        if self.last is None:
            return 0.0
        longest = max(0.0, now - self.last)
        for end, gap in reversed(self._gaps):
            if end < now - window_s:
                break
            longest = max(longest, gap)
        return longest


class CpuWaitProbe:
    """How long the threads of process ``pid`` waited for a CPU (Linux scheduler statistics).

    :meth:`sample` (cheap: one ``/proc`` read per thread, at most every ``every_s``) keeps a
    history; :meth:`waited_s` compares the present with the sample from ``window_s`` ago and
    returns the longest wait of one thread, or None where the kernel does not tell (no
    ``schedstat``, the process gone)."""

    def __init__(self, pid: int, every_s: float = 0.1, keep_s: float = KEEP_S,
                 tids: tuple[int, ...] | None = None) -> None:
        self.pid = pid
        self.tids = tids  # only these threads (e.g. the event loop's), None: all
        self._every = every_s
        self._keep = keep_s
        self._samples: deque[tuple[float, dict[int, int]]] = deque()
        self.available = read_cpu_waits(pid, tids) is not None

    def sample(self, now: float) -> None:
        if not self.available or (self._samples and now - self._samples[-1][0] < self._every):
            return
        waits = read_cpu_waits(self.pid, self.tids)
        if waits is None:
            self.available = False
            return
        self._samples.append((now, waits))
        while len(self._samples) > 1 and self._samples[1][0] <= now - self._keep:
            self._samples.popleft()

    def waited_s(self, now: float, window_s: float) -> float | None:
        if not self.available or not self._samples:
            return None
        current = read_cpu_waits(self.pid, self.tids)
        if current is None:
            return None
        base = self._samples[0][1]
        for t, waits in self._samples:  # the newest sample at or before the window's start
            if t > now - window_s:
                break
            base = waits
        # threads new since the base count from their start (their whole wait is in the window)
        return max((ns - base.get(tid, 0) for tid, ns in current.items()), default=0) / 1e9


def read_cpu_waits(pid: int, tids: tuple[int, ...] | None = None) -> dict[int, int] | None:
    """Run-queue time (ns) of every thread of ``pid`` (or of ``tids`` only; ``schedstat``'s
    second field), or None."""
    folder = f"/proc/{pid}/task"
    if tids is None:
        try:
            names: list[str] = os.listdir(folder)
        except OSError:
            return None
    else:
        names = [str(t) for t in tids]
    out: dict[int, int] = {}
    for tid in names:
        try:
            with open(f"{folder}/{tid}/schedstat", encoding="ascii") as f:
                fields = f.read().split()
            out[int(tid)] = int(fields[1])
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile, or no statistics
    return out or None


@dataclass(frozen=True)
class EmulatorHealth:
    """What the hardware process knows of the emulated rig process at a stop."""

    pid: int | None
    exit_code: int | None = None  # None while it runs
    heard_s_ago: float | None = None  # its newest truth datagram's age, None before the first
    cpu_wait_s: float | None = None  # longest wait of one of its threads for a CPU, in the window
    state: str | None = None  # the kernel's process state letter (R, S, D, T, ...), if known


def who_missed(device: str, limit_s: float, *, loop_gap_s: float,
               loop_wait_s: float | None = None, hardware_pid: int | None = None,
               emulator: EmulatorHealth | None = None, in_process: bool = False,
               serial_peer: tuple[str, float] | None = None) -> str:
    """The clause naming who missed the deadline of a ``limit_s`` timeout on ``device``
    ("servo board", "Motive", "Flight-Ctrl"): our rig loop, when it went at least
    :data:`LATE_FRACTION` of the timeout without looking; else the device, with what is known
    of the emulator that plays it (``emulator``; ``in_process``: threads of this process).

    ``serial_peer``: (name, seconds silent) of the other serial device. Both serial links
    silent at once, while their devices' process ran, points at the host's own tty layer: the
    kernel hands serial (and pty) input to its readers from worker threads of ordinary
    priority, which a loaded machine can keep off the CPU for tenths of a second, whatever the
    priority of the processes at either end (measured here: a pty between two SCHED_FIFO
    threads, p99 55-73 ms at load 12; loopback UDP 0.2 ms)."""
    late = LATE_FRACTION * limit_s
    pid = f"hardware process pid {hardware_pid}" if hardware_pid is not None else "the hardware process"
    if loop_gap_s >= late:
        text = f"our own loop did not look in time: the rig loop was {loop_gap_s:.2f} s late ({pid}"
        if loop_wait_s is not None:
            text += (f" was not scheduled: a thread of it waited {loop_wait_s:.2f} s for a CPU"
                     if loop_wait_s >= late else
                     f" was blocked, not starved: its longest wait for a CPU {_ms(loop_wait_s)}")
        return text + ")"
    loop = f"the rig loop was on time (late by {_ms(loop_gap_s)} at most)"
    peer = ""
    if serial_peer is not None and serial_peer[1] >= late:
        peer = (f"; {_the(serial_peer[0])} was silent too ({serial_peer[1]:.2f} s): both serial "
                f"links at once, the host's tty delivery (kernel worker threads of ordinary "
                f"priority) is the likely holdup")
    if in_process:
        return (f"{_the(device)} did not answer (the emulated {device}: a thread of the hardware "
                f"process){peer}; {loop}")
    if emulator is None:
        return f"{_the(device)} did not answer{peer}; {loop}"
    name = f"emulated rig process pid {emulator.pid}" if emulator.pid is not None \
        else "the emulated rig process"
    if emulator.exit_code is not None:
        return (f"{_the(device)} did not answer: {name} exited (status {emulator.exit_code}); "
                f"{loop}")
    facts = []
    if emulator.cpu_wait_s is not None:
        facts.append(f"a thread of it waited {emulator.cpu_wait_s:.2f} s for a CPU in the last "
                     f"{limit_s:g} s")
    if emulator.heard_s_ago is not None:
        facts.append(f"last heard from {_ms(emulator.heard_s_ago)} ago")
    if emulator.state in ("T", "t"):
        state = "was stopped (by a signal or a debugger)"
    elif emulator.cpu_wait_s is not None and emulator.cpu_wait_s >= late:
        state = "was not scheduled"
    elif emulator.heard_s_ago is not None and emulator.heard_s_ago >= late:
        state = "was silent altogether, not waiting for a CPU"
    else:
        state = "was running"
    detail = f" ({'; '.join(facts)})" if facts else ""
    return f"{_the(device)} did not answer: {name} {state}{detail}{peer}; {loop}"


def process_state(pid: int) -> str | None:
    """The kernel's state letter of process ``pid`` (``/proc/<pid>/stat``), None if unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0] if fields else None


def _the(device: str) -> str:
    """"the servo board", "the Flight-Ctrl", but "Motive" (a name)."""
    return device if device == "Motive" else f"the {device}"


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.0f} ms" if seconds < 1.0 else f"{seconds:.2f} s"
