"""Stopping a live run on a loaded machine: Ctrl-C, and a SIGKILLed supervisor.

    python benchmarks/stop_under_load.py [--busy 3] [--runs 2]

Starts `agents up --topology line4 --record` beside `--busy` busy loops (one `while True: pass`
process each), lets it run 8 s, then sends SIGINT (what Ctrl-C does) or SIGKILL to the
supervisor and prints, per run: how long until no process of the run was left, and how much of
the recording reads back (messages, and the log time of the last one relative to the signal).
The issue's bounds: all gone within 2 s after Ctrl-C, no orphan 3 s after a SIGKILL, the
recording readable to within 1 s of the kill.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agents.formats.recording import read_recording
from transport.session import free_tcp_port


def processes_of(namespace: str) -> list[int]:
    """Our processes of the run: their command line names its namespace."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if namespace.encode() in cmd and b"agents" in cmd:
            pids.append(int(entry.name))
    return pids


def one_run(sig: signal.Signals, index: int, workdir: Path) -> str:
    ns = f"stopbench{index}"
    record = workdir / f"{ns}.mcap"
    up = subprocess.Popen([sys.executable, "-m", "agents", "up", "--topology", "line4",
                           "--duration", "0", "--record", str(record), "--namespace", ns,
                           "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(8.0)
    started, signalled_at = time.monotonic(), time.time()
    up.send_signal(sig)
    while processes_of(ns) and time.monotonic() - started < 30.0:
        time.sleep(0.02)
    gone_s = time.monotonic() - started
    left = processes_of(ns)
    up.wait(timeout=30)
    count, last_ns = 0, 0
    try:
        for _topic, log_ns, _msg in read_recording(record):
            count += 1
            last_ns = max(last_ns, log_ns)
        readable = (f"{count} messages, the last {signalled_at - last_ns / 1e9:+.2f} s "
                    f"before the signal")
    except Exception as exc:  # the benchmark reports whatever the reader says
        readable = f"unreadable: {exc}"
    return (f"{sig.name:8s} all gone after {gone_s:.2f} s"
            + (f" (LEFT: {left})" if left else "") + f"; recording: {readable}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=3, help="busy loops beside the run")
    ap.add_argument("--runs", type=int, default=2, help="runs per signal")
    args = ap.parse_args()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    try:
        with tempfile.TemporaryDirectory() as d:
            index = 0
            for sig in (signal.SIGINT, signal.SIGKILL):
                for _ in range(args.runs):
                    print(one_run(sig, index, Path(d)), flush=True)
                    index += 1
    finally:
        for p in busy:
            p.kill()


if __name__ == "__main__":
    main()
