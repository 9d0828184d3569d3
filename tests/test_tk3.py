"""tk3 codec against LAAS's reference vectors, malformed input and fuzz."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from hardware.rospo import tk3

DATA = Path(__file__).parent / "data"
VECTORS = DATA / "tk3" / "vectors.json"  # tests/data/README.md: where they come from


@pytest.fixture(scope="module")
def vectors() -> dict:
    return json.loads(VECTORS.read_text())


def _frames(vectors: dict, prefix: str = "") -> list[tuple[str, bytes, bytes]]:
    return [(f["name"], bytes.fromhex(f["wire_hex"]), bytes.fromhex(f["payload_hex"]))
            for f in vectors["frames"] if f["name"].startswith(prefix)]


def _fields(name: str) -> dict[str, str]:
    """'fc_motor:seq=7,state=0x22,...' -> {'seq': '7', 'state': '0x22', ...}."""
    body = name.split(":", 1)[1]
    out: dict[str, str] = {}
    key = None
    for part in body.split(","):
        if "=" in part:
            key, value = part.split("=", 1)
            out[key] = value
        else:  # continuation of a list value, e.g. acc_mm_s2=12,-36,9810
            assert key is not None
            out[key] += "," + part
    return out


# ------------------------------------------------------------------ framing, both directions


def test_every_vector_encodes_to_its_wire_bytes(vectors: dict) -> None:
    frames = _frames(vectors)
    assert len(frames) == len(vectors["frames"]) >= 30
    for name, wire, payload in frames:
        assert tk3.encode_frame(payload) == wire, name


def test_every_vector_decodes_to_its_payload_whole_and_byte_by_byte(vectors: dict) -> None:
    for name, wire, payload in _frames(vectors):
        assert tk3.FrameDecoder().feed(wire) == [payload], name
        dec = tk3.FrameDecoder()
        got = [p for b in wire for p in dec.feed(bytes((b,)))]
        assert got == [payload], name
        assert sum(dec.rejected.values()) == 0, name


def test_all_vectors_back_to_back_in_one_stream(vectors: dict) -> None:
    frames = _frames(vectors)
    dec = tk3.FrameDecoder()
    assert dec.feed(b"".join(w for _, w, _ in frames)) == [p for _, _, p in frames]
    assert dec.frames == len(frames)


def test_streams_entries_every_split(vectors: dict) -> None:
    for stream in vectors["streams"]:
        wire = bytes.fromhex(stream["wire_hex"])
        expected = [bytes.fromhex(p) for p in stream["payloads_hex"]]
        dec = tk3.FrameDecoder()
        assert dec.feed(wire) == expected
        # the stream's point: one abort, one restart, garbage outside frames
        assert dec.rejected["aborted"] == 1
        assert dec.rejected["restarted"] == 1
        assert dec.rejected["outside_frame"] > 0
        for cut in range(1, len(wire)):
            dec = tk3.FrameDecoder()
            assert dec.feed(wire[:cut]) + dec.feed(wire[cut:]) == expected, cut


# ------------------------------------------------------------------ host -> FC commands


def test_velocity_vectors_half_periods_exact(vectors: dict) -> None:
    frames = _frames(vectors, "velocity:")
    assert len(frames) == 7
    for name, wire, payload in frames:
        _, hz_list, periods = name.split(":")
        speeds = [float(v) for v in hz_list.split(",")]
        assert [tk3.half_period_us(w) for w in speeds] == [int(p) for p in periods.split(",")]
        assert tk3.velocity_command(speeds) == payload, name
        assert tk3.encode_frame(tk3.velocity_command(speeds)) == wire, name


def _command_for(name: str) -> bytes:
    kind, _, arg = name.partition(":")
    if kind == "identify":
        return tk3.identify_command()
    if kind.endswith("_period"):
        stream = {"imu": tk3.Stream.IMU, "motor": tk3.Stream.MOTOR,
                  "battery": tk3.Stream.BATTERY}[kind.removesuffix("_period")]
        return tk3.period_command(stream, int(arg))
    if kind == "start":
        return tk3.start_command(int(arg))
    if kind == "stop_all":
        return tk3.stop_command()
    if kind == "stop":
        return tk3.stop_command(int(arg))
    if kind == "throttle":
        percent = arg.split(":")[0]
        return tk3.throttle_command([float(v) for v in percent.split(",")])
    if kind == "beep":
        return tk3.beep_command(int(arg))
    raise AssertionError(f"no encoder for vector {name!r}")


def test_every_host_command_vector_is_produced_by_its_encoder(vectors: dict) -> None:
    names = [(n, w, p) for n, w, p in _frames(vectors)
             if not n.startswith(("velocity:", "fc_"))]
    assert len(names) >= 14
    for name, wire, payload in names:
        cmd = _command_for(name)
        assert cmd == payload, name
        assert tk3.encode_frame(cmd) == wire, name


def test_throttle_raw_values_of_the_vector(vectors: dict) -> None:
    (name, _, payload), = _frames(vectors, "throttle:")
    raw = [int(v) for v in name.split(":")[2].split(",")]
    assert [int.from_bytes(payload[1 + 2 * i:3 + 2 * i], "big", signed=True)
            for i in range(4)] == raw


def test_half_period_edges() -> None:
    assert tk3.half_period_us(0.0) == 32767
    assert tk3.half_period_us(-0.0) == -32767  # copysign keeps the sign of -0.0 like the C host
    assert tk3.half_period_us(1e6 / 65535) == 32767
    assert tk3.half_period_us(-90.0) == -5555
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            tk3.half_period_us(bad)
    with pytest.raises(ValueError):
        tk3.half_period_us(1e7)
    assert tk3.throttle_command([150.0, -150.0]) == b"q\x03\xff\xfc\x01"


def test_encoder_argument_errors() -> None:
    with pytest.raises(ValueError):
        tk3.encode_frame(b"")
    with pytest.raises(ValueError):
        tk3.encode_frame(bytes(65))
    assert tk3.FrameDecoder().feed(tk3.encode_frame(b"^" * 64)) == [b"^" * 64]
    with pytest.raises(ValueError):
        tk3.start_command(0)
    with pytest.raises(ValueError):
        tk3.stop_command(9)
    with pytest.raises(ValueError):
        tk3.velocity_command([])
    with pytest.raises(ValueError):
        tk3.period_command(tk3.Stream.IMU, -1)


# ------------------------------------------------------------------ FC -> host messages


def test_motor_vectors_decode_to_their_fields(vectors: dict) -> None:
    frames = _frames(vectors, "fc_motor:")
    assert len(frames) == 4
    for name, wire, _ in frames:
        f = _fields(name)
        state = int(f["state"], 16)
        period = int(f["period"])
        (msg,) = tk3.MessageDecoder().feed(wire)
        assert isinstance(msg, tk3.MotorData)
        assert msg.seq == int(f["seq"])
        assert msg.motor == state & 0x0F
        assert msg.emergency == bool(state & 0x80)
        assert msg.spinning == bool(state & 0x20)
        assert msg.starting == bool(state & 0x10)
        assert msg.period_us == period
        expected_speed = (1e6 / 2 / period if period else 0.0) if state & 0x20 else 0.0
        assert msg.speed_hz == pytest.approx(expected_speed)
        assert msg.throttle_pct == pytest.approx(int(f["pwm"]) * 100 / 1023)
        assert msg.current_a == pytest.approx(int(f["current_mA"]) / 1000)


def test_battery_imu_id_text_vectors(vectors: dict) -> None:
    for name, wire, _ in _frames(vectors, "fc_battery:"):
        (msg,) = tk3.MessageDecoder().feed(wire)
        f = _fields(name)
        assert msg == tk3.Battery(seq=int(f["seq"]), voltage_v=int(f["mV"]) / 1000)
    (name, wire, _), = _frames(vectors, "fc_imu:")
    f = _fields(name)
    (msg,) = tk3.MessageDecoder().feed(wire)
    assert isinstance(msg, tk3.Imu)
    assert msg.seq == int(f["seq"])
    assert msg.accel == pytest.approx([int(v) / 1000 for v in f["acc_mm_s2"].split(",")])
    assert msg.gyro == pytest.approx([int(v) / 1000 for v in f["gyro_mrad_s"].split(",")])
    assert msg.temperature_raw is None
    (_, wire, _), = _frames(vectors, "fc_id:")
    (msg,) = tk3.MessageDecoder().feed(wire)
    assert msg == tk3.Identity(tk3.FirmwareId("mkfl1.9", "mkfl", (1, 9), True))
    (_, wire, _), = _frames(vectors, "fc_info:")
    (msg,) = tk3.MessageDecoder().feed(wire)
    assert msg == tk3.Text("N", "spinning up")


def test_imu_with_temperature_and_clock_rate() -> None:
    dec = tk3.MessageDecoder()
    payload = b"I\x05" + (100).to_bytes(2, "big", signed=True) * 6 + (-20).to_bytes(
        2, "big", signed=True)
    (imu,) = dec.feed(tk3.encode_frame(payload))
    assert imu.accel == (0.1, 0.1, 0.1) and imu.temperature_raw == -20
    (clock,) = dec.feed(tk3.encode_frame(b"T\x03\x10"))
    assert clock == tk3.ClockRate(motor=3, rate=16)


@pytest.mark.parametrize("payload, reason", [
    (b"M\x01\x21\x00\x00\x00\x00\x00", "bad_length"),  # 8 bytes
    (b"M\x01\x21\x00\x00\x00\x00\x00\x00\x00", "bad_length"),  # 10 bytes
    (b"M\x01\x20\x00\x00\x00\x00\x00\x00", "bad_motor_id"),  # motor 0
    (b"M\x01\x29\x00\x00\x00\x00\x00\x00", "bad_motor_id"),  # motor 9
    (b"B\x01\x3e", "bad_length"),
    (b"B\x01\x3e\x04\x00", "bad_length"),
    (b"I" + bytes(14), "bad_length"),  # 15 bytes
    (b"I" + bytes(12), "bad_length"),
    (b"T\x01", "bad_length"),
    (b"T\x00\x10", "bad_motor_id"),
    (b"Z\x00", "unknown_type"),
    (b"\x00", "unknown_type"),
])
def test_malformed_messages_are_counted_not_raised(payload: bytes, reason: str) -> None:
    dec = tk3.MessageDecoder()
    assert dec.feed(tk3.encode_frame(payload)) == []
    assert dec.rejected == {reason: 1}


def test_non_ascii_text_is_replaced_not_rejected() -> None:
    (msg,) = tk3.MessageDecoder().feed(tk3.encode_frame(b"E\xffover-current"))
    assert msg.level == "E" and msg.text.endswith("over-current")


# ------------------------------------------------------------------ malformed framing


def test_truncated_frame_then_a_good_one() -> None:
    good = tk3.encode_frame(b"B\x01\x3e\x04")
    dec = tk3.FrameDecoder()
    assert dec.feed(good[:-3] + good) == [b"B\x01\x3e\x04"]
    assert dec.rejected["restarted"] == 1


def test_garbage_between_frames_is_counted_and_skipped() -> None:
    a, b = tk3.encode_frame(b"x"), tk3.encode_frame(b"g\x01")
    dec = tk3.FrameDecoder()
    assert dec.feed(b"\x00\xffjunk$!\\" + a + b"$$\x13\\" + b + b"tail") == [b"x", b"g\x01"]
    assert dec.rejected["outside_frame"] == len(b"\x00\xffjunk$!\\") + 4 + 4


def test_oversized_payload_dropped_and_stream_recovers() -> None:
    dec = tk3.FrameDecoder()
    too_long = b"^" + b"a" * 65 + b"$"
    assert dec.feed(too_long + tk3.encode_frame(b"x")) == [b"x"]
    assert dec.rejected["oversized"] == 1
    assert dec.rejected["outside_frame"] == 0  # the dropped frame's tail is not "outside"
    # 64 bytes exactly, escaped bytes count once
    assert dec.feed(tk3.encode_frame(b"$" * 64)) == [b"$" * 64]


@pytest.mark.parametrize("wire, reason", [
    (b"^$", "empty"),
    (b"^ab!", "aborted"),
    (b"^ab\\$", "dangling_escape"),
    (b"^ab\\\\cd$", "bad_escape"),
])
def test_bad_frames_rejected_by_reason(wire: bytes, reason: str) -> None:
    dec = tk3.FrameDecoder()
    assert dec.feed(wire + b"^ok$") == [b"ok"]
    assert dec.rejected == {reason: 1}


def test_abort_is_not_data_even_when_escaped_bytes_follow() -> None:
    dec = tk3.FrameDecoder()
    # an escaped '!' (5C DE) is data; a raw '!' aborts
    assert dec.feed(b"^a\\\xdeb$^c!d$") == [b"a!b"]


# ------------------------------------------------------------------ sequences, firmware


def test_sequence_tracker_duplicates_loss_and_wrap() -> None:
    dec = tk3.MessageDecoder()
    frames = b"".join(tk3.encode_frame(bytes((0x42, seq, 0x3E, 0x04)))
                      for seq in (254, 255, 255, 0, 3, 4))
    got = dec.feed(frames)
    assert [m.seq for m in got] == [254, 255, 0, 3, 4]
    assert dec.sequences.duplicates["B"] == 1
    assert dec.sequences.lost["B"] == 2  # 1 and 2
    assert dec.rejected["duplicate"] == 1


def test_motor_sequences_are_per_motor() -> None:
    dec = tk3.MessageDecoder()
    m1 = tk3.encode_frame(b"M\x07\x21" + bytes(6))
    m2 = tk3.encode_frame(b"M\x07\x22" + bytes(6))
    assert len(dec.feed(m1 + m2)) == 2  # same seq, different motors: not duplicates
    assert dec.feed(m1) == []
    assert dec.sequences.duplicates == {"M1": 1}


@pytest.mark.parametrize("text, family, version, ok", [
    ("mkfl1.9", "mkfl", (1, 9), True),
    ("mkfl1.8", "mkfl", (1, 8), True),
    ("mkfl1.7", "mkfl", (1, 7), False),
    ("mkfl1.10", "mkfl", (1, 10), True),
    ("mkfl2", "mkfl", (2,), True),
    ("1mkbl1.9", "mkbl", (1, 9), True),
    ("chimera1.0", "chimera", (1, 0), True),
    ("flymu1.2", "flymu", (1, 2), False),
    ("arduino", None, (), False),
    ("", None, (), False),
])
def test_firmware_id(text: str, family: str | None, version: tuple, ok: bool) -> None:
    fw = tk3.parse_firmware_id(text)
    assert (fw.family, fw.version, fw.supported) == (family, version, ok)
    if not ok:
        assert ("too old" in fw.describe()) == (family is not None)


# ------------------------------------------------------------------ fuzz


def test_random_bytes_never_raise() -> None:
    rng = random.Random(1234)
    dec = tk3.MessageDecoder()
    alphabet = b"^$\\!MBIT?NAEx\x00\xff"
    for _ in range(3000):
        n = rng.randrange(0, 90)
        if rng.random() < 0.5:
            data = bytes(rng.randrange(256) for _ in range(n))
        else:  # biased towards the special bytes and type letters, to reach deep states
            data = bytes(rng.choice(alphabet) for _ in range(n))
        for msg in dec.feed(data):
            assert isinstance(msg, (tk3.MotorData, tk3.Battery, tk3.Imu, tk3.ClockRate,
                                    tk3.Identity, tk3.Text))
    assert sum(dec.frames.rejected.values()) > 0


def test_random_payloads_round_trip_through_noise() -> None:
    rng = random.Random(99)
    payloads = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 65)))
                for _ in range(2000)]
    noise = bytes(b for b in range(256) if b != tk3.FRAME_START)
    wire = bytearray()
    for p in payloads:
        wire += bytes(rng.choice(noise) for _ in range(rng.randrange(0, 4)))
        wire += tk3.encode_frame(p)
    dec = tk3.FrameDecoder()
    got: list[bytes] = []
    i = 0
    while i < len(wire):  # random chunking
        j = i + rng.randrange(1, 40)
        got += dec.feed(bytes(wire[i:j]))
        i = j
    assert got == payloads
