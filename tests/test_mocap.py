"""The asyncio NatNet client against the emulated Motive, over real UDP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import math
import random
import select
import socket
import struct
from collections import Counter
from collections.abc import AsyncIterator, Callable

import pytest

from hardware.pose_velocity import PlanarVelocityTracker, planar_pose
from hardware.rospo import natnet
from hardware.rospo.emulated_motive import TICK0, EmulatedMotive, EmulatorConfig
from hardware.rospo.mocap import (
    MIN_RECEIVE_BUFFER,
    MocapClient,
    MocapConfig,
    MocapConfigError,
    MocapError,
)
from hardware.rospo.mocap_frames import RigidBodyFrame

HOST = "127.0.0.1"
BODIES = {1: "platform", 2: "turret 1", 3: "turret 2"}


def moving_poses(t: float) -> dict[int, tuple]:
    """Z-up poses: the platform translates at (0.1, 0.05) m/s and turns at 0.5 rad/s."""
    yaw = 0.2 + 0.5 * t
    platform = (1.0 + 0.1 * t, 0.5 + 0.05 * t, 0.02, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return {
        1: (*platform, True),
        2: (2.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, True),
        3: (0.0, 2.0, 0.1, 0.0, 0.0, 0.0, 1.0, t < 0.05),  # lost after 50 ms
    }


async def until(condition: Callable[[], bool], timeout: float = 5.0) -> None:
    """Wait for a condition (a liveness bound on a busy machine, not a timing assertion)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not condition():
        if loop.time() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.002)


async def next_frames(queue: asyncio.Queue[RigidBodyFrame], n: int) -> list[RigidBodyFrame]:
    return [await asyncio.wait_for(queue.get(), 5.0) for _ in range(n)]


def client_config(motive: EmulatedMotive, **overrides) -> MocapConfig:
    host, port = motive.command_address
    settings = {
        "server": host,
        "command_port": port,
        "data_port": 0,
        "interface": HOST,
        "handshake_timeout_s": 0.5,
        **overrides,
    }
    return MocapConfig(**settings)


@pytest.fixture
async def motive() -> AsyncIterator[EmulatedMotive]:
    """A Motive streaming nothing by itself: the tests emit each frame."""
    server = EmulatedMotive(
        EmulatorConfig(rate_hz=None, rigid_bodies=BODIES, natnet_version=(3, 1, 0, 0)),
        moving_poses,
    )
    await server.start()
    yield server
    await server.close()


@pytest.fixture
async def client(motive: EmulatedMotive) -> AsyncIterator[tuple[MocapClient, asyncio.Queue]]:
    queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
    c = MocapClient(client_config(motive), queue=queue)
    await c.start()
    yield c, queue
    await c.close()


def raw_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    return s


async def test_handshake_names_and_frames(motive: EmulatedMotive, client) -> None:
    c, queue = client
    assert c.version == (3, 1, 0, 0)
    assert c.clock_frequency_hz == motive.config.clock_frequency_hz
    assert c.rigid_body_ids == {"platform": 1, "turret 1": 2, "turret 2": 3}
    assert c.resolve("turret 2") == 3 and c.resolve(7) == 7
    with pytest.raises(MocapError, match="no rigid body named 'turret 9'"):
        c.resolve("turret 9")
    sent = [motive.emit_frame() for _ in range(10)]
    got = await next_frames(queue, 10)
    assert [f.frame_number for f in got] == [f.frame_number for f in sent]
    assert [f.frame_number for f in got] == list(range(1, 11))
    freq = motive.config.clock_frequency_hz
    for k, f in enumerate(got):
        # time base: mid-exposure ticks / clock frequency, not arrival
        assert f.time_s == (TICK0 + round(k / 120 * freq)) / freq
        assert f.timestamp_s == pytest.approx(k / 120)
        assert f.latency_s == pytest.approx(0.0054)
        assert f.missed_frames == 0 and not f.restarted and not f.models_changed
        truth = moving_poses(k / 120)
        assert set(f.bodies) == {1, 2, 3}
        for rid, pose in f.bodies.items():
            if truth[rid][7]:
                assert pose.position == pytest.approx(truth[rid][:3], abs=1e-6)
                assert pose.orientation == pytest.approx(truth[rid][3:7], abs=1e-6)
        assert f.bodies[1].tracked and f.bodies[2].tracked
        assert f.bodies[3].tracked is (k / 120 < 0.05)
    # a lost body keeps its last pose, flagged untracked (as Motive does)
    assert got[-1].bodies[3].position == got[5].bodies[3].position
    assert c.stats.frames == 10 and c.stats.gaps == 0 and not c.stats.rejected
    assert c.last_frame == got[-1]


async def test_gaps_duplicates_out_of_order_and_restarts(motive: EmulatedMotive, client) -> None:
    c, queue = client
    for _ in range(3):
        motive.emit_frame()
    motive.emit_frame(drop=True)
    motive.emit_frame(drop=True)
    motive.emit_frame()  # frame 6 after 3: two missed
    got = await next_frames(queue, 4)
    assert [f.frame_number for f in got] == [1, 2, 3, 6]
    assert got[-1].missed_frames == 2
    assert (c.stats.gaps, c.stats.missed_frames) == (1, 2)

    version = motive.version
    motive.send_to_clients(motive._last_packet)  # the same frame again
    motive.send_to_clients(natnet.build_frame_of_data(natnet.FrameOfData(frame_number=4), version))
    motive.send_to_clients(natnet.build_frame_of_data(natnet.FrameOfData(frame_number=7), version))
    (f7,) = await next_frames(queue, 1)
    assert f7.frame_number == 7 and f7.missed_frames == 0
    assert (c.stats.duplicates, c.stats.out_of_order) == (1, 1)
    motive.send_to_clients(
        natnet.build_frame_of_data(natnet.FrameOfData(frame_number=500), version)
    )
    # far below the last number: a new sequence (Motive restarted), accepted and marked
    motive.send_to_clients(natnet.build_frame_of_data(natnet.FrameOfData(frame_number=1), version))
    jump, restart = await next_frames(queue, 2)
    assert jump.missed_frames == 492 and (c.stats.gaps, c.stats.missed_frames) == (2, 494)
    assert restart.frame_number == 1 and restart.restarted and restart.missed_frames == 0
    assert c.stats.restarts == 1 and c.stats.frames == 7
    assert queue.empty()


async def test_garbage_datagrams_are_counted_and_ignored(motive: EmulatedMotive, client) -> None:
    c, queue = client
    good = natnet.build_frame_of_data(
        natnet.FrameOfData(
            frame_number=50,
            rigid_bodies=(natnet.RigidBody(1, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1),),
        ),
        motive.version,
    )
    truncated = good[:-9]
    garbage = {
        b"": "too_short",
        b"\x07": "too_short",
        good[:-1]: "payload_length",
        truncated[:2] + struct.pack("<H", len(truncated) - 4) + truncated[4:]: "truncated",
        good[:-4] + b"\x01\x00\x00\x00": "end_tag",
        b"\x63\x00\x00\x00": "unknown_message_id",
        natnet.build_keepalive(): "unexpected_message",
    }
    rng = random.Random(7)
    noise = [bytes(rng.getrandbits(8) for _ in range(rng.randrange(5, 300))) for _ in range(50)]
    sender = raw_socket()
    try:
        for target in (c.local_command_address, c.local_data_address):
            for datagram in garbage:
                sender.sendto(datagram, target)
            for datagram in noise:
                sender.sendto(datagram, target)
        await until(lambda: c.stats.datagrams >= 2 + 2 * (len(garbage) + len(noise)))
    finally:
        sender.close()
    expected = Counter({reason: 2 for reason in garbage.values()})
    for reason, count in expected.items():
        assert c.stats.rejected[reason] >= count, reason
    assert sum(c.stats.rejected.values()) == 2 * (len(garbage) + len(noise))
    assert c.stats.frames == 0 and queue.empty()
    # and the client carries on
    motive.emit_frame()
    (f,) = await next_frames(queue, 1)
    assert f.frame_number == 1


async def test_frames_are_also_accepted_on_the_data_port(motive: EmulatedMotive, client) -> None:
    c, queue = client
    packet = natnet.build_frame_of_data(natnet.FrameOfData(frame_number=99), motive.version)
    sender = raw_socket()
    try:
        sender.sendto(packet, c.local_data_address)
        (f,) = await next_frames(queue, 1)
    finally:
        sender.close()
    assert f.frame_number == 99 and f.bodies == {}


async def test_models_changed_refreshes_the_names(motive: EmulatedMotive) -> None:
    queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
    async with MocapClient(client_config(motive, modeldef_interval_s=0.05), queue=queue) as c:
        requests_before = c.stats.modeldef_requests
        motive.set_rigid_bodies({1: "platform", 5: "turret 4"})
        motive.emit_frame()
        (f,) = await next_frames(queue, 1)
        assert f.models_changed
        # flagged right after the start-up request: deferred, not lost
        await until(lambda: "turret 4" in c.rigid_body_ids)
        assert c.rigid_body_ids == {"platform": 1, "turret 4": 5}
        assert c.stats.modeldef_requests == requests_before + 1
        motive.emit_frame()
        (g,) = await next_frames(queue, 1)
        assert not g.models_changed


async def test_requests_echo_and_keepalives(motive: EmulatedMotive) -> None:
    async with MocapClient(client_config(motive, keepalive_interval_s=0.02)) as c:
        rate = await c.request("FrameRate")
        assert isinstance(rate, natnet.Response) and rate.as_float32() == 120.0
        assert isinstance(await c.request("NoSuchThing"), natnet.UnrecognizedRequest)
        sent, response, received = await c.echo()
        assert received >= sent and response.server_ticks > TICK0
        await until(lambda: motive.requests["KeepAlive"] >= 2)
        assert c.stats.keepalives >= 2
        assert motive.requests["Connect"] == 1
    # a closed client is gone: nothing more arrives
    assert c.local_data_address is None


async def test_queue_overflow_keeps_the_freshest_frames(motive: EmulatedMotive) -> None:
    queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue(maxsize=2)
    seen: list[int] = []
    async with MocapClient(
        client_config(motive), queue=queue, on_frame=lambda f: seen.append(f.frame_number)
    ) as c:
        for _ in range(5):
            motive.emit_frame()
        await until(lambda: c.stats.frames == 5)
        assert seen == [1, 2, 3, 4, 5]
        assert [queue.get_nowait().frame_number for _ in range(2)] == [4, 5]
        assert c.stats.queue_overflows == 3


async def test_a_failing_callback_does_not_stop_the_client(motive: EmulatedMotive) -> None:
    def broken(frame: RigidBodyFrame) -> None:
        raise RuntimeError("consumer bug")

    queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
    async with MocapClient(client_config(motive), on_frame=broken, queue=queue) as c:
        motive.emit_frame()
        motive.emit_frame()
        await next_frames(queue, 2)
        assert c.stats.callback_errors == 2


async def test_no_server_is_one_clear_error() -> None:
    silent = raw_socket()  # bound, never answers: no ICMP either
    try:
        cfg = MocapConfig(
            server=HOST,
            command_port=silent.getsockname()[1],
            data_port=None,
            interface=HOST,
            handshake_timeout_s=0.05,
            handshake_attempts=2,
        )
        with pytest.raises(MocapError, match=r"no answer from Motive at 127\.0\.0\.1:\d+ after 2"):
            await MocapClient(cfg).start()
    finally:
        silent.close()


def test_bad_configuration_is_rejected() -> None:
    with pytest.raises(MocapConfigError, match="mode"):
        MocapConfig(mode="broadcast")  # type: ignore[arg-type]
    with pytest.raises(MocapConfigError, match="command_port 70000"):
        MocapConfig(command_port=70000)
    with pytest.raises(MocapConfigError, match="multicast mode needs a data_port"):
        MocapConfig(mode="multicast", data_port=None)
    with pytest.raises(MocapConfigError, match="time_base"):
        MocapConfig(time_base="arrival")  # type: ignore[arg-type]


async def test_frames_larger_than_the_mtu(motive: EmulatedMotive, client) -> None:
    c, queue = client
    for transport in (c._command, c._data):
        sock = transport.get_extra_info("socket")
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= MIN_RECEIVE_BUFFER
    markers = tuple((float(i), 0.5, -0.25) for i in range(4000))  # 48 kB of marker positions
    big = natnet.FrameOfData(frame_number=3, other_markers=markers)
    packet = natnet.build_frame_of_data(big, motive.version)
    assert len(packet) > 48_000
    motive.send_to_clients(packet)
    (f,) = await next_frames(queue, 1)
    assert f.frame_number == 3 and not c.stats.rejected


async def test_emulated_motive_counts_bad_requests(motive: EmulatedMotive) -> None:
    sender = raw_socket()
    try:
        for datagram in (b"\x01", b"\x0a\x00\x05\x00", b"\xff\xff\x00\x00"):
            sender.sendto(datagram, motive.command_address)
        await until(lambda: sum(motive.rejected.values()) == 3)
    finally:
        sender.close()
    assert motive.rejected == Counter(
        {"too_short": 1, "payload_length": 1, "unknown_message_id": 1}
    )


async def test_streaming_y_up_with_noise_and_drops_through_the_tracker() -> None:
    config = EmulatorConfig(
        rate_hz=240.0,
        rigid_bodies=BODIES,
        natnet_version=(4, 1, 0, 0),
        up_axis="y",
        position_noise_m=0.1e-3,
        drop_probability=0.05,
        seed=3,
    )
    async with EmulatedMotive(config, moving_poses) as motive:
        queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
        async with MocapClient(client_config(motive), queue=queue) as c:
            assert c.version == (4, 1, 0, 0)
            frames = await next_frames(queue, 150)
    tracker = PlanarVelocityTracker(up_axis="y")
    errors = []
    for f in frames:
        out = tracker.update(f.frame_number, f.time_s, f.bodies, f.models_changed)
        # the floor mapping gives back the Z-up poses the emulator was fed
        t = f.timestamp_s
        p = planar_pose(f.bodies[1], "y")
        truth = moving_poses(t)[1]
        assert (p.x, p.y) == pytest.approx(truth[:2], abs=1e-3)
        assert p.yaw == pytest.approx(math.remainder(0.2 + 0.5 * t, 2 * math.pi), abs=1e-6)
        if 1 in out:
            errors.append((out[1].vx - 0.1, out[1].vy - 0.05, out[1].omega - 0.5))
        if t >= 0.05:
            assert 3 not in out  # the lost turret gets no velocity
    numbers = [f.frame_number for f in frames]
    assert c.stats.missed_frames == numbers[-1] - numbers[0] + 1 - len(frames)
    assert tracker.resets["frame_gap"] == c.stats.gaps > 0  # 5 % of frames dropped
    assert errors
    # noise 0.1 mm at 240 Hz over 9 frames: ~3 mm/s per axis; orientation is noise-free
    assert all(abs(e[0]) < 0.02 and abs(e[1]) < 0.02 for e in errors)
    assert all(abs(e[2]) < 1e-3 for e in errors)
    assert abs(sum(e[0] for e in errors) / len(errors)) < 0.005


def multicast_loopback_works(group: str, port: int) -> bool:
    """Can this machine deliver multicast from 127.0.0.1 to a group member on 127.0.0.1?"""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        receiver.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        receiver.bind(("", port))
        receiver.setsockopt(
            socket.IPPROTO_IP,
            socket.IP_ADD_MEMBERSHIP,
            socket.inet_aton(group) + socket.inet_aton(HOST),
        )
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(HOST))
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sender.sendto(b"probe", (group, port))
        ready, _, _ = select.select([receiver], [], [], 1.0)
        return bool(ready) and receiver.recv(64) == b"probe"
    except OSError:
        return False
    finally:
        receiver.close()
        sender.close()


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def test_multicast_on_loopback() -> None:
    group, port = "239.255.42.99", free_udp_port()
    if not multicast_loopback_works(group, port):
        pytest.skip("this machine does not deliver multicast on the loopback interface")
    config = EmulatorConfig(
        rate_hz=None,
        rigid_bodies=BODIES,
        multicast_group=group,
        multicast_port=port,
        multicast_interface=HOST,
    )
    async with EmulatedMotive(config, moving_poses) as motive:
        queue: asyncio.Queue[RigidBodyFrame] = asyncio.Queue()
        cfg = client_config(motive, mode="multicast", data_port=port, multicast_group=group)
        async with MocapClient(cfg, queue=queue) as c:
            assert c.server_info.multicast and c.server_info.multicast_address == group
            for _ in range(5):
                motive.emit_frame()
            frames = await next_frames(queue, 5)
            assert [f.frame_number for f in frames] == [1, 2, 3, 4, 5]
            assert c.local_data_address[1] == port
            assert c.stats.keepalives == 0  # multicast needs none
    assert motive.clients  # the handshake still went through the command port
