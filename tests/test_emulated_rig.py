"""The emulated rig (hardware/rospo/emulated_rig.py): the command starts, prints its endpoints and
stops cleanly; the devices answer on real ptys and real UDP; the physics follows the devices."""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from hardware.forces import turret_force_world
from hardware.rospo import natnet, tk3
from hardware.rospo.config import load_rig_config
from hardware.rospo.emulated_rig import EmulatedRigError, rigid_bodies, start_emulated_rig
from hardware.rospo.esc import EscDriver
from hardware.rospo.mocap import MocapClient
from hardware.rospo.mocap_frames import RigidBodyFrame
from hardware.rospo.servo import ServoDriver

ROOT = Path(__file__).resolve().parents[1]
EMULATED_TOML = ROOT / "deploy" / "rig" / "emulated.toml"
ROSPO_TOML = ROOT / "deploy" / "rig" / "rospo.toml"


class LineReader:
    """Lines of a child's stdout with a deadline: os.read on the pipe's fd, so that lines
    already read (and buffered) are never waited for again."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self.fd = proc.stdout.fileno()
        self.buffer = b""

    def line(self, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self.buffer:
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([self.fd], [], [], max(0.0, remaining))
            if not ready:
                raise AssertionError(f"no complete line from the emulated rig: {self.buffer!r}")
            chunk = os.read(self.fd, 4096)
            if not chunk:
                raise AssertionError(f"the emulated rig exited: {self.buffer!r}")
            self.buffer += chunk
        line, self.buffer = self.buffer.split(b"\n", 1)
        return line.decode()


def stop_cleanly(proc: subprocess.Popen[bytes], reader: LineReader, sig: int) -> bytes:
    """Signal the command; it must say it stopped (killed otherwise). Returns its stderr."""
    try:
        if proc.poll() is None:
            proc.send_signal(sig)
            assert reader.line() == "emulated rig stopped"
        return proc.communicate(timeout=30)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def identify_flight_ctrl(path: str, baud: int) -> bytes:
    """Send tk3 '?' on the pty and return the first frame payload that comes back."""
    with serial.Serial(path, baud, timeout=0.2) as port:
        decoder = tk3.FrameDecoder()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            port.write(tk3.encode_frame(tk3.identify_command()))
            for payload in decoder.feed(port.read(256)):
                if payload.startswith(b"?"):
                    return payload
    raise AssertionError("no identify reply")


def server_info(host: str, port: int) -> natnet.ServerInfo:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.5)
        for _ in range(10):
            s.sendto(natnet.build_connect("test"), (host, port))
            try:
                data, _ = s.recvfrom(65536)
            except TimeoutError:
                continue
            message = natnet.parse_packet(data, None)
            if isinstance(message, natnet.ServerInfo):
                return message
    raise AssertionError("no SERVERINFO")


def test_the_command_prints_its_endpoints_serves_them_and_stops_cleanly(tmp_path: Path) -> None:
    resolved = tmp_path / "resolved.toml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(EMULATED_TOML),
         "--write-config", str(resolved)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
    reader = LineReader(proc)
    try:
        assert reader.line() == "emulated rig ready"
        lines = dict(reader.line().split(": ", 1) for _ in range(4))
        assert set(lines) == {"esc", "servo", "mocap", "config"}
        assert lines["config"] == str(resolved)
        esc_path = lines["esc"].split()[0]
        servo_path = lines["servo"].split()[0]
        host, port = lines["mocap"].split()[0].rsplit(":", 1)
        assert "NatNet 3.1" in lines["mocap"] and "120 Hz" in lines["mocap"]
        # the resolved configuration names the same endpoints, and needs nothing emulated
        cfg = load_rig_config(resolved)
        assert (cfg.esc.port, cfg.servo.port) == (esc_path, servo_path)
        assert (cfg.mocap.server, cfg.mocap.command_port) == (host, int(port))
        assert not cfg.needs_emulated_devices()
        # the devices are really there
        assert identify_flight_ctrl(esc_path, cfg.esc.baud) == b"?mkfl1.9"
        assert os.path.exists(servo_path)
        info = server_info(host, int(port))
        assert info.natnet_version == (3, 1, 0, 0) and info.clock_frequency_hz == 10_000_000
    finally:
        err = stop_cleanly(proc, reader, signal.SIGINT)
    assert proc.returncode == 0, err
    assert b"Traceback" not in err


def test_the_command_gives_its_devices_a_priority_and_says_which(tmp_path: Path) -> None:
    """``--priority 0``: no real time asked for, a lower nice value where permitted (as root
    here), else normal scheduling — said on a line of its own, and every thread has it."""
    resolved = tmp_path / "resolved.toml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(EMULATED_TOML),
         "--write-config", str(resolved), "--priority", "0"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
    reader = LineReader(proc)
    try:
        assert reader.line() == "emulated rig ready"
        lines = dict(reader.line().split(": ", 1) for _ in range(5))
        assert set(lines) == {"esc", "servo", "mocap", "scheduling", "config"}
        assert lines["scheduling"] in ("nice -10", "normal (not permitted)")
        if lines["scheduling"] == "nice -10":
            nices = {os.getpriority(os.PRIO_PROCESS, int(tid))
                     for tid in os.listdir(f"/proc/{proc.pid}/task")}
            assert nices == {-10}  # the device threads, the physics and the truth sender
    finally:
        err = stop_cleanly(proc, reader, signal.SIGTERM)
    assert proc.returncode == 0 and b"Traceback" not in err
    bad = subprocess.run(
        [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(EMULATED_TOML),
         "--priority", "100"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--priority must be 0-99, got 100" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_the_command_refuses_a_real_rig_file_in_one_line() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(ROSPO_TOML)],
        cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "[emulate] enabled is false" in out.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", "/nonexistent.toml"],
        cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "cannot read the rig configuration" in bad.stderr


def test_rigid_body_ids_and_names() -> None:
    cfg = load_rig_config(EMULATED_TOML)
    platform, turrets, names = rigid_bodies(cfg)
    assert platform == 1 and turrets == (2, 3, 4, 5)
    assert names == {1: "rospo", 2: "turret1", 3: "turret2", 4: "turret3", 5: "turret4"}
    mixed = dataclasses.replace(cfg, mocap=dataclasses.replace(
        cfg.mocap, platform=2, turrets=("a", 1, "b", 7)))
    platform, turrets, names = rigid_bodies(mixed)
    assert platform == 2 and turrets == (3, 1, 4, 7)  # names take the free ids
    assert names == {2: "platform", 3: "a", 1: "turret2", 4: "b", 7: "turret4"}


def test_only_emulated_configurations_are_accepted() -> None:
    with pytest.raises(EmulatedRigError, match="enabled is false"):
        start_emulated_rig(load_rig_config(ROSPO_TOML))
    cfg = load_rig_config(EMULATED_TOML)
    with pytest.raises(EmulatedRigError, match=r"\[esc\] port must be 'emulated'"):
        start_emulated_rig(cfg.with_endpoints("/dev/ttyUSB0", "emulated", "127.0.0.1", 0))


async def test_motive_streams_the_platform_in_y_up_at_the_frame_rate() -> None:
    with start_emulated_rig(load_rig_config(EMULATED_TOML)) as rig:
        queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
        async with MocapClient(rig.config.mocap_config(), queue=queue) as client:
            assert client.rigid_body_ids == {"rospo": 1, "turret1": 2, "turret2": 3,
                                             "turret3": 4, "turret4": 5}
            frames = [await asyncio.wait_for(queue.get(), 5.0) for _ in range(12)]
    assert rig.closed
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 12))
    steps = [b.time_s - a.time_s for a, b in itertools.pairwise(frames)]
    assert steps == pytest.approx([1 / 120] * 11, abs=1e-6)  # the frames' own time base
    platform = frames[-1].bodies[1]
    # Y-up: the floor is (X, -Z); the platform at rest at the origin, 10 cm above the floor
    assert platform.tracked and platform.position == pytest.approx((0.0, 0.1, 0.0), abs=1e-3)
    turret1 = frames[-1].bodies[2].position
    x, y = rig.config.platform.turret_offsets_m[0]
    assert (turret1[0], -turret1[2]) == pytest.approx((x, y), abs=1e-3)


async def test_the_physics_is_driven_by_the_emulated_devices() -> None:
    cfg = load_rig_config(EMULATED_TOML)
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, ramp_up_s=0.1))
    with start_emulated_rig(cfg) as rig:
        esc = EscDriver(rig.config.esc.port, rig.config.esc.baud, rig.config.esc_config())
        servo = ServoDriver(rig.config.servo.port, rig.config.servo.baud,
                            rig.config.servo_config())
        await esc.open()
        await servo.open()
        try:
            esc.arm()
            servo.set_angles([0.2, 0.2, 0.2, 0.2])
            feeding = True

            async def feed() -> None:
                while feeding:
                    esc.set_speeds([40.0, 40.0, 40.0, 40.0])
                    servo.set_angles([0.2, 0.2, 0.2, 0.2])
                    await asyncio.sleep(0.005)

            feeder = asyncio.create_task(feed())
            await asyncio.wait_for(esc.start(), 5)
            # eventually (the machine may be busy) the physics' turrets are the devices'
            zeros = cfg.servo.zero_offsets_rad
            for _ in range(500):
                speeds = rig.rotor_speeds_hz()
                angles = rig.servo_angles_rad()
                with rig.lock:
                    forces = list(rig.physics.forces)
                    yaw = rig.physics.pose[2]
                    rotor = list(rig.physics.rotor_hz)
                    body = list(rig.physics.servo_rad)
                want_rotor = [speeds[m] for m in cfg.esc.motors]
                want_body = [z + angles[ch - 1] for z, ch in zip(zeros, cfg.servo.channels)]
                if (all(abs(w - 40.0) < 0.5 for w in want_rotor)
                        and angles == pytest.approx([0.2] * 4, abs=1e-3)
                        and rotor == pytest.approx(want_rotor, abs=0.5)
                        and body == pytest.approx(want_body, abs=1e-3)):
                    break
                await asyncio.sleep(0.01)
            feeding = False
            await feeder
        finally:
            await esc.close()
            await servo.close()
    # rotor speeds as the Flight-Ctrl spins them, servo angle + calibration offset
    assert rotor == pytest.approx(want_rotor, abs=0.5)
    assert body == pytest.approx(want_body, abs=1e-3)
    k_w = cfg.platform.thrust_coefficient
    for f, w, s in zip(forces, rotor, body):
        assert f == pytest.approx(turret_force_world(w, s, yaw, k_w), abs=0.02)
        assert math.hypot(*f) == pytest.approx(k_w * 40.0 ** 2, rel=0.03)
    # tangential-ish pushes turn the platform counter-clockwise
    assert rig.truth().omega > 0.0
