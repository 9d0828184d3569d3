"""Who missed a deadline at a safety stop (hardware/rospo/deadlines.py): the rig loop's own
lateness, CPU waits read from the kernel for real processes, and the stop reason of the real
backend when its emulated devices' process stops answering (real processes, pseudo-terminals,
UDP on loopback). Bounds are liveness bounds and ratios, never a fast machine's timings."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from hardware.rospo import esc_protocol as ep
from hardware.rospo.config import RigConfig, load_rig_config
from hardware.rospo.deadlines import (
    CpuWaitProbe,
    EmulatorHealth,
    LoopWatch,
    process_state,
    read_cpu_waits,
    who_missed,
)
from hardware.rospo.emulated_process import EmulatedRigProcess
from hardware.rospo.rig import RospoRig

ROOT = Path(__file__).resolve().parents[1]
EMULATED_TOML = ROOT / "deploy" / "rig" / "emulated.toml"
AGENTS = (1, 2, 3, 4)
LINUX = sys.platform.startswith("linux")

# --- the loop's own lateness ---------------------------------------------------------------------


def test_the_loop_watch_keeps_the_longest_gap_of_the_window() -> None:
    watch = LoopWatch()
    assert watch.longest_gap(5.0, 1.0) == 0.0  # never looked: nothing to blame on the loop
    t = 0.0
    for _ in range(100):
        t += 0.002
        watch.look(t)
    watch.look(t + 0.3)  # a 0.3 s stall ...
    t += 0.3
    for _ in range(100):
        t += 0.002
        watch.look(t)
    assert watch.longest_gap(t, 0.5) == pytest.approx(0.3)  # ... within the window
    assert watch.longest_gap(t, 0.1) < 0.01  # ... not within this one
    assert watch.longest_gap(t + 0.25, 0.1) == pytest.approx(0.25)  # silent since the last look
    watch.look(t + 0.004, behind_s=0.2)  # short gap, but behind its schedule: late all the same
    assert watch.longest_gap(t + 0.004, 0.05) == pytest.approx(0.2)


def test_the_clause_names_our_loop_when_it_did_not_look() -> None:
    text = who_missed("servo board", 0.5, loop_gap_s=0.31, loop_wait_s=0.29, hardware_pid=42)
    assert text == ("our own loop did not look in time: the rig loop was 0.31 s late (hardware "
                    "process pid 42 was not scheduled: a thread of it waited 0.29 s for a CPU)")
    blocked = who_missed("Motive", 0.2, loop_gap_s=0.15, loop_wait_s=0.001, hardware_pid=42)
    assert "was blocked, not starved" in blocked


def test_the_clause_names_the_device_and_what_is_known_of_its_emulator() -> None:
    assert who_missed("servo board", 0.5, loop_gap_s=0.004) == (
        "the servo board did not answer; the rig loop was on time (late by 4 ms at most)")
    starved = who_missed("Motive", 0.2, loop_gap_s=0.003, emulator=EmulatorHealth(
        pid=7, heard_s_ago=0.18, cpu_wait_s=0.17, state="R"))
    assert starved.startswith("Motive did not answer: emulated rig process pid 7 was not "
                              "scheduled (a thread of it waited 0.17 s for a CPU in the last "
                              "0.2 s; last heard from 180 ms ago)")
    assert who_missed("Flight-Ctrl", 1.0, loop_gap_s=0.0, emulator=EmulatorHealth(
        pid=7, exit_code=-9)).startswith(
        "the Flight-Ctrl did not answer: emulated rig process pid 7 exited (status -9)")
    stopped = who_missed("Motive", 0.2, loop_gap_s=0.0, emulator=EmulatorHealth(
        pid=7, heard_s_ago=0.3, cpu_wait_s=0.0, state="T"))
    assert "pid 7 was stopped" in stopped
    running = who_missed("servo board", 0.5, loop_gap_s=0.0, emulator=EmulatorHealth(
        pid=7, heard_s_ago=0.001, cpu_wait_s=0.002, state="S"))
    assert "pid 7 was running" in running  # the process ran: this device of it was silent
    assert "a thread of the hardware process" in who_missed("servo board", 0.5, loop_gap_s=0.0,
                                                            in_process=True)


def test_both_serial_links_silent_at_once_point_at_the_host() -> None:
    both = who_missed("servo board", 0.5, loop_gap_s=0.002, serial_peer=("Flight-Ctrl", 0.5),
                      emulator=EmulatorHealth(pid=7, heard_s_ago=0.001, cpu_wait_s=0.0))
    assert "pid 7 was running" in both
    assert "the Flight-Ctrl was silent too (0.50 s): both serial links at once" in both
    alone = who_missed("servo board", 0.5, loop_gap_s=0.002, serial_peer=("Flight-Ctrl", 0.01))
    assert "silent too" not in alone


# --- the kernel's CPU waits, of real processes -----------------------------------------------------


def test_cpu_waits_of_a_process_that_is_gone_are_unknown_not_an_error() -> None:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert read_cpu_waits(child.pid) is None and process_state(child.pid) is None
    probe = CpuWaitProbe(child.pid)
    probe.sample(0.0)
    assert probe.waited_s(1.0, 0.5) is None


@pytest.mark.skipif(not LINUX or read_cpu_waits(os.getpid()) is None,
                    reason="needs Linux scheduler statistics (/proc/<pid>/task/*/schedstat)")
def test_a_process_sharing_its_cpu_with_a_busy_loop_is_seen_waiting() -> None:
    """Two busy processes pinned to one CPU each wait for it about half the time: the probe
    sees a wait of a sizeable fraction of the window (a machine half as fast waits as much)."""
    cpu = min(os.sched_getaffinity(0))
    spin = (f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\nt = time.monotonic()\n"
            "while time.monotonic() - t < 20: pass\n")
    a = subprocess.Popen([sys.executable, "-c", spin])
    b = subprocess.Popen([sys.executable, "-c", spin])
    try:
        probe = CpuWaitProbe(a.pid, every_s=0.0)
        deadline = time.monotonic() + 10.0
        while read_cpu_waits(a.pid) is None or sum(read_cpu_waits(a.pid).values()) == 0:
            assert time.monotonic() < deadline, "the spinner never ran"
            time.sleep(0.05)
        start = time.monotonic()
        probe.sample(start)
        time.sleep(1.5)
        waited = probe.waited_s(time.monotonic(), 1.0)
        assert waited is not None and waited > 0.2  # ~0.75 s expected
        assert waited <= time.monotonic() - start + 0.1
        assert process_state(a.pid) in ("R", "S")
    finally:
        for p in (a, b):
            p.kill()
            p.wait()


def test_a_stopped_process_is_seen_stopped() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        child.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + 10.0
        while process_state(child.pid) != "T":
            assert time.monotonic() < deadline, "not seen stopped"
            time.sleep(0.02)
    finally:
        child.kill()
        child.wait()


# --- the backend, against its own emulated rig process --------------------------------------------


def quick_config() -> RigConfig:
    """emulated.toml with short ramps; no real-time scheduling (it would make the test process
    SCHED_FIFO; test_emulated_process covers it)."""
    cfg = load_rig_config(EMULATED_TOML)
    # timeouts long enough that a test process starved on a shared machine is not stopped
    # before the devices are
    return dataclasses.replace(
        cfg, esc=dataclasses.replace(cfg.esc, realtime_priority=0),
        safety=dataclasses.replace(cfg.safety, ramp_up_s=0.2, ramp_down_s=0.25,
                                   mocap_timeout_s=1.0, servo_timeout_s=2.0,
                                   telemetry_timeout_s=2.0))


async def tick_until(rig: RospoRig, done: Callable[[], bool], timeout_s: float = 20.0) -> None:
    """Tick the backend open loop (its own excitation) at ~500 Hz until ``done()``."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    k = 0
    while not done():
        assert loop.time() - t0 < timeout_s, f"not reached; stops {rig.stop_reasons}"
        await rig.tick(k, loop.time() - t0, None)
        k += 1
        await asyncio.sleep(0.002)


@pytest.mark.skipif(not LINUX, reason="process states from /proc")
async def test_a_stop_names_the_emulated_process_that_stopped_answering() -> None:
    """Armed, open loop, motors running; the emulated devices' process is then stopped
    (SIGSTOP): the motors stop, and the reason names that process by its pid and says it was
    stopped — the devices did not answer, our loop did."""
    rig = RospoRig(quick_config(), AGENTS, arm=True)
    async with rig:
        emulated = rig.emulated
        assert isinstance(emulated, EmulatedRigProcess) and emulated.pid is not None
        pid = emulated.pid
        assert rig.esc is not None
        await tick_until(rig, lambda: rig.esc is not None and rig.esc.phase is ep.Phase.RUNNING)
        os.kill(pid, signal.SIGSTOP)
        try:
            await tick_until(rig, lambda: bool(rig.stop_reasons))
            _, reason = rig.stop_reasons[0]
            assert f"did not answer: emulated rig process pid {pid} was stopped" in reason
            assert reason.startswith(("mocap: platform untracked for", "servo link silent",
                                      "no motor data from motor"))
            assert rig.halted and rig.esc.phase is not ep.Phase.RUNNING
        finally:
            os.kill(pid, signal.SIGCONT)
