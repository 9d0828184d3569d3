"""The real-rig backend (hardware/rospo/rig.py) against the emulated rig: the real drivers on real
pseudo-terminals (emulated Flight-Ctrl and servo board) and real UDP on loopback (emulated
Motive), around the simulated platform. Waits are liveness bounds, never timing assertions."""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import struct
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest

from hardware.backend import ForceCommand, RigTick
from hardware.forces import turret_force_world
from hardware.rospo import esc_protocol as ep
from hardware.rospo import tk3
from hardware.rospo.config import RigConfig, RigConfigError, load_rig_config
from hardware.rospo.emulated_rig import EmulatedRig, start_emulated_rig
from hardware.rospo.rig import RigStartError, RospoRig
from transport import codec

EMULATED_TOML = Path(__file__).resolve().parents[1] / "deploy" / "rig" / "emulated.toml"
AGENTS = (1, 2, 3, 4)
TICK_S = 0.002

Commands = dict[int, tuple[float, float]] | None


def fast_config(**safety: float) -> RigConfig:
    """emulated.toml with short ramps, so that each test takes a second or two, and timeouts
    long enough that the emulated devices (threads of this process, on a shared machine) are
    not taken for dead when the machine is busy."""
    cfg = load_rig_config(EMULATED_TOML)
    settings = {"ramp_up_s": 0.2, "ramp_down_s": 0.25, "command_timeout_s": 0.5,
                "mocap_timeout_s": 0.4, "servo_timeout_s": 1.0, **safety}
    # No real-time scheduling here: it would make the test process (with the emulated
    # devices' threads in it) SCHED_FIFO; `test_realtime_*` covers it.
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, **settings),
                               esc=dataclasses.replace(cfg.esc, realtime_priority=0))


@pytest.fixture
def emulated() -> Iterator[EmulatedRig]:
    rig = start_emulated_rig(fast_config())
    yield rig
    rig.close()


@pytest.fixture
async def armed(emulated: EmulatedRig) -> AsyncIterator[RospoRig]:
    async with RospoRig(emulated.config, AGENTS, arm=True) as rig:
        yield rig


class Ticker:
    """Ticks a backend at ~500 Hz of loop time, like the hardware process."""

    def __init__(self, rig: RospoRig) -> None:
        self.rig = rig
        self.k = 0
        self.t0: float | None = None
        self.ticks: list[RigTick] = []
        self.phases: list[ep.Phase] = []

    async def run(self, commands: Callable[[], Commands], until: Callable[[RigTick], bool],
                  timeout_s: float = 8.0) -> RigTick:
        loop = asyncio.get_running_loop()
        if self.t0 is None:
            self.t0 = loop.time()
        deadline = loop.time() + timeout_s
        while True:
            tick = await self.rig.tick(self.k, loop.time() - self.t0, commands())
            self.k += 1
            self.ticks.append(tick)
            assert self.rig.esc is not None
            self.phases.append(self.rig.esc.phase)
            if until(tick):
                return tick
            if loop.time() > deadline:
                raise AssertionError(f"condition not reached; status {tick.status}, "
                                     f"stops {self.rig.stop_reasons}")
            await asyncio.sleep(TICK_S)


def tangential(emulated: EmulatedRig, magnitude: float) -> Callable[[], Commands]:
    """Fresh commands every call (new tuple objects): each turret pushes along its neutral
    direction (servo ~0, always reachable) at the platform's present yaw."""
    zeros = emulated.config.servo.zero_offsets_rad

    def commands() -> Commands:
        yaw = emulated.platform_yaw()
        return {a: (magnitude * math.cos(yaw + z), magnitude * math.sin(yaw + z))
                for a, z in zip(AGENTS, zeros)}

    return commands


def running(rig: RospoRig) -> Callable[[RigTick], bool]:
    return lambda tick: rig.esc is not None and rig.esc.phase is ep.Phase.RUNNING


def model_rotors(emulated: EmulatedRig) -> dict[int, float]:
    return emulated.rotor_speeds_hz()


def rotors_stopped(emulated: EmulatedRig) -> bool:
    with emulated.esc_server.lock:
        return not any(emulated.flight_ctrl.spinning(m) for m in emulated.config.esc.motors)


def received_since(emulated: EmulatedRig, t: float) -> list[bytes]:
    """Frames (payloads) the emulated Flight-Ctrl received at or after its clock time ``t``."""
    with emulated.esc_server.lock:
        return [p for tp, p in emulated.flight_ctrl.received if tp >= t]


def w_speeds(payload: bytes) -> list[float]:
    """Speeds (Hz) of a ``w`` payload, motor 1 first."""
    return [tk3.speed_from_half_period(h) for (h,) in struct.iter_unpack(">h", payload[1:])]


def commands_received(emulated: EmulatedRig, letter: str) -> int:
    with emulated.esc_server.lock:
        return emulated.flight_ctrl.command_counts[letter]


async def start_motors(rig: RospoRig, emulated: EmulatedRig, magnitude: float = 0.3) -> Ticker:
    ticker = Ticker(rig)
    await ticker.run(tangential(emulated, magnitude), running(rig))
    # past the 0.2 s speed ramp, the rotors at the commanded speed
    target = math.sqrt(magnitude / rig.config.platform.thrust_coefficient)
    await ticker.run(tangential(emulated, magnitude), lambda tick: all(
        abs(w - target) < 0.02 * target for w in tick.status["rotor_hz"]))
    return ticker


# ------------------------------------------------------------------ measurements and truth


async def test_truth_and_measurements_of_the_platform_at_rest(emulated: EmulatedRig) -> None:
    async with RospoRig(emulated.config, AGENTS, arm=False) as rig:
        ticker = Ticker(rig)
        tick = await ticker.run(lambda: None, lambda tick: tick.truth is not None
                                and tick.status["battery_v"] is not None)
        truth = tick.truth
        assert truth is not None
        assert truth["p_c"] == pytest.approx([0.0, 0.0], abs=1e-3)
        assert truth["theta"] == pytest.approx(0.0, abs=1e-3)
        assert truth["omega"] == pytest.approx(0.0, abs=0.01)
        offsets = emulated.config.platform.turret_offsets_m
        assert truth["contacts"] == [pytest.approx(list(o), abs=1e-3) for o in offsets]
        assert (truth["m"], truth["J"]) == (5.35, 0.6156)
        assert sum(z[0] for z in truth["z"]) == pytest.approx(0.0, abs=1e-9)
        status = tick.status
        assert status["rig"] == "rospo" and status["armed"] is False and status["fault"] is None
        assert status["battery_v"] == pytest.approx(16.2, abs=0.1)
        assert status["rotor_hz"] == [0.0] * 4 and status["tracked"] is True
        for m in tick.meas.values():
            assert m.f == (0.0, 0.0) and m.vel == pytest.approx((0.0, 0.0), abs=0.01)
        assert set(tick.meas) == set(AGENTS)
        # what the hardware process publishes from it passes the message schemas
        codec.validate("truth", {"v": 1, "k": tick.k, "t": tick.t, **truth})
        codec.validate("status", {"v": 1, "k": tick.k, "t": tick.t, **status})
    assert rig.stop_reasons == []


async def test_forces_follow_the_emulated_rotors_and_servos(emulated: EmulatedRig,
                                                           armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated, magnitude=0.3)
    command = tangential(emulated, 0.3)
    # let the platform spin up a little, then compare at many ticks
    await ticker.run(command, lambda tick: abs(emulated.truth().omega) > 0.3)
    k_w = rig.config.platform.thrust_coefficient
    errors: list[float] = []
    magnitudes: list[float] = []
    for _ in range(50):
        tick = await ticker.run(command, lambda tick: True)
        speeds = model_rotors(emulated)
        angles = emulated.servo_angles_rad()
        yaw = emulated.platform_yaw()
        for i, agent in enumerate(AGENTS):
            z = rig.config.servo.zero_offsets_rad[i]
            expected = turret_force_world(speeds[i + 1], angles[i], yaw + z, k_w)
            measured = tick.meas[agent].f
            errors.append(math.hypot(measured[0] - expected[0], measured[1] - expected[1]))
            magnitudes.append(math.hypot(*measured))
        await asyncio.sleep(TICK_S)
    # the devices are sampled a moment after the tick (motor data 100 Hz, feedback 50 Hz): a
    # few ms of rotation apart; a stalled moment on a busy machine may add an outlier
    errors.sort()
    magnitudes.sort()
    assert len(errors) == 200
    assert errors[100] < 0.01 and errors[180] < 0.03
    # As commanded. A starved host lets the emulated ESC's 50 ms watchdog slow a rotor now and
    # then, and once in a loaded full-suite run for most of these ticks (median 0.263 N): the
    # forces still followed the rotors (above); the upper quartile is what the rotors reach.
    assert magnitudes[150] == pytest.approx(0.3, rel=0.03)
    assert magnitudes[100] == pytest.approx(0.3, rel=0.2)
    # contact velocities from the turrets' mocap poses match the physics (33 ms filter lag)
    truth = emulated.truth()
    tick = ticker.ticks[-1]
    for i, agent in enumerate(AGENTS):
        v = tick.meas[agent].vel
        want = truth.contact_velocities[i]
        assert math.hypot(*v) > 0.05  # it moves
        assert math.hypot(v[0] - want[0], v[1] - want[1]) < 0.03 + 0.15 * math.hypot(*want)
    assert tick.truth is not None
    assert tick.truth["omega"] == pytest.approx(truth.omega, abs=0.1 + 0.1 * abs(truth.omega))
    assert rig.stale["velocity_from_platform"] == 0
    assert commands_received(emulated, "g") >= 4 and rig.stop_reasons == []


# ------------------------------------------------------------------ safety


async def test_no_start_command_reaches_the_flight_ctrl_without_arm(emulated: EmulatedRig) -> None:
    async with RospoRig(emulated.config, AGENTS, arm=False) as rig:
        ticker = Ticker(rig)
        command = tangential(emulated, 1.0)
        await ticker.run(command, lambda tick: tick.truth is not None)
        await ticker.run(command, lambda tick: ticker.k > 400)  # commands for ~1 s
        # bad commands are counted and dropped, never raised into the tick
        await ticker.run(lambda: {1: (math.nan, 0.0), 2: "push", 9: (1.0, 0.0), 3: None},
                         lambda tick: True)
        assert rig.rejected_commands == {"not_finite": 1, "not_a_vector": 2, "unknown_agent": 1}
        # open loop without arm: no excitation either
        await ticker.run(lambda: None, lambda tick: ticker.k > 500)
        assert rig.esc is not None
        assert rig.esc.session.sent["g"] == 0 and rig.esc.session.refused_starts == 0
        assert not rig.esc.armed and all(p is ep.Phase.IDLE for p in ticker.phases)
        assert all(t.status["armed"] is False for t in ticker.ticks)
    assert commands_received(emulated, "g") == 0
    assert commands_received(emulated, "w") == 0
    assert model_rotors(emulated) == {1: 0.0, 2: 0.0, 3: 0.0, 4: 0.0}
    with emulated.servo_server.lock:
        assert not emulated.servo_board.commanded  # the servos did not move either


async def test_a_stale_command_ramps_down_then_stops(emulated: EmulatedRig,
                                                     armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    fresh = tangential(emulated, 0.3)
    last = fresh()

    def agent3_silent() -> Commands:
        # agents 1, 2, 4 keep sending; agent 3's entry is the same object as before
        new = fresh()
        new[3] = last[3]
        return new

    before = ticker.k
    t_silent = ticker.ticks[-1].t  # agent 3's last new command went in at this tick
    model_t_silent = time.monotonic()  # the emulated Flight-Ctrl's clock
    g_before = commands_received(emulated, "g")
    await ticker.run(agent3_silent, lambda tick: bool(rig.stop_reasons))
    (t_stop, reason), = rig.stop_reasons
    assert reason.startswith("command timeout: last set-point")
    assert "agent 3 sent no fresh command for " in reason  # who missed the deadline
    safety = rig.config.safety  # never earlier than timeout + ramp (later on a busy machine)
    assert t_stop - t_silent >= safety.command_timeout_s + safety.ramp_down_s - 0.01
    silent = float(reason.split("no fresh command for ")[1].split(" s")[0])
    assert silent >= safety.command_timeout_s + safety.ramp_down_s - 0.01  # since its last one
    assert ep.Phase.RAMPING_DOWN in ticker.phases[before:]
    await ticker.run(fresh, lambda tick: rotors_stopped(emulated))
    # on the wire: set-points ramped down (never up) to the lowest speed, then x
    frames = received_since(emulated, model_t_silent)
    first_x = next(i for i, p in enumerate(frames) if p == b"x")
    ramp = [w_speeds(p)[2] for p in frames[:first_x] if p[:1] == b"w"]
    lowest = rig.config.platform.speed_limits_hz[0]
    assert ramp[0] > lowest + 2.0 and ramp[-1] == pytest.approx(lowest, abs=0.01)
    assert all(b <= a + 1e-6 for a, b in itertools.pairwise(ramp))
    assert len({round(w, 1) for w in ramp}) > 5  # gradually, not at once
    # the stop is final: fresh commands do not start the motors again
    for _ in range(100):
        await ticker.run(fresh, lambda tick: True)
        await asyncio.sleep(TICK_S)
    assert commands_received(emulated, "g") == g_before and rig.halted
    assert ticker.ticks[-1].status["fault"] == reason and not ticker.ticks[-1].status["armed"]


async def test_an_esc_emergency_stops_the_motors(emulated: EmulatedRig, armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    with emulated.esc_server.lock:
        emulated.flight_ctrl.inject_emergency(2)
    fresh = tangential(emulated, 0.3)
    await ticker.run(fresh, lambda tick: bool(rig.stop_reasons))
    assert [r for _, r in rig.stop_reasons] == ["emergency on motor 2"]
    await ticker.run(fresh, lambda tick: rotors_stopped(emulated))
    assert commands_received(emulated, "x") >= 1
    assert ticker.ticks[-1].status["fault"] == "emergency on motor 2"


async def test_losing_the_platform_in_mocap_stops_the_motors(emulated: EmulatedRig,
                                                             armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    emulated.hide(emulated.platform_id)
    fresh = tangential(emulated, 0.3)
    await ticker.run(fresh, lambda tick: bool(rig.stop_reasons))
    (_, reason), = rig.stop_reasons
    assert reason.startswith("mocap: platform untracked for") and "(> 0.4 s)" in reason
    # frames kept coming: Motive said so, nobody was late
    assert "Motive's frames say it is not tracked" in reason
    await ticker.run(fresh, lambda tick: rotors_stopped(emulated))
    assert ticker.ticks[-1].truth is None or not ticker.ticks[-1].status["tracked"]


async def test_an_esc_serial_hangup_stops_the_motors(emulated: EmulatedRig,
                                                     armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    emulated.esc_server.hangup()
    await ticker.run(tangential(emulated, 0.3), lambda tick: bool(rig.stop_reasons))
    (_, reason), = rig.stop_reasons
    assert reason.startswith("serial lost: ")
    assert rig.esc is not None and rig.esc.phase is ep.Phase.CLOSED
    assert ticker.ticks[-1].status["fault"] == reason


async def test_a_servo_serial_hangup_stops_the_motors(emulated: EmulatedRig,
                                                      armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    emulated.servo_server.hangup()
    fresh = tangential(emulated, 0.3)
    await ticker.run(fresh, lambda tick: bool(rig.stop_reasons))
    (_, reason), = rig.stop_reasons
    assert reason.startswith("servo link lost: ")
    await ticker.run(fresh, lambda tick: rotors_stopped(emulated))


async def test_stop_is_first_idempotent_and_every_reason_is_kept(emulated: EmulatedRig,
                                                                 armed: RospoRig) -> None:
    rig = armed
    ticker = await start_motors(rig, emulated)
    x_before = commands_received(emulated, "x")
    g_before = commands_received(emulated, "g")
    await rig.stop("operator: Ctrl-C")
    await rig.stop("duration reached")
    assert [r for _, r in rig.stop_reasons] == ["operator: Ctrl-C", "duration reached"]
    t1, t2 = (t for t, _ in rig.stop_reasons)
    assert 0 < t1 <= t2
    assert rig.esc is not None and rig.esc.phase is ep.Phase.IDLE and not rig.esc.armed
    fresh = tangential(emulated, 0.3)
    await ticker.run(fresh, lambda tick: rotors_stopped(emulated))
    assert commands_received(emulated, "x") > x_before
    for _ in range(100):
        await ticker.run(fresh, lambda tick: True)
        await asyncio.sleep(TICK_S)
    assert commands_received(emulated, "g") == g_before  # never started again


async def test_open_loop_excitation_turns_the_platform(emulated: EmulatedRig,
                                                       armed: RospoRig) -> None:
    rig = armed
    ticker = Ticker(rig)
    await ticker.run(lambda: None, running(rig))
    tick = await ticker.run(lambda: None, lambda tick: emulated.truth().omega > 0.5)
    assert tick.truth is not None and tick.truth["omega"] > 0.3  # the profile's positive ω
    assert rig.stop_reasons == [] and commands_received(emulated, "g") >= 4


async def test_motors_wait_for_the_servo_boards_feedback(emulated: EmulatedRig,
                                                         armed: RospoRig) -> None:
    """Armed, tracked and commanded, but the servo board's feedback has stopped: nothing starts
    (the safety check would stop the motors at once); they start when it flows again."""
    rig = armed
    board = emulated.servo_board
    with emulated.servo_server.lock:
        board.poll = lambda now: b""  # type: ignore[method-assign]  # the board goes quiet
    ticker = Ticker(rig)
    command = tangential(emulated, 0.3)
    assert rig.servo is not None
    await ticker.run(dict, lambda tick: rig.servo is not None and not rig.servo.link_ok)
    start = ticker.k
    await ticker.run(command, lambda tick: ticker.k > start + 400)  # ~1 s of commands
    assert commands_received(emulated, "g") == 0 and rig.esc is not None
    assert rig.esc.phase is ep.Phase.IDLE and rig.stop_reasons == []
    with emulated.servo_server.lock:
        del board.poll  # talking again
    await ticker.run(command, running(rig))
    assert rig.stop_reasons == []


async def test_motors_wait_for_the_platform_to_be_tracked(emulated: EmulatedRig) -> None:
    """Armed and commanded with Motive streaming, but the platform not tracked since before
    the backend opened: nothing starts and nothing stops (no heading, no direction); once it
    is tracked, they start."""
    emulated.hide(emulated.platform_id)
    async with RospoRig(emulated.config, AGENTS, arm=True) as rig:
        ticker = Ticker(rig)
        command = tangential(emulated, 0.3)
        await ticker.run(command, lambda tick: ticker.k > 400)  # ~1 s of commands
        assert commands_received(emulated, "g") == 0 and rig.esc is not None
        assert rig.esc.phase is ep.Phase.IDLE and rig.stop_reasons == []
        assert not ticker.ticks[-1].status["tracked"]
        emulated.hide(emulated.platform_id, hidden=False)
        await ticker.run(command, running(rig))
        assert rig.stop_reasons == []


async def test_a_silent_servo_board_is_named_and_the_rig_loop_found_on_time(
        emulated: EmulatedRig) -> None:
    """The board stops answering while the motors run: the stop says the servo board did not
    answer — here the emulated one, a thread of this process, which the backend was given —
    and that our loop, ticking every few ms, did look."""
    async with RospoRig(emulated.config, AGENTS, arm=True, emulated=emulated) as rig:
        ticker = await start_motors(rig, emulated)
        with emulated.servo_server.lock:
            emulated.servo_board.poll = lambda now: b""  # type: ignore[method-assign]
        await ticker.run(tangential(emulated, 0.3), lambda tick: bool(rig.stop_reasons))
        (_, reason), = rig.stop_reasons
        limit = rig.config.safety.servo_timeout_s
        assert reason.startswith("servo link silent (no feedback) for ")
        assert f"(> {limit:g} s): the servo board did not answer" in reason
        assert "a thread of the hardware process" in reason
        # a loop that ticked every few ms looked in time (a stalled one would be named)
        assert "rig loop was on time" in reason or "our own loop" in reason
        await ticker.run(tangential(emulated, 0.3), lambda tick: rotors_stopped(emulated))


async def test_a_stalled_rig_loop_is_named_not_the_devices(emulated: EmulatedRig,
                                                          armed: RospoRig) -> None:
    """Our own event loop blocked for longer than the command timeout (the devices, threads
    that keep running, answered all along): the motors stop, and the reason says that our loop
    did not look in time."""
    rig = armed
    ticker = await start_motors(rig, emulated)
    stall = rig.config.safety.command_timeout_s + 0.3
    time.sleep(stall)  # blocks the loop: no tick, no read, no ESC command
    await ticker.run(tangential(emulated, 0.3), lambda tick: bool(rig.stop_reasons))
    _, reason = rig.stop_reasons[0]
    assert "our own loop did not look in time: the rig loop was " in reason
    gap = float(reason.split("the rig loop was ")[1].split(" s")[0])
    assert gap >= stall - 0.01  # at least the stall (more on a busy machine)
    await ticker.run(tangential(emulated, 0.3), lambda tick: rotors_stopped(emulated))


async def test_ticks_caught_up_back_to_back_still_read_the_devices(emulated: EmulatedRig,
                                                                   armed: RospoRig) -> None:
    """The hardware process, behind its schedule, runs late ticks back to back without
    returning to the event loop; the backend then lets the loop read what the devices sent
    before each tick, so that a loop busy catching up is not taken for silent devices: for
    longer than every safety timeout, no stop, frames and feedback keep coming in."""
    rig = armed
    ticker = await start_motors(rig, emulated)
    loop = asyncio.get_running_loop()
    assert ticker.t0 is not None
    behind = 0.5  # the ticks' rig time trails the loop by this much from here on
    command = tangential(emulated, 0.3)
    safety = rig.config.safety
    end = loop.time() + 1.5 * max(safety.mocap_timeout_s, safety.servo_timeout_s,
                                  safety.command_timeout_s + safety.ramp_down_s)
    frames_before = rig.mocap.stats.frames if rig.mocap is not None else 0
    while loop.time() < end:
        tick = await rig.tick(ticker.k, loop.time() - ticker.t0 - behind, command())
        ticker.k += 1  # no sleep between ticks: back to back, as when catching up
    assert rig.stop_reasons == [] and tick.status["fault"] is None
    assert rig.esc is not None and rig.esc.phase is ep.Phase.RUNNING
    assert rig.mocap is not None and rig.mocap.stats.frames > frames_before + 10
    assert rig.servo is not None and rig.servo.link_ok


async def test_learning_agents_leave_their_turrets_to_the_excitation(emulated: EmulatedRig,
                                                                    armed: RospoRig) -> None:
    """Closed loop with every agent still learning (weight 0): the rig's excitation drives the
    turrets as in open loop — the platform turns — and the agents' forces are ignored."""
    rig = armed
    ticker = Ticker(rig)
    def learning() -> Commands:  # fresh objects every tick: new commands (as each message is)
        return {a: ForceCommand((0.0, 0.0), 0.0) for a in AGENTS}

    await ticker.run(learning, running(rig))
    tick = await ticker.run(learning, lambda tick: emulated.truth().omega > 0.5)
    assert tick.truth is not None and tick.truth["omega"] > 0.3
    assert rig.stop_reasons == [] and rig.rejected_commands == {}


# ------------------------------------------------------------------ building and opening


def test_agents_must_match_the_motors() -> None:
    cfg = load_rig_config(EMULATED_TOML)
    with pytest.raises(RigConfigError, match=r"\[esc\] motors: 4 motors for 3 agents"):
        RospoRig(cfg, (1, 2, 3))
    rig = RospoRig.from_config(EMULATED_TOML, SimpleNamespace(arm=False, agents=(5, 6, 7, 8)))
    assert rig.agents == (5, 6, 7, 8) and not rig.arm_requested


async def test_a_missing_device_is_one_start_error(tmp_path: Path) -> None:
    cfg = load_rig_config(EMULATED_TOML).with_endpoints(
        str(tmp_path / "no-esc"), str(tmp_path / "no-servo"), "127.0.0.1", 9)
    rig = RospoRig(cfg, AGENTS, arm=True)
    with pytest.raises(RigStartError, match=r"^ESC link: cannot open .*no-esc"):
        await rig.__aenter__()
    assert rig.stop_reasons == []


async def test_the_backend_starts_and_stops_its_own_emulated_rig() -> None:
    rig = RospoRig(fast_config(), AGENTS, arm=False)
    async with rig:
        assert rig.config.esc.port.startswith("/dev/")
        assert not rig.config.needs_emulated_devices()
        tick = await Ticker(rig).run(lambda: None, lambda tick: tick.status["tracked"])
        assert tick.truth is not None
        emulated = rig.emulated
        assert emulated is not None and not emulated.closed
    assert emulated.closed  # the backend closed what it started
