"""CPU of a secured `agents up` line4 run (`--secure`: mutual TLS, access control) against an
unsecured one.

    python benchmarks/secure_cpu.py [--duration 20] [--repeats 2] [--batch 4]

Three set-ups, run in turn `--repeats` times (interleaved, so that a change in the machine's
load hits all three alike):

- `plain`: `agents up` as it is, every process a Zenoh peer (direct links on loopback);
- `clients`: `agents up --run hardware,1,2,3,4`, a split run's set-up on one machine: every
  process a client of the supervisor's router, no TLS — what a secure run routes like;
- `secure`: `agents up --secure DIR`: clients, mutual TLS, the router's access control.

CPU is every process's (the supervisor with its router, the rig, the agents) from the run's
summary, over the run's duration (start-up included: a slight overestimate for all three). Prints
each run and the ratio of the medians, secure to plain (the issue's bound: at most 1.10) and
secure to clients (TLS and access control alone).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from transport.session import free_tcp_port

BOUND = 1.10


def run_once(kind: str, duration: float, batch: int, certs: Path, n: int) -> float:
    """Cores used by every process of one run."""
    port = free_tcp_port()
    extra = {"plain": ["--listen", f"tcp/127.0.0.1:{port}"],
             "clients": ["--listen", f"tcp/127.0.0.1:{port}", "--run", "hardware,1,2,3,4"],
             "secure": ["--listen", f"tls/localhost:{port}", "--secure", str(certs)]}[kind]
    with tempfile.TemporaryDirectory() as d:
        summary = Path(d) / "run.json"
        done = subprocess.run(
            [sys.executable, "-m", "agents", "up", "--topology", "line4", "--duration",
             f"{duration}s", "--batch", str(batch), "--summary", str(summary), "--namespace",
             f"sc{kind}{n}", *extra], capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{kind} run failed: {done.stderr[-2000:]}")
        s = json.loads(summary.read_text())
    total = s["supervisor_cpu_s"] + s["rig"]["cpu_s"] + sum(
        a["cpu_s"] for a in s["agents"].values())
    return total / duration


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=2)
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
