"""Real-time scheduling of the hardware process (Linux ``SCHED_FIFO``).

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
"""

from __future__ import annotations

import logging
import os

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
