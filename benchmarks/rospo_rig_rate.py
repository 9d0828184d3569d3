"""The real-rig backend at 500 Hz against the emulated rig, with the ESC driver's 1 kHz commands.

Runs :class:`~hardware.rospo.rig.RospoRig` armed, in closed loop (fresh commands every tick, each
turret pushing along its neutral direction), ticked like the hardware process does it
(``hardware.ticker.PeriodicThread``: absolute deadlines, a thread waking the loop), for
``--seconds``, and prints:

* the ESC driver's command periods (its own 1 kHz metronome): count, rate, late (> 1.5 ms after
  the previous tick) as a fraction, the longest period;
* the backend ticks: count, late (> half a period after the deadline), the time ``tick()`` takes
  (median, 99th percentile, worst);
* what flowed: ``w`` frames per second, motor-data and mocap frames, stale measurements.

The emulated rig runs in its own process by default (``python -m hardware.rospo.emulated_rig``),
as real devices would not share our interpreter; ``--in-process`` runs it in threads here.

    python benchmarks/rospo_rig_rate.py --seconds 10
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hardware.rospo.config import RigConfig, load_rig_config
from hardware.rospo.emulated_rig import start_emulated_rig
from hardware.rospo.esc import TickStats
from hardware.rospo.rig import RospoRig
from hardware.ticker import PeriodicThread

ROOT = Path(__file__).resolve().parents[1]
EMULATED_TOML = ROOT / "deploy" / "rig" / "emulated.toml"


async def measure(config: RigConfig, seconds: float, rate_hz: float, thrust_n: float) -> None:
    agents = tuple(range(1, config.n_agents + 1))
    rig = RospoRig(config, agents, arm=True)
    zeros = config.servo.zero_offsets_rad
    loop = asyncio.get_running_loop()
    wake = asyncio.Event()
    period = 1.0 / rate_hz
    durations: list[float] = []
    late = 0
    async with rig:
        assert rig.esc is not None
        yaw = 0.0

        def commands() -> dict[int, tuple[float, float]]:
            return {a: (thrust_n * math.cos(yaw + z), thrust_n * math.sin(yaw + z))
                    for a, z in zip(agents, zeros)}

        # motors up first (identify, spin-up, the speed ramp), then measure
        k = 0
        t_start = loop.time()
        while rig.esc.phase.value != "running" or loop.time() - t_start < 1.0 + config.safety.ramp_up_s:
            tick = await rig.tick(k, loop.time() - t_start, commands())
            if tick.truth is not None:
                yaw = float(tick.truth["theta"])  # type: ignore[arg-type]
            k += 1
            if rig.stop_reasons:
                raise SystemExit(f"the rig stopped while starting: {rig.stop_reasons}")
            if loop.time() - t_start > 15.0:
                raise SystemExit(f"the motors did not start: {rig.esc.phase.value}")
            await asyncio.sleep(period)
        rig.esc.tick_stats = TickStats()
        w0 = rig.esc.session.sent["w"]
        frames0 = rig.mocap.stats.frames if rig.mocap else 0
        motor0 = rig.esc.session.decoder.sequences.received.get("M1", 0)
        stale0 = sum(rig.stale.values())

        t0 = time.monotonic() + period
        ticker = PeriodicThread(period, t0, lambda: loop.call_soon_threadsafe(wake.set),
                                lead_s=min(2e-4, period / 10))
        ticker.start()
        n = round(seconds * rate_hz)
        j = 0
        try:
            while j < n:
                await wake.wait()
                wake.clear()
                while j < n and time.monotonic() >= t0 + j * period - 2e-4:
                    deadline = t0 + j * period
                    begin = time.perf_counter()
                    tick = await rig.tick(k + j, k * period + j * period, commands())
                    durations.append(time.perf_counter() - begin)
                    if time.monotonic() - deadline > 0.5 * period:
                        late += 1
                    if tick.truth is not None:
                        yaw = float(tick.truth["theta"])  # type: ignore[arg-type]
                    j += 1
        finally:
            ticker.stop()
        stats = rig.esc.tick_stats
        w = rig.esc.session.sent["w"] - w0
        frames = (rig.mocap.stats.frames if rig.mocap else 0) - frames0
        motor = rig.esc.session.decoder.sequences.received.get("M1", 0) - motor0
        stale = sum(rig.stale.values()) - stale0
        stops = rig.stop_reasons
        await rig.stop("benchmark done")
    durations.sort()

    def p(q: float) -> float:
        return 1e3 * durations[min(len(durations) - 1, int(q * len(durations)))]

    print(f"{seconds:g} s at {rate_hz:g} Hz, {config.n_agents} motors at "
          f"{math.sqrt(thrust_n / config.platform.thrust_coefficient):.1f} Hz")
    print(f"ESC command periods: {stats.periods} ({stats.rate_hz:.1f} Hz), late (> 1.5 ms): "
          f"{stats.late} = {100 * stats.late_fraction:.3f} %, longest "
          f"{1e3 * stats.max_interval_s:.2f} ms")
    print(f"backend ticks: {len(durations)}, late (> {0.5e3 * period:.1f} ms): {late} = "
          f"{100 * late / max(1, len(durations)):.3f} %; tick() median "
          f"{1e3 * statistics.median(durations):.3f} ms, p99 {p(0.99):.3f} ms, "
          f"worst {1e3 * durations[-1]:.3f} ms")
    print(f"w frames: {w / seconds:.1f} /s, motor data (motor 1): {motor / seconds:.1f} /s, "
          f"mocap frames: {frames / seconds:.1f} /s, stale measurements: {stale}")
    if stops:
        print(f"stops during the run: {stops}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=500.0, help="backend tick rate, Hz")
    parser.add_argument("--thrust", type=float, default=0.5, help="per turret, N")
    parser.add_argument("--in-process", action="store_true",
                        help="run the emulated rig in threads of this process")
    args = parser.parse_args()
    if args.in_process:
        with start_emulated_rig(load_rig_config(EMULATED_TOML)) as emulated:
            asyncio.run(measure(emulated.config, args.seconds, args.rate, args.thrust))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        resolved = Path(tmp) / "rig.toml"
        proc = subprocess.Popen(
            [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(EMULATED_TOML),
             "--write-config", str(resolved)], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith("config:"):
                    break
            else:
                raise SystemExit("the emulated rig did not start")
            asyncio.run(measure(load_rig_config(resolved), args.seconds, args.rate, args.thrust))
        finally:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
