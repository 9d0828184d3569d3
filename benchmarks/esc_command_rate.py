"""Command rate of the asyncio ESC driver against the emulated Flight-Ctrl on a pty.

Runs ``EscDriver`` (1 kHz tick) with the motors started and set-points coming at 500 Hz, for
``--seconds``, and prints the tick rate, the ``w`` frames per second and the fraction of late
periods (> 1.5 ms after the previous tick). The emulated Flight-Ctrl runs in its own process by
default (``python -m hardware.rospo.emulated_devices``), as a real device would not share our
interpreter; ``--in-process`` serves it from a thread instead.

    python benchmarks/esc_command_rate.py --seconds 10
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import subprocess
import sys
import time

from hardware.rospo.emulated_devices import FlightCtrlModel, run_on_pty
from hardware.rospo.esc import EscDriver, TickStats
from hardware.rospo.esc_protocol import EscConfig


async def measure(port: str, baud: int, seconds: float, setpoint_hz: float) -> None:
    driver = EscDriver(port, baud, EscConfig(motor_period_us=10_000))
    await driver.open()
    driver.arm()

    async def setpoints() -> None:
        while True:
            driver.set_speeds([setpoint_hz] * 4)
            await asyncio.sleep(0.002)

    feeder = asyncio.create_task(setpoints())
    try:
        await driver.start()
        driver.tick_stats = TickStats()
        w0 = driver.session.sent["w"]
        t0 = time.perf_counter()
        await asyncio.sleep(seconds)
        elapsed = time.perf_counter() - t0
        stats = driver.tick_stats
        w = driver.session.sent["w"] - w0
        motors = driver.motors
    finally:
        feeder.cancel()
        await driver.close("benchmark done")
    speeds = {m: round(d.speed_hz, 1) if d else None for m, d in motors.items()}
    print(f"port {port} at {baud} baud, {elapsed:.2f} s measured")
    print(f"ticks: {stats.periods} ({stats.rate_hz:.1f} Hz), late (> 1.5 ms): {stats.late} "
          f"= {100 * stats.late_fraction:.3f} %, "
          f"longest period {1e3 * stats.max_interval_s:.2f} ms")
    print(f"w frames: {w} = {w / elapsed:.1f} /s")
    print(f"reported rotor speeds (Hz): {speeds}")
    seqs = driver.session.decoder.sequences
    print(f"motor/battery frames lost: {sum(seqs.lost.values())}, "
          f"rejected: {dict(driver.session.decoder.rejected)}, "
          f"framing: {dict(driver.session.decoder.frames.rejected)}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--baud", type=int, default=500_000)
    parser.add_argument("--speed", type=float, default=60.0, help="set-point, Hz")
    parser.add_argument("--in-process", action="store_true",
                        help="serve the emulated Flight-Ctrl from a thread of this process")
    args = parser.parse_args()
    if args.in_process:
        with run_on_pty(FlightCtrlModel(), baud=args.baud) as device:
            asyncio.run(measure(device.path, args.baud, args.seconds, args.speed))
        return 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "hardware.rospo.emulated_devices", "flight-ctrl",
         "--baud", str(args.baud)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip()
        asyncio.run(measure(port, args.baud, args.seconds, args.speed))
    finally:
        proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
