"""Real-time scheduling of the hardware process (Linux ``SCHED_FIFO``), and keeping the
garbage collector's pauses out of every live process's loop (:func:`freeze_startup_heap`).

The ESC link wants a command every millisecond. Under the default scheduler a process that wakes
for that competes with every runnable process on the machine (on a 2-core ODROID or laptop: four
agents, the router, the supervisor) and is often let in a millisecond or more late. A
``SCHED_FIFO`` thread runs as soon as it is runnable, ahead of all ordinary ones. Every thread
of the process gets the policy — the command metronome, the event loop that writes the frames,
and the threads that can hold the interpreter lock the loop needs (a lock holder of ordinary
priority, preempted, would stall the loop: priority inversion) — and threads created later
inherit it. Processes started afterwards (``subprocess``: fork + exec) inherit it too, so start
children first.

It needs privilege: root, ``CAP_SYS_NICE``, or an ``RLIMIT_RTPRIO`` at least the priority (the
systemd unit's ``LimitRTPRIO=``). Without it the process carries on with normal scheduling and
says so once.

:func:`device_priority` is for a process that stands in for separate hardware (the emulated
rig's devices): a real Flight-Ctrl, servo board or Motive never waits for the host's CPU, so
their emulation must not lose its CPU to the host's ordinary processes either. It asks for
``SCHED_FIFO``, else a lower nice value, else nothing — quietly, as an emulator is not the rig.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
from collections.abc import Callable

log = logging.getLogger(__name__)

MAX_PRIORITY = 99


def enter_realtime(priority: int) -> str:
    """Put every thread of this process under ``SCHED_FIFO`` at ``priority`` (1-99); returns
    what was done, for the log and the run summary ("SCHED_FIFO 20", or why not)."""
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority must be 1-{MAX_PRIORITY}, got {priority}")
    if not hasattr(os, "sched_setscheduler") or not os.path.isdir("/proc/self/task"):
        return _normal("SCHED_FIFO is not available on this system")
    param = os.sched_param(priority)
    done = 0
    for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            done += 1
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
        except PermissionError:
            if done:  # partly done: undo, a half real-time process is the inversion above
                leave_realtime()
            return _normal("not permitted (needs root, CAP_SYS_NICE or LimitRTPRIO="
                           f"{priority})")
    log.info("real-time scheduling: SCHED_FIFO priority %d for %d threads", priority, done)
    return f"SCHED_FIFO {priority}"


DEVICE_NICE = -10
"""Nice value of an emulated device's process when ``SCHED_FIFO`` is not permitted (or not
asked for): ahead of the host's ordinary processes (nice 0) in the fair scheduler."""


def device_priority(priority: int, nice: int = DEVICE_NICE) -> str:
    """Every thread of this process under ``SCHED_FIFO`` at ``priority`` (1-99; 0 = do not
    try), or else at nice value ``nice``, or else left alone; returns what was done
    ("SCHED_FIFO 20", "nice -10", "normal (...)"). Never raises on missing privilege and only
    logs at INFO: the emulated devices run either way, only less like separate hardware."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority must be 0-{MAX_PRIORITY}, got {priority}")
    tids = _threads()
    if tids is None:
        log.info("device priority: no per-thread scheduling on this system; left as is")
        return "normal (not available on this system)"
    if priority and hasattr(os, "sched_setscheduler"):
        param = os.sched_param(priority)

        def fifo(tid: int) -> None:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)

        if _set_all(tids, fifo):
            log.info("device priority: SCHED_FIFO %d for %d threads", priority, len(tids))
            return f"SCHED_FIFO {priority}"
    # Linux's nice value is per thread: set it on each one (later threads inherit it).
    if _set_all(tids, lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice)):
        log.info("device priority: nice %d for %d threads", nice, len(tids))
        return f"nice {nice}"
    log.info("device priority: neither SCHED_FIFO %d nor nice %d permitted; normal "
             "scheduling", priority, nice)
    return "normal (not permitted)"


def _threads() -> list[int] | None:
    if not os.path.isdir("/proc/self/task"):
        return None
    return sorted(int(t) for t in os.listdir("/proc/self/task"))


def _set_all(tids: list[int], apply: Callable[[int], None]) -> bool:
    """``apply`` to every thread; False (and every thread given back to normal scheduling) if
    one was refused: half a process raised is an inversion waiting to happen."""
    for tid in tids:
        try:
            apply(tid)
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
        except PermissionError:
            leave_realtime()
            for other in tids:
                with contextlib.suppress(OSError):
                    if os.getpriority(os.PRIO_PROCESS, other) < 0:
                        os.setpriority(os.PRIO_PROCESS, other, 0)
            return False
    return True


def leave_realtime() -> None:
    """Every thread back to normal scheduling."""
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (ProcessLookupError, PermissionError):
            continue


def _normal(why: str) -> str:
    log.warning("real-time scheduling: %s; running with normal scheduling (the 1 kHz ESC "
                "commands may then be late on a busy machine)", why)
    return f"normal ({why})"


def freeze_startup_heap() -> int:
    """Collect once, then move every object allocated so far (imported modules, the Zenoh
    session, configuration: some 50 000) to the collector's permanent generation; returns how
    many. Without it, each full collection of a live process walks all of them, and one did:
    86 ms in the simulated rig's steady state, 17 ms in an agent's (line4, 30 s), every agent
    late for that long. Call it once start-up is over, before the loop."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()

