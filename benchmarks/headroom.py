"""The live system with headroom (issue 12's scenarios), one `agents up` run per case.

    python benchmarks/headroom.py [--only line4-busy1] [--duration-scale 1.0] [--batch B]
                                  [--fixed-batch]

Cases: line4 60 s with `--record` beside one busy loop (`python -c 'while 1: pass'`: half of a
2-core machine), line:8 40 s on the whole machine, ring:16 30 s, line4 60 s beside three busy
loops. Prints, per case: the worst agent's peak error over the last 5 s for each quantity against
its target (noise-free, or the noisy-sensor targets where the issue allows them), the worst
agent's measurement→share latency p99 (from the batch's publication) and its measurement age
p99 (from the tick's own deadline: the wait in the rig for the rest of the batch too), its late
ticks, the rig's late ticks, CPU (cores: CPU seconds over the run's rig time) of the supervisor,
the rig and the agents, and whether the run said it was overloaded.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from agents.runtime.targets import LABELS, NOISE_FREE_TARGETS, NOISY_TARGETS
from transport.session import free_tcp_port

# name, topology, duration (s), busy loops, record, targets' name
CASES = [
    ("line4-busy1", "line4", 60.0, 1, True, "noise-free"),
    ("line8", "line:8", 40.0, 0, False, "noise-free"),
    ("ring16", "ring:16", 30.0, 0, False, "noisy"),
    ("line4-busy3", "line4", 60.0, 3, False, "noisy"),
]
TARGETS = {"noise-free": NOISE_FREE_TARGETS, "noisy": NOISY_TARGETS}
P99_BOUND_MS = {"line4-busy1": 20.0, "line8": 20.0, "ring16": 50.0}
TOP_BIN_MS = 2000.0  # the latency histogram's last bin: a p99 there means "2 s or more"


def run_case(name: str, topology: str, duration: float, busy: int, record: bool,
             scratch: Path, batch: int | None = None, fixed: bool = False) -> dict:
    summary = scratch / f"{name}.json"
    cmd = [sys.executable, "-m", "agents", "up", "--topology", topology,
           "--duration", f"{duration:g}s", "--summary", str(summary), "--namespace", f"hr{name}",
           "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
    if record:
        cmd += ["--record", str(scratch / f"{name}.mcap")]
    if batch is not None:
        cmd += ["--batch", str(batch)]
    if fixed:
        cmd.append("--fixed-batch")
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        subprocess.run(cmd, check=False, capture_output=True, timeout=duration + 240)
    finally:
        for p in loops:
            p.kill()
            p.wait()
    return json.loads(summary.read_text())


UNITS = {"omega": (1e3, "mrad/s"), "z": (1e3, "mm"), "z_c": (1e3, "mm"), "v_c": (1e3, "mm/s"),
         "J": (100.0, "%"), "m": (100.0, "%")}


def _shown(q: str, v: float | None) -> str:
    if v is None or v == float("inf"):
        return "unbounded"
    scale, unit = UNITS.get(q, (1.0, ""))
    return f"{v * scale:.3g} {unit}"


def report(name: str, s: dict, targets_name: str) -> None:
    targets = TARGETS[targets_name]
    agents = s["agents"]
    rate = s["config"].get("rate_hz", 500.0)
    seconds = max(s["ticks"], 1) / rate
    worst: dict[str, float] = {}
    for entry in agents.values():
        for q, v in (entry.get("error_max_last_5s") or {}).items():
            worst[q] = max(worst.get(q, 0.0), float("inf") if v is None else v)
    cells = []
    for q, bound in targets.items():
        v = worst.get(q)
        mark = "ok" if v is not None and v <= bound else "MISSED"
        cells.append(f"{LABELS.get(q, q)} {_shown(q, v)} (target {_shown(q, bound)}) {mark}")
    p99 = max((e.get("latency_ms") or {}).get("p99", 0.0) for e in agents.values())
    age99 = max((e.get("age_ms") or {}).get("p99") or 0.0 for e in agents.values())
    late = max(100.0 * (e.get("late_ticks") or 0) / max(e.get("ticks") or 1, 1)
               for e in agents.values())
    rig = s.get("rig") or {}
    rig_late = 100.0 * (rig.get("late_ticks") or 0) / max(rig.get("ticks") or 1, 1)
    agent_cpu = [e.get("cpu_s") or 0.0 for e in agents.values()]
    print(f"\n{name} ({s['config'].get('topology')}, {seconds:.0f} s, --batch "
          f"{s['config'].get('batch_ticks')}, {targets_name} targets; "
          "worst agent's peak error over the last 5 s):")
    print("  " + "; ".join(cells))
    bound = P99_BOUND_MS.get(name)
    print(f"  latency p99 (worst agent) {p99:.1f} ms"
          + (f" (bound {bound:g} ms: {'ok' if p99 < min(bound, TOP_BIN_MS) else 'MISSED'})"
             if bound else "")
          + f"; agents late up to {late:.1f} % of ticks; rig late {rig_late:.1f} %")
    print(f"  measurement age p99 (worst agent: from the tick's deadline, the wait for the rest of"
          f" its batch included) {age99:.1f} ms"
          + (f" (against {bound:g} ms: {'within' if age99 < bound else 'PAST IT'})"
             if bound else ""))
    print(f"  CPU, cores: supervisor {s.get('supervisor_cpu_s', 0.0) / seconds:.2f}, "
          f"rig {(rig.get('cpu_s') or 0.0) / seconds:.2f}, agents "
          f"{min(agent_cpu) / seconds:.2f}-{max(agent_cpu) / seconds:.2f} each, "
          f"{sum(agent_cpu) / seconds:.2f} together")
    print(f"  overloaded: {'; '.join(s.get('overloaded') or []) or 'no'}")
    changes = rig.get("batch_changes") or []
    if changes:
        rate = s["config"].get("rate_hz") or 500.0
        print("  batch grew: " + "; ".join(f"{c['batch']} at {c['k'] / rate:.1f} s ({c['why']})"
                                          for c in changes))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="run this case only: " + ", ".join(c[0] for c in CASES))
    ap.add_argument("--duration-scale", type=float, default=1.0,
                    help="multiply every case's duration (shorter trial runs)")
    ap.add_argument("--batch", type=int, help="ticks per message (default: agents up's)")
    ap.add_argument("--fixed-batch", action="store_true",
                    help="keep --batch under load (agents up --fixed-batch)")
    args = ap.parse_args()
    cases = [c for c in CASES if args.only in (None, c[0])]
    if not cases:
        sys.exit(f"headroom.py: no case {args.only!r}")
    with tempfile.TemporaryDirectory() as d:
        for name, topology, duration, busy, record, targets in cases:
            print(f"running {name}: {topology}, {duration * args.duration_scale:g} s, "
                  f"{busy} busy loop(s){', recording' if record else ''} ...", flush=True)
            s = run_case(name, topology, duration * args.duration_scale, busy, record, Path(d),
                         args.batch, args.fixed_batch)
            report(name, s, targets)


if __name__ == "__main__":
    main()
