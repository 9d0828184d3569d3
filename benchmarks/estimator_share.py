"""What the estimator's steps cost the live system: line4 with and without them, in one sitting.

    python benchmarks/estimator_share.py [--duration 20] [--rounds 2]

Builds a copy of this checkout (compiled, in a temporary virtual environment, about two minutes)
whose agent runtime stops stepping the estimator after 1 s of rig time: from then on a tick's share
and estimate are the previous tick's with its k, t and velocity. The relayed ledger records stop
changing too, so receivers skip them as well: the copy saves at least what the estimator costs.
Then `agents up --topology line4` (default batch) runs with this installation and with the copy,
interleaved A B B A, measured as `live_cpu.py` measures it, between two runs of its skeleton, and
the script prints every run's cores, the means, their ratio and both against the skeleton. Run it
with the compiled installation (`pip install .`), from outside the checkout, as `live_cpu.py`.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from live_cpu import agents_up, skeleton

from agents.runtime.agent_runtime import LIVE_BATCH_TICKS

ROOT = Path(__file__).resolve().parents[1]
STEP = "        share, est = self.estimator.step(meas, inbox)  # type: ignore[arg-type]\n"
FROZEN = """\
        if meas.k < 500 or self._frozen is None:
            share, est = self.estimator.step(meas, inbox)  # type: ignore[arg-type]
            self._frozen = (share, est)
        else:
            share = replace(self._frozen[0], k=meas.k, t=meas.t, vel=meas.vel)
            est = replace(self._frozen[1], k=meas.k, t=meas.t)
"""
SLOT = "        self._load: tuple[float, int] | None = None"


def build_frozen_copy(where: Path) -> str:
    """Install the copy whose estimator stops after 1 s; returns its interpreter."""
    src = where / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info",
                                                             "__pycache__", "*.so"))
    runtime = src / "agents" / "runtime" / "agent_runtime.py"
    text = runtime.read_text()
    if STEP not in text or SLOT not in text:
        raise SystemExit("agents/runtime/agent_runtime.py changed: update this benchmark's patch")
    text = text.replace(STEP, FROZEN, 1).replace(SLOT, "        self._frozen: Any = None\n" + SLOT, 1)
    runtime.write_text(text)
    venv = where / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    print("building the copy without estimator steps (compiled) ...", flush=True)
    subprocess.run([python, "-m", "pip", "install", "-q", str(src)], check=True,
                   stdout=subprocess.DEVNULL)
    # A type error in the patch makes setup.py fall back to pure Python, twice as slow.
    where_from = subprocess.run([python, "-c", "import agents.runtime.agent_runtime as m; "
                                 "print(m.__file__)"], cwd=where, check=True, text=True,
                                capture_output=True).stdout.strip()
    if where_from.endswith(".py"):
        raise SystemExit("the copy installed as pure Python: its mypyc build failed")
    return python


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2, help="A B B A rounds")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        frozen = build_frozen_copy(Path(d))
        first = skeleton(args.duration)
        print(f"skeleton: {first:.2f} cores", flush=True)
        cores: dict[str, list[float]] = {"with": [], "without": []}
        for _ in range(args.rounds):
            for which in ("with", "without", "without", "with"):
                python = sys.executable if which == "with" else frozen
                used = sum(agents_up(args.duration, LIVE_BATCH_TICKS, python)[0].values())
                cores[which].append(used)
                print(f"line4 {which} estimator steps: {used:.3f} cores", flush=True)
        skel = 0.5 * (first + skeleton(args.duration))
    with_, without = statistics.mean(cores["with"]), statistics.mean(cores["without"])
    print(f"skeleton (mean of before and after): {skel:.2f} cores")
    print(f"with the estimator: {with_:.3f} cores, {with_ / skel:.2f} of the skeleton")
    print(f"without its steps:  {without:.3f} cores, {without / skel:.2f} of the skeleton; "
          f"{without / with_:.2f} of the run with them")


if __name__ == "__main__":
    main()
