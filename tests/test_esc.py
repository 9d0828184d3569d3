"""ESC session against the emulated Flight-Ctrl (virtual clock, byte by byte), and the asyncio
driver over a real pseudo-terminal."""

from __future__ import annotations

import asyncio
import math
import random
from collections.abc import Sequence

import pytest
from waiting import eventually

from hardware.rospo import esc_protocol as ep
from hardware.rospo import tk3
from hardware.rospo.emulated_devices import FlightCtrlModel, FlightCtrlModelConfig, run_on_pty
from hardware.rospo.esc import EscDriver, EscStartError, SerialLinkError

DT = 0.001


class Bench:
    """An EscSession wired to a FlightCtrlModel on a virtual 1 kHz clock.

    Bytes cross one at a time in both directions, so every decoder sees every possible split.
    ``mute`` drops what the Flight-Ctrl sends; ``deaf`` drops what the host sends.
    """

    def __init__(self, config: ep.EscConfig | None = None,
                 model: FlightCtrlModel | None = None) -> None:
        self.session = ep.EscSession(config)
        self.model = model or FlightCtrlModel()
        self.t = 0.0
        self.events: list[ep.Event] = []
        self.mute = False
        self.deaf = False

    def run(self, seconds: float, speeds: Sequence[float] | None = None) -> list[ep.Event]:
        new: list[ep.Event] = []
        for _ in range(round(seconds / DT)):
            if speeds is not None:
                self.session.set_speeds(speeds, self.t)
            self._host_to_model(self.session.poll(self.t))
            back = self.model.poll(self.t)
            if not self.mute:
                for b in back:
                    new += self.session.receive(bytes((b,)), self.t)
            new += self.session.take_events()
            self.t += DT
        self.events += new
        return [e for e in new if not isinstance(e, (ep.MotorUpdate, ep.BatteryUpdate,
                                                     ep.ImuUpdate))]

    def _host_to_model(self, data: bytes) -> None:
        if not self.deaf:
            for b in data:
                self.model.receive(bytes((b,)), self.t)

    def connect(self) -> None:
        self.session.connect(self.t)
        assert self.run(0.05) == [ep.Identified(tk3.parse_firmware_id("mkfl1.9"))]

    def start(self, speeds: Sequence[float] | None = None) -> None:
        self.connect()
        self.session.arm()
        self.session.start(self.t)
        assert ep.Started() in self.run(0.5, speeds)
        assert self.session.phase is ep.Phase.RUNNING

    def payloads_after(self, t: float) -> list[bytes]:
        return [p for tp, p in self.model.received if tp >= t]


# ------------------------------------------------------------------ handshake and streams


def test_handshake_then_stream_periods() -> None:
    bench = Bench(ep.EscConfig(imu_period_us=1000))
    bench.connect()
    assert bench.session.phase is ep.Phase.IDLE
    assert bench.model.command_counts["?"] == 1
    assert [p for _, p in bench.model.received][1:4] == [
        tk3.period_command(tk3.Stream.IMU, 1000), tk3.period_command(tk3.Stream.MOTOR, 10_000),
        tk3.period_command(tk3.Stream.BATTERY, 1_000_000)]
    bench.run(1.0)
    assert bench.session.battery_v == pytest.approx(16.2, abs=0.01)
    assert bench.session.imu is not None and bench.session.imu.accel[2] == pytest.approx(9.81)
    assert all(m is not None and not m.spinning for m in bench.session.motors.values())
    seqs = bench.session.decoder.sequences
    assert seqs.received["M1"] >= 99 and seqs.received["I"] >= 990
    assert sum(seqs.lost.values()) == 0 and sum(seqs.duplicates.values()) == 0
    assert bench.session.period_resends == 0


def test_identify_gives_up_after_four_attempts_500ms_apart() -> None:
    bench = Bench()
    bench.deaf = True
    bench.session.connect(bench.t)
    events = bench.run(1.999)
    assert events == [] and bench.session.sent["?"] == 4
    events = bench.run(0.01)
    assert len(events) == 1 and isinstance(events[0], ep.IdentifyFailed)
    assert "4 attempts" in events[0].reason
    assert bench.session.phase is ep.Phase.FAILED
    assert bench.session.sent["?"] == 4


def test_identify_answered_on_a_later_attempt() -> None:
    bench = Bench()
    bench.deaf = True
    bench.session.connect(bench.t)
    bench.run(1.2)  # attempts 1-3 lost on the way
    bench.deaf = False
    events = bench.run(0.5)
    assert isinstance(events[0], ep.Identified)
    assert bench.session.sent["?"] == 4


def test_old_firmware_refused() -> None:
    bench = Bench(model=FlightCtrlModel(FlightCtrlModelConfig(firmware_id="mkfl1.7")))
    bench.session.connect(bench.t)
    (event,) = bench.run(0.1)
    assert isinstance(event, ep.IdentifyFailed) and "too old" in event.reason
    assert bench.session.phase is ep.Phase.FAILED
    assert bench.session.firmware is not None and not bench.session.firmware.supported


def test_periods_resent_after_500ms_of_silence() -> None:
    bench = Bench()
    bench.connect()
    bench.run(0.5)
    bench.mute = True
    bench.run(0.45)
    assert bench.session.period_resends == 0
    bench.run(0.2)
    assert bench.session.period_resends == 1
    assert bench.session.sent["m"] == 2
    bench.mute = False
    bench.run(1.0)
    assert bench.session.period_resends == 1


# ------------------------------------------------------------------ arming


def test_no_start_without_arm() -> None:
    bench = Bench()
    bench.connect()
    with pytest.raises(ep.NotArmedError):
        bench.session.start(bench.t)
    bench.run(1.0, speeds=[50, 50, 50, 50])
    assert bench.model.command_counts["g"] == 0
    assert not any(bench.model.spinning(m) for m in range(1, 5))


def test_random_operations_without_arm_never_send_g() -> None:
    rng = random.Random(7)
    bench = Bench()
    bench.connect()
    for _ in range(300):
        op = rng.randrange(5)
        if op == 0:
            bench.session.set_speeds([rng.uniform(-200, 200) for _ in range(4)], bench.t)
        elif op == 1:
            bench.session.stop("random stop", bench.t)
        elif op == 2:
            with pytest.raises(ep.EscError):
                bench.session.start(bench.t)
        elif op == 3:
            bench.session.receive(bytes(rng.randrange(256) for _ in range(20)), bench.t)
        bench.run(rng.uniform(0.0, 0.05))
    assert bench.model.command_counts["g"] == 0
    assert bench.session.sent["g"] == 0


def test_every_stop_disarms() -> None:
    bench = Bench()
    bench.start()
    bench.session.stop("operator", bench.t)
    assert not bench.session.armed
    bench.run(0.1)
    with pytest.raises(ep.NotArmedError):
        bench.session.start(bench.t)
    g_before = bench.model.command_counts["g"]
    bench.run(0.5)
    assert bench.model.command_counts["g"] == g_before == 4


def test_start_before_identify_is_refused() -> None:
    session = ep.EscSession()
    session.arm()
    with pytest.raises(ep.EscError, match="closed"):
        session.start(0.0)


# ------------------------------------------------------------------ start, run


def test_start_then_speeds_tracked_after_ramp_up() -> None:
    bench = Bench()
    bench.start(speeds=[40, 50, 60, 70])
    assert bench.model.command_counts["g"] == 4
    bench.run(3.5, speeds=[40, 50, 60, 70])
    for i, want in enumerate([40, 50, 60, 70], start=1):
        assert bench.model.rotor_speed_hz[i] == pytest.approx(want, rel=0.01)
        reported = bench.session.motors[i]
        assert reported is not None and reported.spinning
        assert reported.speed_hz == pytest.approx(want, rel=0.01)
        assert reported.current_a > 0
    assert bench.session.battery_v is not None and bench.session.battery_v < 16.2


def test_commanded_speed_ramps_up_over_3s() -> None:
    bench = Bench()
    bench.start(speeds=[90, 90, 90, 90])
    t_run = bench.session._phase_t
    seen = []
    for _ in range(8):
        bench.run(0.5, speeds=[90, 90, 90, 90])
        seen.append((bench.t - t_run, bench.session.commanded_hz[0]))
    for elapsed, w in seen:
        ceiling = 16 + 74 * min(1.0, elapsed / 3.0)
        assert w == pytest.approx(ceiling, abs=0.2)
    assert seen[-1][1] == 90


def test_setpoints_clamped_to_limits() -> None:
    bench = Bench()
    bench.start()
    bench.run(3.5, speeds=[200, 5, -50, math.nextafter(90, 100)])
    assert bench.session.commanded_hz == [90, 16, 16, 90]
    assert bench.session.clamped_setpoints > 0
    sent = tk3.MessageDecoder()  # decode what the FC got, as int16 half-periods
    (_, last_w), = [(t, p) for t, p in list(bench.model.received)[-1:]]
    assert last_w[0:1] == b"w"
    halves = [int.from_bytes(last_w[1 + 2 * i:3 + 2 * i], "big", signed=True) for i in range(4)]
    assert halves == [5555, 31250, 31250, 5555]
    assert sent.rejected == {}


def test_bad_setpoints_rejected_and_counted() -> None:
    bench = Bench()
    bench.start(speeds=[30, 30, 30, 30])
    bench.session.set_speeds([30, 30, 30], bench.t)
    bench.session.set_speeds([30, math.nan, 30, 30], bench.t)
    bench.session.set_speeds(["fast", 1, 2, 3], bench.t)  # type: ignore[list-item]
    assert bench.session.rejected_setpoints == {"wrong_count": 1, "not_finite": 1,
                                                "not_numbers": 1}


def test_motor_ids_map_to_w_positions() -> None:
    config = ep.EscConfig(motors=(3, 1))
    bench = Bench(config)
    bench.connect()
    bench.session.arm()
    bench.session.start(bench.t)
    bench.run(0.5, speeds=[60, 30])
    bench.run(3.5, speeds=[60, 30])
    assert bench.model.rotor_speed_hz[3] == pytest.approx(60, rel=0.01)
    assert bench.model.rotor_speed_hz[1] == pytest.approx(30, rel=0.01)
    assert bench.model.rotor_speed_hz[2] == 0.0 and bench.model.command_counts["g"] == 2


# ------------------------------------------------------------------ start failures


def test_emergency_during_start_fails_and_sends_x() -> None:
    bench = Bench(model=FlightCtrlModel(failing_motors=(3,)))
    bench.connect()
    bench.session.arm()
    bench.session.start(bench.t)
    events = bench.run(2.0)
    (failed,) = [e for e in events if isinstance(e, ep.StartFailed)]
    assert failed.reason == "emergency on motor 3"
    assert bench.session.stop_reasons == ["emergency on motor 3"]
    # motor 3 was re-sent g after each failed attempt (4 attempts), the others once
    starts = [p for _, p in bench.model.received if p[:1] == b"g"]
    assert starts.count(b"g\x03") == 4 and starts.count(b"g\x01") == 1
    assert bench.model.command_counts["x"] >= 1
    assert not any(bench.model.spinning(m) for m in range(1, 5))
    assert bench.session.phase is ep.Phase.IDLE and not bench.session.armed


def test_start_timeout() -> None:
    model = FlightCtrlModel(FlightCtrlModelConfig(failed_starts_to_emergency=10_000),
                            failing_motors=(2,))
    bench = Bench(ep.EscConfig(start_timeout_s=1.0), model)
    bench.connect()
    bench.session.arm()
    bench.session.start(bench.t)
    events = bench.run(1.2)
    (failed,) = [e for e in events if isinstance(e, ep.StartFailed)]
    assert failed.reason.startswith("start timeout: motors [2]")
    assert not any(bench.model.spinning(m) for m in range(1, 5))


def test_g_resent_about_every_100ms_until_starting() -> None:
    bench = Bench()
    bench.connect()
    bench.deaf = True  # the first g's are lost on the way
    bench.session.arm()
    bench.session.start(bench.t)
    bench.run(0.35)
    assert bench.session.sent["g"] == 4 * 4  # at 0, 0.1, 0.2, 0.3 s
    bench.deaf = False
    assert ep.Started() in bench.run(0.6)
    assert bench.session.sent["g"] == 4 * 5


# ------------------------------------------------------------------ stopping


def test_command_timeout_ramps_down_then_stops() -> None:
    bench = Bench()
    bench.start(speeds=[60, 60, 60, 60])
    bench.run(3.5, speeds=[60, 60, 60, 60])
    t_last = bench.t - DT
    assert bench.run(0.5) == []  # within the 0.5 s timeout: still running at 60 Hz
    assert bench.model.rotor_speed_hz[1] == pytest.approx(60, rel=0.01)
    bench.run(0.5)
    assert bench.session.phase is ep.Phase.RAMPING_DOWN
    assert bench.session.commanded_hz[0] == pytest.approx(38, abs=0.1)  # half-way to 16 Hz
    assert bench.model.rotor_speed_hz[1] == pytest.approx(38, abs=3)  # the rotor lags a bit
    bench.session.set_speeds([60, 60, 60, 60], bench.t)  # too late: the stop is final
    assert bench.session.rejected_setpoints["not_running"] == 1
    events = bench.run(0.6)
    (stopped,) = [e for e in events if isinstance(e, ep.Stopped)]
    assert stopped.reason.startswith("command timeout")
    x_times = [t for t, p in bench.model.received if p == b"x"]
    assert x_times and 1.49 <= x_times[0] - t_last <= 1.51
    order = [p for _, p in bench.model.received]
    last_w = [p for p in order[:order.index(b"x")] if p[:1] == b"w"][-1]
    assert last_w == tk3.velocity_command([16, 16, 16, 16])  # lowest speed, then x
    assert not any(bench.model.spinning(m) for m in range(1, 5))


def test_emergency_while_running_sends_x_first() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    bench.run(1.0, speeds=[50, 50, 50, 50])
    t_emergency = bench.t
    bench.model.inject_emergency(2)
    events = bench.run(0.1, speeds=[50, 50, 50, 50])
    assert ep.Stopped("emergency on motor 2") in events
    after = bench.payloads_after(t_emergency)
    first_not_w = next(p for p in after if p[:1] != b"w")
    assert first_not_w == b"x"
    # at most the w's already due before the emergency report came in (motor data at 100 Hz)
    assert after.index(b"x") <= 11
    assert not any(bench.model.spinning(m) for m in range(1, 5))
    assert bench.session.rejected_setpoints["not_running"] > 0


def test_motor_that_stops_spinning_stops_all() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    bench.run(0.5, speeds=[50, 50, 50, 50])
    bench.model.receive(tk3.encode_frame(tk3.stop_command(4)), bench.t)  # someone else's x4
    events = bench.run(0.1, speeds=[50, 50, 50, 50])
    assert ep.Stopped("motor 4 stopped spinning") in events
    assert not any(bench.model.spinning(m) for m in range(1, 5))


def test_lost_motor_data_stops() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    bench.mute = True
    events = bench.run(1.2, speeds=[50, 50, 50, 50])
    (stopped,) = [e for e in events if isinstance(e, ep.Stopped)]
    assert stopped.reason.startswith("no motor data")
    assert not any(bench.model.spinning(m) for m in range(1, 5))


def test_x_repeated_while_a_motor_still_spins_after_stop() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    bench.deaf = True  # the x is lost
    bench.session.stop("operator", bench.t)
    bench.run(0.35)
    assert bench.session.sent["x"] >= 3
    bench.deaf = False
    bench.run(0.3)
    assert not any(bench.model.spinning(m) for m in range(1, 5))
    sent = bench.session.sent["x"]
    bench.run(0.5)
    assert bench.session.sent["x"] == sent  # quiet once the motors report stopped


def test_serial_lost_stops_and_closes() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    bench.session.serial_lost("device disconnected", bench.t)
    assert bench.session.take_urgent() == tk3.encode_frame(b"x")
    assert bench.session.phase is ep.Phase.CLOSED
    assert bench.session.stop_reasons == ["serial lost: device disconnected"]
    assert ep.Stopped("serial lost: device disconnected") in bench.session.take_events()


def test_close_sequence_lowest_speed_x_periods_zero() -> None:
    bench = Bench()
    bench.start(speeds=[50, 50, 50, 50])
    wire = bench.session.close(bench.t)
    assert tk3.FrameDecoder().feed(wire) == [
        tk3.velocity_command([0, 0, 0, 0]), b"x",
        tk3.period_command(tk3.Stream.IMU, 0), tk3.period_command(tk3.Stream.MOTOR, 0),
        tk3.period_command(tk3.Stream.BATTERY, 0)]
    assert bench.session.stop_reasons == ["closed"]


def test_config_errors_are_one_clear_exception() -> None:
    for kwargs, word in [({"motors": (1, 1)}, "motors"), ({"motors": (0,)}, "motors"),
                         ({"speed_limits_hz": (90, 16)}, "speed_limits"),
                         ({"command_timeout_s": 0}, "command_timeout_s"),
                         ({"motor_period_us": -1}, "motor_period_us")]:
        with pytest.raises(ep.EscConfigError, match=word):
            ep.EscConfig(**kwargs)
    with pytest.raises(ep.EscConfigError, match="baud"):
        EscDriver("/dev/null", baud=9600)


# ------------------------------------------------------------------ the asyncio driver on a pty


async def _feed_speeds(driver: EscDriver, speeds: list[float]) -> None:
    while True:
        driver.set_speeds(speeds)
        await asyncio.sleep(0.01)


async def test_driver_runs_the_motors_then_reports_serial_loss() -> None:
    model = FlightCtrlModel()
    events: list[ep.Event] = []
    with run_on_pty(model, baud=500_000) as device:
        driver = EscDriver(device.path, 500_000, ep.EscConfig(battery_period_us=100_000),
                           on_event=events.append)
        firmware = await driver.open()
        assert firmware.text == "mkfl1.9" and driver.baud == 500_000
        with pytest.raises(ep.NotArmedError):
            await driver.start()
        driver.arm()
        feeder = asyncio.create_task(_feed_speeds(driver, [20, 22, 24, 26]))
        try:
            await asyncio.wait_for(driver.start(), 5)
            target = {1: 20, 2: 22, 3: 24, 4: 26}

            def tracking() -> bool:
                with device.lock:
                    speeds = model.rotor_speed_hz
                return speeds == pytest.approx(target, rel=0.02)

            assert await eventually(tracking)
            assert await eventually(lambda: driver.motors[4] is not None
                                    and driver.motors[4].speed_hz == pytest.approx(26, rel=0.02))
            assert await eventually(lambda: driver.battery_v is not None)
            assert driver.tick_stats.periods > 100
            device.hangup()
            assert await eventually(lambda: driver.failure is not None)
        finally:
            feeder.cancel()
        assert driver.failure is not None
        assert driver.phase is ep.Phase.CLOSED
        assert driver.stop_reasons == [f"serial lost: {driver.failure}"]
        assert any(isinstance(e, ep.Stopped) for e in events)
        await driver.close()
    assert model.command_counts["g"] == 4


async def test_driver_auto_baud_finds_the_rate_and_closes_cleanly() -> None:
    model = FlightCtrlModel()
    with run_on_pty(model, baud=2_000_000) as device:
        driver = EscDriver(device.path, "auto")
        await driver.open()
        assert driver.baud == 2_000_000
        assert device.noise_bytes > 0  # the '?' sent at 500000 and 115200 arrived as noise
        await driver.close()
        exit_sequence = [b"x", tk3.period_command(tk3.Stream.IMU, 0),
                         tk3.period_command(tk3.Stream.MOTOR, 0),
                         tk3.period_command(tk3.Stream.BATTERY, 0)]

        def received() -> list[bytes]:
            with device.lock:
                return [p for _, p in model.received]

        assert await eventually(lambda: received()[-4:] == exit_sequence)
    assert received()[:1] == [b"?"]
    assert model.command_counts["g"] == 0


async def test_driver_start_failure_raises_and_stops() -> None:
    model = FlightCtrlModel(failing_motors=(1,))
    with run_on_pty(model) as device:
        driver = EscDriver(device.path, 115_200)
        await driver.open()
        driver.arm()
        with pytest.raises(EscStartError, match="emergency on motor 1"):
            await asyncio.wait_for(driver.start(), 5)
        assert not driver.armed
        await driver.close()


async def test_driver_no_answer_and_no_port() -> None:
    model = FlightCtrlModel()
    with run_on_pty(model, baud=57_600) as device:
        driver = EscDriver(device.path, 500_000,
                           ep.EscConfig(identify_interval_s=0.05))
        with pytest.raises(ep.EscError, match="no reply to identify"):
            await driver.open()
        assert driver.baud is None
    with pytest.raises(SerialLinkError, match="cannot open"):
        await EscDriver("/dev/does-not-exist", 500_000).open()
