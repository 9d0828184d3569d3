"""The emulated rig in its own process: the truth datagram codec, the child's life cycle, and
real-time scheduling of the backend (real processes, loopback UDP, pseudo-terminals)."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hardware.realtime import device_priority, enter_realtime, leave_realtime
from hardware.rospo.config import load_rig_config
from hardware.rospo.emulated_process import EmulatedRigProcess, start_emulated_process
from hardware.rospo.rig import RospoRig
from hardware.rospo.truth_link import TruthDatagramError, decode_truth, encode_truth
from hardware.sim.load import Truth

ROOT = Path(__file__).resolve().parents[1]
EMULATED_TOML = ROOT / "deploy" / "rig" / "emulated.toml"
AGENTS = (1, 2, 3, 4)


def a_truth(n: int = 4) -> Truth:
    pts = tuple((0.1 * i, -0.2 * i) for i in range(n))
    return Truth(t=2.5, p_c=(1.0, -2.0), theta=0.7, v_c=(0.1, 0.2), omega=1.3, contacts=pts,
                 contact_velocities=tuple((y, -x) for x, y in pts),
                 z=tuple((x - 0.5, y + 0.5) for x, y in pts), z_c=(0.01, -0.02), m=5.35,
                 J=0.6156)


# --- the datagram codec -------------------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 4, 8])
def test_a_truth_datagram_round_trips_exactly(n: int) -> None:
    truth = a_truth(n)
    at, back = decode_truth(encode_truth(1234.5678, truth))
    assert at == 1234.5678 and back == truth


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b[:5], "shorter than"),
    (lambda b: b"XXXX" + b[4:], "bad magic"),
    (lambda b: b[:4] + bytes([9]) + b[5:], "version 9"),
    (lambda b: b[:5] + bytes([0]) + b[6:], "0 contacts"),
    (lambda b: b[:5] + bytes([5]) + b[6:], "for 5 contacts"),
    (lambda b: b + b"\0" * 8, "for 4 contacts"),
    (lambda b: b[:16] + struct.pack("<d", math.nan) + b[24:], "not finite"),
])
def test_bad_truth_datagrams_are_refused_with_a_reason(mutate, reason: str) -> None:
    with pytest.raises(TruthDatagramError, match=reason):
        decode_truth(mutate(encode_truth(1.0, a_truth())))


def test_a_non_positive_mass_is_refused() -> None:
    with pytest.raises(TruthDatagramError, match="not positive"):
        decode_truth(encode_truth(1.0, dataclasses.replace(a_truth(), m=0.0)))


# --- the child process --------------------------------------------------------------------------

def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purpose (its parent reaps it)
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_child_serves_sends_the_exact_truth_and_stops_on_close() -> None:
    emulated = start_emulated_process(load_rig_config(EMULATED_TOML))
    pid = emulated.pid
    assert pid is not None and alive(pid)
    try:
        assert emulated.config.esc.port.startswith("/dev/")
        assert not emulated.config.needs_emulated_devices()
        deadline = time.monotonic() + 10.0
        while emulated.truth_at(time.monotonic()) is None:
            assert time.monotonic() < deadline, "no truth datagram"
            time.sleep(0.01)
        t1 = emulated.truth_at(time.monotonic())
        time.sleep(0.1)
        t2 = emulated.truth_at(time.monotonic())
        assert t1 is not None and t2 is not None
        assert t2.t > t1.t  # the physics runs in the child
        p = emulated.config.platform
        assert t2.m == p.mass_kg and p.inertia_kg_m2 == t2.J and len(t2.z) == 4
        assert emulated.received >= 20 and not emulated.rejected
    finally:
        emulated.close()
    assert not alive(pid) and emulated.closed
    emulated.close()  # idempotent


def test_bad_datagrams_on_the_truth_socket_are_counted_not_used() -> None:
    emulated = start_emulated_process(load_rig_config(EMULATED_TOML))
    try:
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"garbage", emulated._sock.getsockname())
        deadline = time.monotonic() + 10.0
        while not emulated.rejected:
            assert time.monotonic() < deadline, "the bad datagram was not seen"
            emulated.truth_at(time.monotonic())
            time.sleep(0.01)
        assert any("shorter than" in reason for reason in emulated.rejected)
    finally:
        emulated.close()


def test_the_child_stops_when_its_parent_is_killed(tmp_path: Path) -> None:
    pid_file = tmp_path / "child.pid"
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from pathlib import Path
        from hardware.rospo.config import load_rig_config
        from hardware.rospo.emulated_process import start_emulated_process
        e = start_emulated_process(load_rig_config({str(EMULATED_TOML)!r}))
        Path({str(pid_file)!r}).write_text(str(e.pid))
        time.sleep(60)
        """)], cwd=ROOT)
    try:
        deadline = time.monotonic() + 30.0
        while not pid_file.exists() or not pid_file.read_text():
            assert time.monotonic() < deadline and parent.poll() is None, "no child started"
            time.sleep(0.05)
        child = int(pid_file.read_text())
        assert alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10.0
        while alive(child):
            assert time.monotonic() < deadline, "the emulated rig outlived its parent"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_child_that_cannot_start_is_one_error(tmp_path: Path) -> None:
    cfg = load_rig_config(EMULATED_TOML)
    # The emulated Motive cannot bind a non-local address: the child exits before it is ready.
    bad = dataclasses.replace(cfg, mocap=dataclasses.replace(cfg.mocap, server="192.0.2.1"))
    emulated = EmulatedRigProcess(bad)
    with pytest.raises(RuntimeError, match=r"^emulated rig process: "):
        emulated.start()
    assert emulated.closed


# --- real-time scheduling -----------------------------------------------------------------------

def sched_fifo_permitted() -> bool:
    try:
        result = enter_realtime(1)
    finally:
        leave_realtime()
    return result.startswith("SCHED_FIFO")


def policies() -> dict[int, int]:
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            out[int(tid)] = os.sched_getscheduler(int(tid))
        except ProcessLookupError:
            continue
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO is Linux's")
def test_enter_realtime_sets_every_thread_and_leave_restores_them() -> None:
    if not sched_fifo_permitted():
        result = enter_realtime(20)
        assert result.startswith("normal (not permitted")
        assert set(policies().values()) == {os.SCHED_OTHER}
        return
    try:
        assert enter_realtime(20) == "SCHED_FIFO 20"
        assert set(policies().values()) == {os.SCHED_FIFO}
        assert os.sched_getparam(0).sched_priority == 20
    finally:
        leave_realtime()
    assert set(policies().values()) == {os.SCHED_OTHER}


def test_a_priority_out_of_range_is_refused() -> None:
    for bad in (0, 100):
        with pytest.raises(ValueError, match="1-99"):
            enter_realtime(bad)


def child_policies(pid: int) -> dict[int, tuple[int, int]]:
    """(policy, priority) of every thread of process ``pid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = (os.sched_getscheduler(int(tid)),
                             os.sched_getparam(int(tid)).sched_priority)
        except ProcessLookupError:
            continue
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO is Linux's")
async def test_the_backend_runs_real_time_with_its_emulator_child_not() -> None:
    """The hardware process at the configured priority; the emulated devices' process, started
    before it went real-time, at normal priority (emulated_process says why)."""
    cfg = load_rig_config(EMULATED_TOML)
    assert cfg.esc.realtime_priority > 0  # what `agents up --rig rospo` uses
    permitted = sched_fifo_permitted()
    rig = RospoRig(cfg, AGENTS, arm=False)
    async with rig:
        emulated = rig.emulated
        assert isinstance(emulated, EmulatedRigProcess) and emulated.pid is not None
        threads = policies()
        child = child_policies(emulated.pid)
        if permitted:
            assert rig.realtime == f"SCHED_FIFO {cfg.esc.realtime_priority}"
            # the ESC driver's metronome thread was created afterwards: it inherited it
            assert set(threads.values()) == {os.SCHED_FIFO} and len(threads) >= 2
        else:
            assert rig.realtime is not None and rig.realtime.startswith("normal")
        assert {policy for policy, _ in child.values()} == {os.SCHED_OTHER}
    assert set(policies().values()) == {os.SCHED_OTHER}  # given back on close


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_device_priority_without_real_time_lowers_the_nice_value_or_leaves_it() -> None:
    """``device_priority(0)``: no SCHED_FIFO asked for, a nice value below the host's ordinary
    processes where permitted, else nothing — never an exception. In a child, not to change
    the test process."""
    script = textwrap.dedent("""
        import os, threading
        from hardware.realtime import device_priority
        t = threading.Thread(target=threading.Event().wait, args=(5,), daemon=True)
        t.start()
        result = device_priority(0)
        nices = {os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir("/proc/self/task")}
        policies = {os.sched_getscheduler(int(tid)) for tid in os.listdir("/proc/self/task")}
        print(result, sorted(nices), sorted(policies))
        """)
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result, _, rest = out.stdout.strip().partition(" [")
    if result.startswith("nice"):
        assert result == "nice -10" and rest.startswith("-10]")  # every thread
    else:
        assert result == "normal (not permitted)"
    assert rest.endswith(f"[{os.SCHED_OTHER}]")


def test_a_device_priority_out_of_range_is_refused() -> None:
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="0-99"):
            device_priority(bad)
