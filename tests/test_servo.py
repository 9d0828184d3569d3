"""Servo protocol round trips, the host session against the sketch model, the driver on a pty."""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from pathlib import Path

import pytest
from waiting import eventually

from hardware.rospo import servo_protocol as sp
from hardware.rospo import tk3
from hardware.rospo.emulated_devices import ServoBoardModel, run_on_pty
from hardware.rospo.servo import ServoDriver, ServoLinkError

DT = 0.001
SKETCH = Path(__file__).resolve().parents[1] / "deploy" / "arduino" / "rospo_servo" / (
    "rospo_servo.ino")


# ------------------------------------------------------------------ wire format


def test_host_commands_round_trip_through_the_board_decoder() -> None:
    cases = [
        (sp.identify_command(), sp.Identify()),
        (sp.angles_command(257, [-9000, 0, 4500, 32767]),
         sp.SetAngles(1, (-9000, 0, 4500, 32767))),
        (sp.limits_command([(-100, 100), (-9000, 9000), (0, 1), (-5, 5)]),
         sp.SetLimits(((-100, 100), (-9000, 9000), (0, 1), (-5, 5)))),
        (sp.feedback_period_command(20), sp.SetFeedback(20)),
        (sp.failsafe_command(500, sp.FailsafeMode.NEUTRAL),
         sp.SetFailsafe(500, sp.FailsafeMode.NEUTRAL)),
    ]
    for payload, expected in cases:
        (framed,) = tk3.FrameDecoder().feed(tk3.encode_frame(payload))
        assert sp.decode_host_command(framed) == expected
    assert sp.angles_command(1, [0x245E, 0, 0, 0]) == b"a\x01\x24\x5e" + bytes(6)
    assert tk3.encode_frame(sp.angles_command(1, [0x245E, 0, 0, 0])) == (
        b"^a\x01\\\xdb\\\xa1" + bytes(6) + b"$")


@pytest.mark.parametrize("payload, reason, ack", [
    (b"?x", "bad_length", None),
    (b"a" + bytes(8), "bad_length", None),
    (b"l" + bytes(15), "bad_length", "l"),
    (b"f\x00", "bad_length", "f"),
    (b"t\x01\xf4\x02", "bad_value", "t"),
    (b"Q", "unknown_command", None),
])
def test_bad_host_commands(payload: bytes, reason: str, ack: str | None) -> None:
    err = sp.decode_host_command(payload)
    assert isinstance(err, sp.CommandError)
    assert (err.reason, err.ack_type) == (reason, ack)


def test_board_messages_round_trip() -> None:
    dec = sp.BoardMessageDecoder()
    wire = b"".join(tk3.encode_frame(p) for p in [
        sp.identity_message("rospo-servo1.3"),
        sp.feedback_message(9, sp.STATUS_CLAMPED | sp.STATUS_MOVING, 4,
                            [9000, -9000, 0, 150], [4500, -100, 0, 150]),
        sp.ack_message("t", sp.AckResult.BAD_VALUE),
        b"Nhello", b"Eservo 2 stalled"])
    ident, fb, ack, info, error = dec.feed(wire)
    assert ident == sp.BoardIdentity("rospo-servo1.3", (1, 3), True)
    assert isinstance(fb, sp.Feedback)
    assert (fb.seq, fb.command_seq, fb.clamped, fb.moving, fb.failsafe) == (9, 4, True, True,
                                                                          False)
    assert fb.target_rad == pytest.approx((math.pi / 2, -math.pi / 2, 0, math.radians(1.5)))
    assert fb.position_rad == pytest.approx((math.pi / 4, math.radians(-1), 0, math.radians(1.5)))
    assert ack == sp.Ack("t", sp.AckResult.BAD_VALUE)
    assert info == sp.BoardText("N", "hello") and error.level == "E"


@pytest.mark.parametrize("payload, reason", [
    (b"F" + bytes(18), "bad_length"),
    (b"F" + bytes(20), "bad_length"),
    (b"Kl", "bad_length"),
    (b"Kl\x07", "bad_ack"),
    (b"Z", "unknown_type"),
])
def test_bad_board_messages_counted(payload: bytes, reason: str) -> None:
    dec = sp.BoardMessageDecoder()
    assert dec.feed(tk3.encode_frame(payload)) == []
    assert dec.rejected == {reason: 1}


def test_board_decoder_fuzz_never_raises() -> None:
    rng = random.Random(5)
    dec = sp.BoardMessageDecoder()
    for _ in range(2000):
        dec.feed(bytes(rng.choice(b"^$\\!FK?NE\x00\x14") for _ in range(rng.randrange(40))))
    assert sum(dec.frames.rejected.values()) + sum(dec.rejected.values()) > 0


def test_board_id_versions() -> None:
    assert sp.parse_board_id("rospo-servo1.0").supported
    assert not sp.parse_board_id("rospo-servo2.0").supported
    assert not sp.parse_board_id("mkfl1.9").supported


def test_angle_conversion() -> None:
    assert sp.rad_to_cdeg(math.pi / 2) == 9000
    assert sp.rad_to_cdeg(-math.radians(12.345)) == -1234
    assert sp.rad_to_cdeg(100.0) == 32767
    assert sp.cdeg_to_rad(18000) == pytest.approx(math.pi)


def test_config_errors() -> None:
    with pytest.raises(sp.ServoConfigError, match="limits"):
        sp.ServoConfig(limits_rad=((0, 1),) * 3)
    with pytest.raises(sp.ServoConfigError, match="servo 2"):
        sp.ServoConfig(limits_rad=((0, 1), (1, 0), (0, 1), (0, 1)))
    with pytest.raises(sp.ServoConfigError, match="feedback_period_ms"):
        sp.ServoConfig(feedback_period_ms=-1)


def test_sketch_implements_every_command_and_constant() -> None:
    text = SKETCH.read_text()
    for needle in ("case '?':", "case 'a':", "case 'l':", "case 'f':", "case 't':",
                   f'ID_TEXT[] = "{sp.BOARD_ID}"', "HARD_MIN_CDEG = -9000",
                   "HARD_MAX_CDEG = 9000", "SLEW_CDEG_PER_S = 36000.0",
                   "DEFAULT_FEEDBACK_MS = 20", "DEFAULT_TIMEOUT_MS = 500",
                   f"STATUS_FAILSAFE = 0x{sp.STATUS_FAILSAFE:02x}",
                   f"STATUS_RX_ERROR = 0x{sp.STATUS_RX_ERROR:02x}", "#include <Servo.h>"):
        assert needle in text, needle


# ------------------------------------------------------------------ session vs the sketch model


class Bench:
    def __init__(self, config: sp.ServoConfig | None = None,
                 model: ServoBoardModel | None = None) -> None:
        self.session = sp.ServoSession(config)
        self.model = model or ServoBoardModel()
        self.t = 0.0
        self.mute = False
        self.host_quiet = False
        self.feedbacks: list[sp.Feedback] = []

    def run(self, seconds: float, angles: Sequence[float] | None = None) -> list[sp.ServoEvent]:
        events: list[sp.ServoEvent] = []
        for _ in range(round(seconds / DT)):
            if angles is not None:
                self.session.set_angles(angles, self.t)
            out = self.session.poll(self.t)
            if not self.host_quiet:
                for b in out:
                    self.model.receive(bytes((b,)), self.t)
            back = self.model.poll(self.t)
            if not self.mute:
                events += self.session.receive(back, self.t)
            events += self.session.take_events()
            self.t += DT
        self.feedbacks += [e.feedback for e in events if isinstance(e, sp.FeedbackUpdate)]
        return [e for e in events if not isinstance(e, sp.FeedbackUpdate)]

    def connect(self) -> None:
        self.session.connect(self.t)
        events = self.run(0.05)
        assert isinstance(events[0], sp.ServoIdentified)
        assert events[1:] == [sp.ServoConfigured()]
        assert self.session.phase is sp.ServoPhase.READY


def test_handshake_configures_the_board() -> None:
    config = sp.ServoConfig(limits_rad=((-0.5, 0.5), (-1, 1), (-1.5, 0), (0, 1.5)),
                            feedback_period_ms=10, failsafe_timeout_ms=300,
                            failsafe_mode=sp.FailsafeMode.NEUTRAL)
    bench = Bench(config)
    bench.connect()
    m = bench.model
    assert [(c.min_cdeg, c.max_cdeg) for c in m.channels] == [
        (-2865, 2865), (-5730, 5730), (-8594, 0), (0, 8594)]
    assert (m.feedback_ms, m.timeout_ms, m.failsafe_mode) == (10, 300, sp.FailsafeMode.NEUTRAL)
    bench.run(0.1)
    fb = bench.session.feedback
    assert fb is not None and fb.never_commanded and not fb.failsafe


def test_angles_reach_targets_at_the_slew_rate() -> None:
    bench = Bench()
    bench.connect()
    target = [1.0, -1.0, 0.25, 0.0]
    bench.run(0.1, angles=target)
    # 360 deg/s: after ~0.1 s a servo has moved at most ~36 deg (0.63 rad)
    assert bench.model.servo_angle_rad[0] == pytest.approx(math.radians(36), abs=0.03)
    assert bench.model.servo_angle_rad[2] == pytest.approx(0.25, abs=1e-3)
    bench.run(0.3, angles=target)
    assert bench.model.servo_angle_rad == pytest.approx(target, abs=1e-3)
    fb = bench.session.feedback
    assert fb is not None and not fb.moving and not fb.never_commanded
    assert fb.position_rad == pytest.approx(target, abs=1e-3)
    assert fb.command_seq == bench.model.last_seq


def test_host_clamps_and_board_clamps_too() -> None:
    bench = Bench()
    bench.connect()
    bench.run(0.5, angles=[3.0, -3.0, 0, 0])
    assert bench.model.servo_angle_rad[:2] == pytest.approx([math.pi / 2, -math.pi / 2])
    assert bench.session.clamped_setpoints > 0
    # a host that skips its own clamp still cannot pass the board's hard limits
    bench.host_quiet = True
    bench.model.receive(tk3.encode_frame(sp.angles_command(9, [12000, 0, 0, 0])), bench.t)
    bench.run(0.05)
    fb = bench.session.feedback
    assert fb is not None and fb.clamped
    assert fb.target_rad[0] == pytest.approx(math.pi / 2)


def test_keepalive_and_failsafe_hold() -> None:
    bench = Bench(sp.ServoConfig(failsafe_timeout_ms=100))
    bench.connect()
    bench.run(0.3, angles=[0.5, 0.5, 0.5, 0.5])
    sent = bench.session.sent["a"]
    bench.run(1.0)  # unchanged set-point: re-sent every 20 ms as keep-alive
    assert bench.session.sent["a"] - sent == pytest.approx(50, abs=1)
    assert not bench.session.feedback.failsafe
    bench.session.set_angles([-1.0, -1.0, -1.0, -1.0], bench.t)
    bench.run(0.05)  # moving towards -1 when the host goes quiet
    bench.host_quiet = True
    bench.run(0.4)
    fb = bench.session.feedback
    assert fb is not None and fb.failsafe and not fb.moving
    held = bench.model.servo_angle_rad[0]
    assert -1.0 < held < 0.5  # held where it was, not at the target nor neutral
    bench.host_quiet = False
    bench.run(0.5)
    assert bench.model.servo_angle_rad[0] == pytest.approx(-1.0, abs=1e-3)
    assert not bench.session.feedback.failsafe


def test_failsafe_neutral() -> None:
    bench = Bench(sp.ServoConfig(failsafe_mode=sp.FailsafeMode.NEUTRAL))
    bench.connect()
    bench.run(0.3, angles=[0.5, 0.5, 0.5, 0.5])
    bench.host_quiet = True
    bench.run(1.0)
    assert bench.model.servo_angle_rad == pytest.approx([0, 0, 0, 0])
    assert bench.session.feedback.failsafe


def test_silence_detected_and_restored() -> None:
    bench = Bench()
    bench.connect()
    bench.run(0.1, angles=[0, 0, 0, 0])
    bench.mute = True
    events = bench.run(0.3)
    assert len(events) == 1 and isinstance(events[0], sp.LinkSilent)
    assert not bench.session.link_ok
    bench.mute = False
    assert bench.run(0.05) == [sp.LinkRestored()]
    assert bench.session.link_ok


def test_board_refusing_limits_fails_the_link() -> None:
    bench = Bench(sp.ServoConfig(limits_rad=((1.7, 2.0),) * 4))  # outside the ±90° hard limits
    bench.session.connect(bench.t)
    events = bench.run(0.05)
    failed = [e for e in events if isinstance(e, sp.ServoLinkFailed)]
    assert failed and "refused 'l'" in failed[0].reason
    assert bench.session.phase is sp.ServoPhase.FAILED


def test_no_answer_fails_after_eight_identify_attempts() -> None:
    bench = Bench()
    bench.host_quiet = True
    bench.session.connect(bench.t)
    events = bench.run(4.1)
    assert bench.session.sent["?"] == 8
    assert [type(e) for e in events] == [sp.ServoLinkFailed]


def test_a_board_still_booting_after_its_reset_is_waited_for() -> None:
    """An Arduino resets when its port opens: nothing it is sent in the first 1.8 s arrives
    (the bootloader is running); the identify sent after that is answered."""
    bench = Bench()
    bench.host_quiet = True
    bench.session.connect(bench.t)
    assert bench.run(1.8) == []
    bench.host_quiet = False
    events = bench.run(0.8)
    assert [type(e) for e in events] == [sp.ServoIdentified, sp.ServoConfigured]
    assert bench.session.phase is sp.ServoPhase.READY


def test_malformed_frames_flag_rx_error_in_feedback() -> None:
    bench = Bench()
    bench.connect()
    bench.run(0.1)
    assert not any(fb.rx_error for fb in bench.feedbacks)
    bench.model.receive(b"garbage^a\\\\$", bench.t)
    n = len(bench.feedbacks)
    bench.run(0.1)
    assert bench.model.decoder.rejected["bad_escape"] == 1
    # the first feedback after the error carries the flag, the next ones do not
    assert [fb.rx_error for fb in bench.feedbacks[n:]] == [True] + [False] * 4


# ------------------------------------------------------------------ driver on a pty


async def test_driver_over_pty() -> None:
    model = ServoBoardModel()
    with run_on_pty(model, baud=115_200) as device:
        driver = ServoDriver(device.path)
        ident = await driver.open()
        assert ident.text == sp.BOARD_ID
        target = [0.3, -0.3, 0.6, -0.6]
        driver.set_angles(target)
        assert await eventually(lambda: driver.feedback is not None and not driver.feedback.moving
                                and driver.feedback.position_rad == pytest.approx(target,
                                                                                  abs=1e-3))
        with device.lock:
            assert model.servo_angle_rad == pytest.approx(target, abs=1e-3)
        assert driver.link_ok
        device.hangup()
        assert await eventually(lambda: driver.failure is not None)
        assert not driver.link_ok
        await driver.close()


async def test_driver_wrong_baud_fails_cleanly() -> None:
    with run_on_pty(ServoBoardModel(), baud=57_600) as device:
        driver = ServoDriver(device.path, 115_200, sp.ServoConfig(identify_interval_s=0.05))
        with pytest.raises(ServoLinkError, match="no reply to identify"):
            await driver.open()
