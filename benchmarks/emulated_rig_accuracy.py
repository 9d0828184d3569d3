"""The armed 60 s run on the emulated ROSPO rig: do the real drivers feed the estimator well enough?

    python benchmarks/emulated_rig_accuracy.py [--duration 60] [--runs 1] [--busy 0]

Runs `agents up --topology line4 --rig rospo --rig-config deploy/rig/emulated.toml --arm`: the
real tk3, servo and NatNet drivers against the emulated Flight-Ctrl and Arduino (pseudo-terminals)
and the emulated Motive (UDP on loopback), frictionless platform, motor data at 100 Hz, mocap at
120 Hz with pose noise. The rig's own excitation drives it (hardware/rospo/excitation.py). Prints,
per agent, the worst error against the platform's physics over the last 5 s of the run
(`error_max_last_5s` of the summary) next to issue 5's targets, and the timing that explains them:
agents' late ticks and latency p99, stale neighbour shares, the hardware process's CPU.
`--busy N` runs it beside N busy loops (`while True: pass`; one is half of a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from transport.session import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"omega": 0.020, "z": 0.02, "z_c": 0.05, "J": 0.20, "m": 0.20, "v_c": 0.05}
SHOWN = {"omega": ("ω", "mrad/s", 1e3), "z": ("z_i", "mm", 1e3), "z_c": ("z_C", "mm", 1e3),
         "J": ("J", "%", 1e2), "m": ("m", "%", 1e2), "v_c": ("v_C", "cm/s", 1e2)}


def one_run(duration_s: float, run: int) -> bool:
    with tempfile.TemporaryDirectory() as d:
        summary = Path(d) / "run.json"
        cmd = [sys.executable, "-m", "agents", "up", "--topology", "line4", "--rig", "rospo",
               "--rig-config", str(ROOT / "deploy" / "rig" / "emulated.toml"), "--arm",
               "--duration", f"{duration_s}s", "--summary", str(summary),
               "--namespace", f"emubench{run}", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if not summary.exists():
            print(f"run {run}: no summary (exit {done.returncode}): {done.stderr[-800:]}")
            return False
        s = json.loads(summary.read_text())
    print(f"run {run}: exit {done.returncode}, stopped: {s['stops'][0]['reason'] if s['stops'] else '?'}")
    worst = dict.fromkeys(TARGETS, 0.0)
    print("  agent  " + "  ".join(f"{SHOWN[q][0]} {SHOWN[q][1]:>6}" for q in TARGETS)
          + "   late %  p99 ms  stale %")
    ok = True
    for agent, entry in sorted(s["agents"].items()):
        peak = entry.get("error_max_last_5s") or {}
        cells = []
        for q in TARGETS:
            v = peak.get(q)
            if v is None:
                cells.append(f"{'—':>{len(SHOWN[q][0]) + 7}}")
                ok = False
                continue
            worst[q] = max(worst[q], v)
            cells.append(f"{v * SHOWN[q][2]:>{len(SHOWN[q][0]) + 7}.2f}")
        ticks = max(entry.get("ticks") or 1, 1)
        stale = sum(n["stale"] for n in (entry.get("neighbours") or {}).values())
        received = max(sum(n["received"] for n in (entry.get("neighbours") or {}).values()), 1)
        p99 = (entry.get("latency_ms") or {}).get("p99")
        print(f"  {agent:>5}  " + "  ".join(cells)
              + f"   {100 * entry['late_ticks'] / ticks:6.2f}  "
              + (f"{p99:6.2f}" if p99 is not None else f"{'—':>6}")
              + f"  {100 * stale / received:7.2f}")
    print("  target " + "  ".join(f"{TARGETS[q] * SHOWN[q][2]:>{len(SHOWN[q][0]) + 7}.2f}"
                                   for q in TARGETS))
    met = [q for q in TARGETS if worst[q] <= TARGETS[q]]
    missed = [SHOWN[q][0] for q in TARGETS if q not in met]
    rig = s.get("rig") or {}
    cpu = rig.get("cpu_s")
    print(f"  hardware process: {rig.get('ticks')} ticks, CPU "
          f"{100 * cpu / duration_s:.0f} % of one core" if cpu else "  hardware process: ?")
    esc = rig.get("esc_commands")
    if esc and esc.get("periods"):
        print(f"  ESC 1 kHz commands: {esc['periods']} periods, "
              f"{100 * esc['late'] / esc['periods']:.2f} % late (> 1.5 ms), "
              f"longest {esc['max_ms']:.1f} ms")
    print("  all targets met" if ok and not missed else f"  missed: {', '.join(missed) or 'errors'}")
    return ok and not missed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per run (default 60)")
    ap.add_argument("--runs", type=int, default=1, help="independent runs (default 1)")
    ap.add_argument("--busy", type=int, default=0,
                    help="busy loops beside each run (default 0; 1 takes half of a 2-core machine)")
    args = ap.parse_args()
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        results = [one_run(args.duration, r + 1) for r in range(args.runs)]
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()
    print(f"{sum(results)}/{len(results)} runs within every target")


if __name__ == "__main__":
    main()
