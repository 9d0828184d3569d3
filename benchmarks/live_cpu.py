"""CPU of the live system against a bare messaging skeleton, in one run.

    python benchmarks/live_cpu.py [--duration 20] [--batches 1,4,8] [--one-thread-skeleton]

The skeleton is line4 with no estimator: a Zenoh router, a rig process that publishes one
msgpack measurement per agent per tick at 500 Hz, and four processes that each take their
measurement and their neighbours' shares and publish one share per tick — what a
one-message-per-tick design costs before any estimation. Then `agents up --topology line4` for
each batch size. Both are measured the same way, from /proc, over a steady window of their run
(start-up and shutdown left out): the cores all their processes used together (CPU seconds over
wall seconds), and the ratio to the skeleton. The issue's bound: line4 at most half of the
skeleton. The skeleton runs before and after the `agents up` runs; their mean is the reference.
`agents up` runs Zenoh on one thread per process (transport.session.ONE_IO_THREAD), the skeleton
with Zenoh's defaults, as the issue measured it; `--one-thread-skeleton` also runs the skeleton as
`agents up` runs Zenoh, for the ratio that leaves that setting out.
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
from typing import Any

from transport.session import ONE_IO_THREAD, free_tcp_port

RATE_HZ = 500.0
LINE4 = {1: (2,), 2: (1, 3), 3: (2, 4), 4: (3,)}


def _session(endpoint: str, mode: str) -> Any:
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    key = "listen/endpoints" if mode == "router" else "connect/endpoints"
    config.insert_json5(key, json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def role_router(endpoint: str, duration: float) -> None:
    with _session(endpoint, "router"):
        time.sleep(duration)


def role_rig(endpoint: str, duration: float) -> None:
    import msgpack

    with _session(endpoint, "peer") as s:
        pubs = {a: s.declare_publisher(f"skel/rig/meas/{a}") for a in LINE4}
        time.sleep(1.0)
        period, t0, k = 1.0 / RATE_HZ, time.monotonic() + 0.1, 0
        while k * period < duration:
            wait = t0 + k * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            for pub in pubs.values():
                pub.put(msgpack.packb({"v": 1, "k": k, "t": k * period, "f": [0.1, 0.2],
                                       "vel": [0.01, 0.02], "tau": 0.0, "wall": time.time()}))
            k += 1


def role_agent(endpoint: str, duration: float, agent: int) -> None:
    import queue

    import msgpack
    import zenoh

    with _session(endpoint, "peer") as s:
        pub = s.declare_publisher(f"skel/agent/{agent}/share")
        rings = [s.declare_subscriber(f"skel/agent/{j}/share", zenoh.handlers.RingChannel(64))
                 for j in LINE4[agent]]
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        _meas = s.declare_subscriber(f"skel/rig/meas/{agent}",
                                     lambda sample: inbox.put(sample.payload.to_bytes()))
        end = time.monotonic() + duration + 2.0
        while time.monotonic() < end:
            try:
                meas = msgpack.unpackb(inbox.get(timeout=0.1))
            except queue.Empty:
                continue
            shares = []
            for ring in rings:
                sample = ring.try_recv()
                while sample is not None:
                    shares.append(msgpack.unpackb(sample.payload.to_bytes()))
                    sample = ring.try_recv()
            pub.put(msgpack.packb({"v": 1, "k": meas["k"], "t": meas["t"], "vel": meas["vel"],
                                   "deg": len(LINE4[agent]), "zij": {}, "z": None, "xf": None,
                                   "xeta": None, "omega": None}))


def cpu_s(pid: int) -> float:
    """User + system CPU of a live process (s)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def skeleton(duration: float, one_thread: bool = False) -> float:
    """Cores used by the skeleton's processes over its ticking time; `one_thread`: with Zenoh on
    one thread per process, as `agents up` runs it (transport.session.ONE_IO_THREAD)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    me = [sys.executable, __file__, "--endpoint", endpoint, "--duration", str(duration)]
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if one_thread:
        env["ZENOH_RUNTIME"] = ONE_IO_THREAD
    procs = [subprocess.Popen([*me, "--role", "router"], env=env)]
    time.sleep(0.5)
    procs += [subprocess.Popen([*me, "--role", "agent", "--agent", str(a)], env=env)
              for a in LINE4]
    procs.append(subprocess.Popen([*me, "--role", "rig"], env=env))
    time.sleep(1.1)  # the rig starts ticking after 1 s
    start = [cpu_s(p.pid) for p in procs]
    time.sleep(duration * 0.8)
    used = sum(cpu_s(p.pid) - c for p, c in zip(procs, start, strict=True))
    for p in procs:
        p.kill()
        p.wait()
    return used / (duration * 0.8)


def process_tree(pid: int) -> list[int]:
    """`pid` and all its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                todo += [int(c) for c in task.read_text().split()]
    return out


def tree_cpu_s(pids: list[int]) -> dict[int, float]:
    out = {}
    for pid in pids:
        with contextlib.suppress(OSError):
            out[pid] = cpu_s(pid)
    return out


def agents_up(duration: float, batch: int, python: str = sys.executable
              ) -> tuple[dict[str, float], dict]:
    """Cores used by each process of `agents up` line4 (the router is the supervisor's) over a
    steady window of its run — start-up and shutdown left out, as for the skeleton — and the
    run's summary; `python`: the interpreter (and so the installation) that runs it."""
    warm = 5.0  # imports, router, Zenoh discovery and the rig's first ticks
    if duration < warm + 6.0:
        raise SystemExit(f"--duration must be at least {warm + 6.0:.0f} s")
    with tempfile.TemporaryDirectory() as d:
        summary = Path(d) / "run.json"
        proc = subprocess.Popen([python, "-m", "agents", "up", "--topology", "line4",
                                 "--duration", f"{duration}s", "--batch", str(batch), "--summary",
                                 str(summary), "--namespace", f"cpu{batch}", "--listen",
                                 f"tcp/127.0.0.1:{free_tcp_port()}"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(warm)
        window = duration - warm - 3.0
        start = tree_cpu_s(process_tree(proc.pid))
        names = {}
        for pid in start:
            with contextlib.suppress(OSError):
                names[pid] = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
        t0 = time.monotonic()
        time.sleep(window)
        end = tree_cpu_s(list(start))
        elapsed = time.monotonic() - t0
        if proc.wait() != 0 or len(end) < len(start):
            raise SystemExit(f"agents up --batch {batch} failed or lost a process")
        s = json.loads(summary.read_text())
    cores = {_role(p, proc.pid, cmd): (end[p] - start[p]) / elapsed for p, cmd in names.items()}
    return cores, s


def _role(pid: int, supervisor: int, cmdline: str) -> str:
    if pid == supervisor:
        return "supervisor"
    words = cmdline.split()
    if "hardware" in words:
        return "rig"
    if "agent" in words:
        return f"agent {words[words.index('agent') + 1]}"
    return " ".join(words[:3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--batches", default="1,4,8")
    ap.add_argument("--one-thread-skeleton", action="store_true",
                    help="also run the skeleton with Zenoh on one thread per process")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--agent", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "router":
        return role_router(args.endpoint, args.duration + 5.0)
    if args.role == "rig":
        return role_rig(args.endpoint, args.duration)
    if args.role == "agent":
        return role_agent(args.endpoint, args.duration, args.agent)
    # The skeleton before and after the runs, their mean the reference: on these machines its
    # CPU has varied by a third between two runs minutes apart.
    first = skeleton(args.duration)
    print(f"skeleton (one message per agent per tick, no estimator): {first:.2f} cores",
          flush=True)
    runs = [(batch, *agents_up(args.duration, batch))
            for batch in (int(b) for b in args.batches.split(","))]
    again = skeleton(args.duration)
    skel = 0.5 * (first + again)
    print(f"skeleton again: {again:.2f} cores; the reference below is their mean, {skel:.2f}",
          flush=True)
    if args.one_thread_skeleton:
        tuned = skeleton(args.duration, one_thread=True)
        ratios = ", ".join(f"{sum(c.values()) / tuned:.2f}" for _, c, _ in runs)
        print(f"the skeleton with Zenoh on one thread per process, as agents up runs it: "
              f"{tuned:.2f} cores; the runs below are {ratios} of it", flush=True)
    for batch, cores, s in runs:
        total = sum(cores.values())
        lat = [a["latency_ms"]["p99"] for a in s["agents"].values()]
        age = [(a.get("age_ms") or {}).get("p99") or 0.0 for a in s["agents"].values()]
        late = [round(100 * a["late_ticks"] / max(1, a.get("ticks") or 1)) for a in
                s["agents"].values()]
        agents = " ".join(f"{v:.3f}" for k, v in sorted(cores.items()) if k.startswith("agent"))
        print(f"agents up line4 --batch {batch}: {total:.2f} cores, {total / skel:.2f} of the "
              f"skeleton; supervisor {cores.get('supervisor', 0.0):.3f}, rig "
              f"{cores.get('rig', 0.0):.3f}, agents {agents}; p99 latency "
              f"{max(v for v in lat if v is not None):.1f} ms (measurement age {max(age):.1f} ms);"
              f" late % {late}", flush=True)

if __name__ == "__main__":
    main()
