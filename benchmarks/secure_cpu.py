"""CPU of a secured `agents up` line4 run (`--secure`: mutual TLS, access control) against an
unsecured one.

    python benchmarks/secure_cpu.py [--duration 40] [--repeats 3] [--batch 4]

Three set-ups, run in turn `--repeats` times (interleaved, so that a change in the machine's
load hits all three alike):

- `plain`: `agents up` as it is, every process a Zenoh peer (direct links on loopback);
- `clients`: `agents up --run hardware,1,2,3,4`, a split run's set-up on one machine: every
  process a client of the supervisor's router, no TLS — what a secure run routes like;
- `secure`: `agents up --secure DIR`: clients, mutual TLS, the router's access control.

CPU is the steady state of the run's whole process tree (the supervisor with its router, the
rig, the agents, every thread): user + system time from /proc, sampled once every process has
been up for `WARMUP_S` and again `MARGIN_S` before the run's end, over the wall time between.
Start-up (interpreter, imports, TLS handshakes) is left out: it is a fixed cost of a second or
two per process that would otherwise weigh 10-20 % of a 20 s run and vary with the machine's
load. Prints each run and the ratio of the medians, secure to plain (the issue's bound: at most
1.10) and secure to clients (TLS and access control alone).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from transport.session import free_tcp_port

BOUND = 1.10
PROCESSES = 6  # supervisor, rig, four agents
WARMUP_S = 4.0
MARGIN_S = 3.0
TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _stat(pid: str) -> tuple[int, float] | None:
    """(parent pid, user + system CPU s) of a live process, None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # the name may hold spaces and parentheses
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def tree_cpu(root: int) -> tuple[int, float]:
    """(number of processes, their CPU s) of `root` and all its descendants."""
    stats = {int(p): s for p in os.listdir("/proc") if p.isdigit() and (s := _stat(p))}
    members, frontier = {root}, [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, _) in stats.items():
            if ppid == parent and pid not in members:
                members.add(pid)
                frontier.append(pid)
    return len(members & stats.keys()), sum(stats[p][1] for p in members if p in stats)


def run_once(kind: str, duration: float, batch: int, certs: Path, n: int) -> float:
    """Cores used by every process of one run, in its steady state."""
    port = free_tcp_port()
    extra = {"plain": ["--listen", f"tcp/127.0.0.1:{port}"],
             "clients": ["--listen", f"tcp/127.0.0.1:{port}", "--run", "hardware,1,2,3,4"],
             "secure": ["--listen", f"tls/localhost:{port}", "--secure", str(certs)]}[kind]
    cmd = [sys.executable, "-m", "agents", "up", "--topology", "line4", "--duration",
           f"{duration}s", "--batch", str(batch), "--namespace", f"sc{kind}{n}", *extra]
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        try:
            while tree_cpu(proc.pid)[0] < PROCESSES:
                if proc.poll() is not None:
                    break
                time.sleep(0.1)
            time.sleep(WARMUP_S)
            t0, (_, c0) = time.monotonic(), tree_cpu(proc.pid)
            time.sleep(max(duration - WARMUP_S - MARGIN_S, 1.0))
            t1, (alive, c1) = time.monotonic(), tree_cpu(proc.pid)
            code = proc.wait(timeout=duration + 60)
        finally:
            if proc.poll() is None:
                proc.kill()
        if code != 0 or alive < PROCESSES:
            err.seek(0)
            sys.exit(f"{kind} run failed (exit {code}, {alive} processes at the last sample): "
                     f"{err.read()[-2000:]}")
    return (c1 - c0) / (t1 - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=4)
    args = ap.parse_args()
    from agents.apps.certs import make

    cores: dict[str, list[float]] = {"plain": [], "clients": [], "secure": []}
    with tempfile.TemporaryDirectory() as d:
        certs = Path(d) / "certs"
        make(certs, 4, ("localhost", "127.0.0.1"))
        for n in range(args.repeats):
            for kind in cores:
                cores[kind].append(run_once(kind, args.duration, args.batch, certs, n))
                print(f"run {n + 1} {kind:8s} {cores[kind][-1]:.3f} cores", flush=True)
    med = {k: statistics.median(v) for k, v in cores.items()}
    print("median cores: " + ", ".join(f"{k} {v:.3f}" for k, v in med.items()))
    ratio = med["secure"] / med["plain"]
    print(f"secure / plain = {ratio:.3f} ({100 * (ratio - 1):+.1f} % CPU; bound "
          f"{100 * (BOUND - 1):+.0f} %: {'met' if ratio <= BOUND else 'NOT met'}); "
          f"secure / clients = {med['secure'] / med['clients']:.3f} (TLS and access control "
          f"alone); clients / plain = {med['clients'] / med['plain']:.3f} (routing everything "
          "through the router)")


if __name__ == "__main__":
    main()
