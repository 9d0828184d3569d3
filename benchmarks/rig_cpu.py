"""CPU of the hardware process (simulated rig) in a live line4 run, per batch size.

    python benchmarks/rig_cpu.py [--duration 30] [--batches 1,4,8] [--sim ideal] [--runs 1]

Runs `agents up --topology line4 --batch B` (this interpreter's install) and reads the hardware
process's CPU from /proc over a steady window of the run (start-up and shutdown left out): the
cores of the whole process and of its main thread (the event loop: physics, messages, publishing),
and CPU microseconds per tick. The rig's own late ticks come from the run summary. Run it from
outside the source tree to measure a compiled install (`cd /tmp && .../python .../rig_cpu.py`):
there the simulated rig's physics, the codec and the Zenoh bridge are compiled (setup.py), the
hardware process's own loop is not.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from transport.session import free_tcp_port

RATE_HZ = 500.0
WARM_S = 6.0
"""Imports, the router, Zenoh discovery, the agents' liveliness and the rig's first ticks."""


def thread_cpu_s(pid: int) -> dict[int, float]:
    """User + system CPU (s) of every thread of a live process, by thread id."""
    out = {}
    hz = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            out[int(task.name)] = (int(fields[11]) + int(fields[12])) / hz
    return out


def find_rig(supervisor: int, timeout_s: float) -> int:
    """The pid of the hardware process among the supervisor's children."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for task in Path(f"/proc/{supervisor}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                for child in task.read_text().split():
                    words = Path(f"/proc/{child}/cmdline").read_text().split("\0")
                    if "hardware" in words:
                        return int(child)
        time.sleep(0.1)
    raise SystemExit("no hardware process under agents up")


def measure(duration: float, batch: int, sim: str) -> dict[str, float]:
    """The rig's cores (process, main thread), µs per tick and late-tick share over a steady
    window of one `agents up` run."""
    if duration < WARM_S + 8.0:
        raise SystemExit(f"--duration must be at least {WARM_S + 8.0:.0f} s")
    with tempfile.TemporaryDirectory() as d:
        summary = Path(d) / "run.json"
        proc = subprocess.Popen([sys.executable, "-m", "agents", "up", "--topology", "line4",
                                 "--duration", f"{duration}s", "--batch", str(batch), "--sim", sim,
                                 "--summary", str(summary), "--namespace", f"rigcpu{batch}",
                                 "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rig = find_rig(proc.pid, WARM_S)
        time.sleep(max(0.0, WARM_S - 1.0))
        window = duration - WARM_S - 3.0
        start, t0 = thread_cpu_s(rig), time.monotonic()
        time.sleep(window)
        end, elapsed = thread_cpu_s(rig), time.monotonic() - t0
        if proc.wait() != 0:
            raise SystemExit(f"agents up --batch {batch} failed")
        rig_summary = json.loads(summary.read_text()).get("rig") or {}
    used = sum(c - start.get(tid, 0.0) for tid, c in end.items())
    main = end.get(rig, 0.0) - start.get(rig, 0.0)
    ticks = rig_summary.get("ticks") or 0
    return {"cores": used / elapsed, "main": main / elapsed, "us_per_tick": 1e6 * used / (elapsed * RATE_HZ),
            "late_pct": 100.0 * (rig_summary.get("late_ticks") or 0) / max(1, ticks)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of each run")
    ap.add_argument("--batches", default="1,4,8")
    ap.add_argument("--sim", default="ideal", choices=("ideal", "rospo"))
    ap.add_argument("--runs", type=int, default=1, help="runs of each batch size, interleaved")
    args = ap.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    for run in range(args.runs):
        for batch in batches:
            r = measure(args.duration, batch, args.sim)
            print(f"run {run + 1} --sim {args.sim} --batch {batch}: rig {r['cores']:.3f} cores "
                  f"(main thread {r['main']:.3f}), {r['us_per_tick']:.0f} µs CPU per tick, "
                  f"{r['late_pct']:.2f} % of its ticks late", flush=True)


if __name__ == "__main__":
    main()
