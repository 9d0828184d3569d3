"""The live system's timing on this machine: `agents up` on line4 at 500 Hz with the ideal sim rig.

    python benchmarks/live_latency.py [--duration 60]

Two runs. The first, as `agents up` runs by default (no recording), gives the timing: per agent
the ticks whose share and estimate went out more than one tick after the measurement was
published, the measurement→publication latency p50/p99, and CPU as a share of one core; the
hardware process's late ticks. The second records (`--record`, every message of the run to MCAP
in the supervisor, which costs CPU on a 2-core machine) and compares the live estimates with an
offline replay of the recorded measurements (same ticks, faults off), and reports the live errors
against truth at the last tick.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

from agents.formats.recording import read_recording
from transport.session import free_tcp_port


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--topology", default="line4")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        summary, record, offline = Path(d) / "run.json", Path(d) / "run.mcap", Path(d) / "off.csv"
        ns = "bench"
        base = [sys.executable, "-m", "agents", "up", "--topology", args.topology,
                "--duration", f"{args.duration}s", "--summary", str(summary), "--namespace", ns]
        subprocess.run([*base, "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"], check=True,
                       capture_output=True)
        s = json.loads(summary.read_text())
        print(f"agents up --topology {args.topology}, {args.duration:g} s at "
              f"{s['config']['rate_hz']:g} Hz, {s['ticks']} ticks (no recording)")
        print("| agent | late ticks | latency p50 ms | latency p99 ms | CPU (% of a core) |")
        print("|---|---|---|---|---|")
        for a, e in s["agents"].items():
            ticks = e.get("ticks") or s["ticks"]
            lat = e["latency_ms"] or {}
            print(f"| {a} | {100 * e['late_ticks'] / ticks:.2f} % | {lat.get('p50', 0):.2f} | "
                  f"{lat.get('p99', 0):.2f} | {100 * (e['cpu_s'] or 0) / args.duration:.1f} % |")
        rig = s["rig"]
        print(f"hardware process: {rig['late_ticks']} of {rig['ticks']} ticks late "
              f"({100 * rig['late_ticks'] / max(rig['ticks'], 1):.2f} %), CPU "
              f"{100 * (rig.get('cpu_s') or 0) / args.duration:.1f} %; supervisor CPU "
              f"{100 * s.get('supervisor_cpu_s', 0) / args.duration:.1f} %")

        subprocess.run([*base, "--record", str(record), "--listen",
                        f"tcp/127.0.0.1:{free_tcp_port()}"], check=True, capture_output=True)
        s = json.loads(summary.read_text())
        late = [100 * e["late_ticks"] / (e.get("ticks") or s["ticks"]) for e in s["agents"].values()]
        p99 = [(e["latency_ms"] or {}).get("p99") or 0 for e in s["agents"].values()]
        print(f"\nwith --record: late ticks {max(late):.2f} % (worst agent), latency p99 "
              f"{max(p99):.2f} ms, supervisor CPU {100 * s.get('supervisor_cpu_s', 0) / args.duration:.1f} %")
        subprocess.run([sys.executable, "-m", "agents", "replay", str(record), "--topology",
                        args.topology, "--out", str(offline)], check=True, capture_output=True)
        off: dict[tuple[int, int], list[str]] = {}
        for line in offline.read_text().splitlines()[1:]:
            r = line.split(",")
            off[(int(r[1]), round(float(r[0]) * 500))] = r
        diffs = {"omega": [], "z": [], "J": [], "m": []}
        for topic, _, msg in read_recording(record):
            if not topic.endswith("/estimate") or msg.get("final") or msg.get("m") is None:
                continue
            agent = int(topic.split("/")[-2])
            r = off.get((agent, msg["k"]))
            if r is None or not r[8]:
                continue
            diffs["omega"].append(abs(msg["omega"] - float(r[2])))
            diffs["z"].append(math.hypot(msg["z"][0] - float(r[3]), msg["z"][1] - float(r[4])))
            diffs["J"].append(abs(msg["J"] / float(r[7]) - 1))
            diffs["m"].append(abs(msg["m"] / float(r[8]) - 1))
        if diffs["omega"]:
            print("live vs offline replay of the recording (same ticks, once all stages run): "
                  f"max |Δω| {max(diffs['omega']):.2e} rad/s, max |Δz_i| "
                  f"{max(diffs['z']):.2e} m, max ΔJ/J {max(diffs['J']):.2e}, "
                  f"max Δm/m {max(diffs['m']):.2e} over {len(diffs['omega'])} estimates")
        errs = {a: e["error"] for a, e in s["agents"].items()}
        print("live errors against truth at the last tick (worst agent): " + ", ".join(
            f"{q} {max((v[q] or 0) for v in errs.values() if v):.2e}"
            for q in ("omega", "z", "z_c", "J", "m", "v_c")))


if __name__ == "__main__":
    main()
