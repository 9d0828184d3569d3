"""Tick rate, late ticks and CPU share of the hardware process with the simulated rig.

Opens a Zenoh router on a free loopback port, runs the hardware process (``hardware.process``)
as a child process with ``--rig sim`` for ``--seconds`` of rig time without waiting for agents,
listens to everything it publishes, and prints:

* the tick rate seen by a subscriber (measurements of agent 1 per second of receive time) and
  the spread of the intervals between consecutive ticks;
* late ticks (published more than half a period after their deadline) as the process counts them;
* the process's CPU share while ticking (CPU seconds between its first and last status over the
  rig time between them) and over its whole life (``wait4`` rusage over wall time, start-up
  included);
* publish -> receive latency of the measurements (``wall`` stamp vs the subscriber's clock).

    python benchmarks/hardware_tick.py --seconds 10 [--rate 500] [--profile rospo] [--agents 4]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

from transport import codec, keys
from transport.bridge import Received, subscribe_to_queue
from transport.session import (
    free_tcp_port,
    open_session,
    peer_config,
    router_config,
    tcp_endpoint,
    wait_for_router,
)

REPO = Path(__file__).resolve().parents[1]


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))]


async def measure(seconds: float, rate_hz: float, profile: str, n_agents: int) -> None:
    ns = f"bench-hw-{uuid.uuid4().hex[:8]}"
    endpoint = tcp_endpoint(free_tcp_port())
    loop = asyncio.get_running_loop()
    meas_rx: list[tuple[int, int, float]] = []  # (k, rx ns, wall s)
    statuses: list[dict] = []

    def on_sample(item: Received) -> None:
        kind, agent = keys.parse_key(ns, item.key)
        if kind == "meas" and agent == 1:
            msg = codec.decode_batch("meas", item.payload)[-1]
            meas_rx.append((msg["k"], item.rx_ns, msg["wall"]))
        elif kind == "status":
            statuses.append(codec.decode("status", item.payload))

    with open_session(router_config([endpoint])), open_session(peer_config([endpoint])) as peer:
        assert wait_for_router(peer, 10.0), "no router"
        sub = subscribe_to_queue(peer, keys.all_keys_wildcard(ns), loop, on_sample)
        opts = {"namespace": ns, "connect": (endpoint,), "rate_hz": rate_hz,
                "agents": tuple(range(1, n_agents + 1)), "sim_profile": profile,
                "duration_s": seconds, "wait_for_agents": False}
        code = ("import sys\nfrom hardware.process import HardwareOptions, main\n"
                f"sys.exit(main(HardwareOptions(**{opts!r})))\n")
        started = time.monotonic()
        child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
        _, wait_status, usage = await loop.run_in_executor(None, os.wait4, child.pid, 0)
        wall = time.monotonic() - started
        child.returncode = os.waitstatus_to_exitcode(wait_status)
        await asyncio.sleep(0.3)
        sub.close()

    if child.returncode != 0 or not statuses or len(meas_rx) < 2:
        print(f"hardware process exited with {child.returncode}; {len(meas_rx)} measurements, "
              f"{len(statuses)} statuses received")
        return
    final = statuses[-1]
    running = [s for s in statuses if s.get("state") == "running"]
    ticks, late = final["ticks"], final["late_ticks"]
    span_s = (meas_rx[-1][1] - meas_rx[0][1]) / 1e9
    intervals_ms = [(b[1] - a[1]) / 1e6 for a, b in itertools.pairwise(meas_rx)]
    latency_ms = [(rx / 1e9 - w) * 1e3 for _, rx, w in meas_rx]
    ks = [k for k, _, _ in meas_rx]
    gap_list = [(a, b) for a, b in itertools.pairwise(ks) if b != a + 1]
    gaps = len(gap_list)
    print(f"sim profile {profile!r}, {n_agents} agents, {rate_hz:g} Hz for {seconds:g} s of rig time")
    print(f"ticks published: {ticks} (expected {round(seconds * rate_hz)}); received for agent 1: "
          f"{len(meas_rx)} (first k {ks[0]}), gaps in k: {gaps}"
          + (f", first {gap_list[:5]}" if gaps else ""))
    print(f"tick rate seen by a subscriber: {(len(meas_rx) - 1) / span_s:.1f} Hz; interval p50 "
          f"{percentile(intervals_ms, 50):.3f} ms, p99 {percentile(intervals_ms, 99):.3f} ms, "
          f"max {max(intervals_ms):.3f} ms")
    print(f"late ticks (> {500 / rate_hz:.2f} ms after the deadline): {late} = "
          f"{100.0 * late / max(1, ticks):.3f} %")
    if len(running) >= 2:
        cpu = running[-1]["cpu_s"] - running[0]["cpu_s"]
        rig_s = running[-1]["t"] - running[0]["t"]
        print(f"CPU share while ticking: {100.0 * cpu / rig_s:.1f} % of one core "
              f"({1e6 * cpu / max(1, running[-1]['ticks'] - running[0]['ticks']):.0f} µs per tick)")
    total_cpu = usage.ru_utime + usage.ru_stime
    print(f"CPU over the process's life: {total_cpu:.2f} s in {wall:.2f} s wall = "
          f"{100.0 * total_cpu / wall:.1f} % (start-up included)")
    print(f"publish -> receive latency of meas: p50 {percentile(latency_ms, 50):.3f} ms, "
          f"p99 {percentile(latency_ms, 99):.3f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="rig time to run (s)")
    parser.add_argument("--rate", type=float, default=500.0, help="tick rate (Hz)")
    parser.add_argument("--profile", choices=("ideal", "rospo"), default="ideal")
    parser.add_argument("--agents", type=int, default=4)
    args = parser.parse_args()
    asyncio.run(measure(args.seconds, args.rate, args.profile, args.agents))


if __name__ == "__main__":
    main()
