"""The hardware process (hardware/process.py) as a real child process on a real Zenoh router.

The test plays the agents (liveliness tokens, commands) and the supervisor (ctl/stop) and
listens to everything the process publishes.
"""

from __future__ import annotations

import asyncio
import importlib.util
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator
from itertools import accumulate
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hardware.process import EXIT_BAD_OPTIONS, TRUTH_FLUSH_S, HardwareOptions, main, run_hardware
from transport import codec, keys
from transport.bridge import Publisher, Received, declare_alive, subscribe_to_queue, watch_alive
from transport.session import (
    open_session,
    peer_config,
    wait_for_router,
)

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 20.0  # only reached when something is broken
RATE_HZ = 200.0
STATUS_EVERY = 20  # ticks between status messages at 200 Hz (10 Hz)


@pytest.fixture
def peer(router_endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(peer_config([router_endpoint])) as session:
        assert wait_for_router(session, TIMEOUT_S)
        yield session


@pytest.fixture
def ns() -> str:
    return f"test-hw-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def children() -> Iterator[list[subprocess.Popen]]:
    started: list[subprocess.Popen] = []
    yield started
    for child in started:
        if child.poll() is None:
            child.kill()
            child.wait()


class Collector:
    """Everything published under the namespace, decoded, by (kind, agent id); and the ticks of
    each sample (several in a batch)."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.ns = ns
        self.msgs: dict[tuple[str, int | None], list[dict[str, Any]]] = defaultdict(list)
        self.samples: dict[tuple[str, int | None], list[list[int]]] = defaultdict(list)  # ticks
        self.rejects = codec.RejectCounter("test input")  # e.g. the garbage the test sends
        self.sub = subscribe_to_queue(session, keys.all_keys_wildcard(ns), asyncio.get_running_loop(),
                                      self._on)

    def _on(self, item: Received) -> None:
        kind, agent = keys.parse_key(self.ns, item.key)
        msgs = codec.decode_batch_or_count(kind, item.payload, self.rejects)
        self.msgs[(kind, agent)].extend(msgs)
        if msgs:
            self.samples[(kind, agent)].append([m.get("k") for m in msgs])

    def __getitem__(self, key: tuple[str, int | None]) -> list[dict[str, Any]]:
        return self.msgs[key]


def start(children: list[subprocess.Popen], router_endpoint: str, ns: str,
          **options: Any) -> subprocess.Popen:
    opts = {"namespace": ns, "connect": (router_endpoint,), "rate_hz": RATE_HZ,
            "agents": (1, 2, 3), "wait_timeout_s": TIMEOUT_S, **options}
    code = ("import sys\nfrom hardware.process import HardwareOptions, main\n"
            f"sys.exit(main(HardwareOptions(**{opts!r})))\n")
    child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    children.append(child)
    return child


async def wait_until(predicate: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def wait_exit(child: subprocess.Popen) -> tuple[int, str]:
    await wait_until(lambda: child.poll() is not None, "the hardware process to exit")
    await asyncio.sleep(0.1)  # the last samples are on their way through the router
    return child.returncode, child.stderr.read()


def assert_every_tick(seen: Collector, agents: tuple[int, ...]) -> int:
    """Every agent's meas and the truth carry k = 0, 1, 2, ... without gaps; the tick count."""
    ks = [m["k"] for m in seen["meas", agents[0]]]
    assert ks == list(range(len(ks))) and ks
    for a in agents:
        meas = seen["meas", a]
        assert [m["k"] for m in meas] == ks
        assert all(m["t"] == pytest.approx(m["k"] / RATE_HZ) for m in meas)
        assert all(abs(m["wall"] - time.time()) < 600 for m in meas)
    assert [m["k"] for m in seen["truth", None]] == ks
    return len(ks)


def assert_status_rate(seen: Collector, ticks: int) -> dict[str, Any]:
    """Running statuses every STATUS_EVERY ticks; the final one says stopped and is returned."""
    statuses = seen["status", None]
    running = [s for s in statuses if s["state"] == "running"]
    assert [s["k"] for s in running] == list(range(0, ticks, STATUS_EVERY))
    assert all(s["rig"] == "sim" and s["armed"] is True and len(s["rotor_hz"]) == 3 for s in running)
    final = statuses[-1]
    assert final["state"] == "stopped"
    assert final["ticks"] == ticks
    assert 0 <= final["late_ticks"] <= ticks
    return final


# --- live runs --------------------------------------------------------------------------------


@pytest.mark.slow
async def test_waits_for_agents_then_ticks_until_a_stop_message(router_endpoint, peer, ns, children):
    seen = Collector(peer, ns)
    loop = asyncio.get_running_loop()
    alive: set[str] = set()
    watcher = watch_alive(peer, keys.alive_wildcard(ns), loop,
                          lambda key, up: alive.add(key) if up else alive.discard(key))
    child = start(children, router_endpoint, ns, wait_for_agents=True)
    await wait_until(lambda: keys.alive_rig_key(ns) in alive, "the rig's liveliness token")
    await asyncio.sleep(0.3)
    assert not seen["meas", 1], "ticking before the agents are alive"
    tokens = [declare_alive(peer, keys.alive_agent_key(ns, a)) for a in (1, 2)]
    await asyncio.sleep(0.3)
    assert not seen["meas", 1], "ticking before every agent is alive"
    tokens.append(declare_alive(peer, keys.alive_agent_key(ns, 3)))
    await wait_until(lambda: len(seen["meas", 3]) >= 60, "measurements")
    with Publisher(peer, keys.stop_key(ns), "stop") as stop:
        stop.put({"reason": "test says stop"})
        code, stderr = await wait_exit(child)
    assert code == 0, stderr
    ticks = assert_every_tick(seen, (1, 2, 3))
    final = assert_status_rate(seen, ticks)
    assert final["reason"] == "test says stop"
    assert len(seen["stop", None]) == 1  # ours only: no duration stop
    truth = seen["truth", None][-1]
    assert len(truth["contacts"]) == 3 and truth["m"] == pytest.approx(5.35)
    await wait_until(lambda: keys.alive_rig_key(ns) not in alive, "the rig's token to go")
    watcher.close()
    del tokens


@pytest.mark.slow
async def test_sigterm_stops_with_a_final_status(router_endpoint, peer, ns, children):
    seen = Collector(peer, ns)
    child = start(children, router_endpoint, ns, wait_for_agents=False, sim_profile="rospo")
    await wait_until(lambda: len(seen["meas", 1]) >= 40, "measurements")
    child.send_signal(signal.SIGTERM)
    code, stderr = await wait_exit(child)
    assert code == 0, stderr
    assert "Traceback" not in stderr
    ticks = assert_every_tick(seen, (1, 2, 3))
    final = assert_status_rate(seen, ticks)
    assert final["reason"] == "SIGTERM"
    assert final["profile"] == "rospo"
    assert not seen["stop", None]


@pytest.mark.slow
async def test_duration_reached_stops_the_agents_too(router_endpoint, peer, ns, children):
    seen = Collector(peer, ns)
    child = start(children, router_endpoint, ns, wait_for_agents=False, duration_s=0.5)
    code, stderr = await wait_exit(child)
    assert code == 0, stderr
    ticks = assert_every_tick(seen, (1, 2, 3))
    assert ticks == 100
    final = assert_status_rate(seen, ticks)
    assert final["reason"] == "duration reached"
    (stop,) = seen["stop", None]
    assert stop["reason"] == "duration reached"
    assert stop["t"] == pytest.approx(0.5)


@pytest.mark.slow
async def test_closed_loop_commands_set_the_forces(router_endpoint, peer, ns, children):
    seen = Collector(peer, ns)
    child = start(children, router_endpoint, ns, wait_for_agents=False, control=True)
    await wait_until(lambda: len(seen["meas", 1]) >= 10, "measurements")
    command = Publisher(peer, keys.command_key(ns, 1), "command")
    learning = Publisher(peer, keys.command_key(ns, 3), "command")
    garbage = peer.declare_publisher(keys.command_key(ns, 2))
    garbage.put(b"\xc1 not msgpack")

    def commanded() -> bool:
        k = seen["meas", 1][-1]["k"]
        # Agent 3's first: a tick can fall between the two, and the checks below start at the
        # first tick with agent 1's command, where agent 3's must be applied already.
        learning.put({"k": k, "t": 0.0, "f": [9.0, 9.0], "w": 0.0})  # the rig's excitation
        command.put({"k": k, "t": 0.0, "f": [1.5, -0.5]})
        return any(m["f"] == [1.5, -0.5] for m in seen["meas", 1])

    await wait_until(commanded, "the commanded force in agent 1's measurements")
    last_k = seen["meas", 1][-1]["k"]
    # No newer command: 0.1 s of rig time later the rig pushes 0 N, not the last command.
    await wait_until(lambda: seen["meas", 1][-1]["k"] > last_k + 100, "ticks after the command")
    await wait_until(lambda: len(seen["status", None]) >= 2, "a status after the command")
    with Publisher(peer, keys.stop_key(ns), "stop") as stop:
        stop.put({"reason": "done"})
        code, stderr = await wait_exit(child)
    assert code == 0, stderr
    ticks = assert_every_tick(seen, (1, 2, 3))
    final = assert_status_rate(seen, ticks)
    ones = seen["meas", 1]
    first = next(i for i, m in enumerate(ones) if m["f"] == [1.5, -0.5])
    assert all(m["f"] == [0.0, 0.0] for m in ones[:first])
    stale = next(i for i, m in enumerate(ones) if i > first and m["f"] == [0.0, 0.0])
    assert all(m["f"] == [1.5, -0.5] for m in ones[first:stale])
    assert all(m["f"] == [0.0, 0.0] for m in ones[stale:])
    # Closed loop: the truth with every batch (an oracle agent steers on it).
    assert seen.samples["truth", None] == seen.samples["meas", 1]
    assert ones[stale]["k"] <= last_k + 0.1 * 500 + 60  # the timeout, and the last batch
    # Agent 3 asked for its turret to be left to the excitation (weight 0): neither 0 N nor
    # its (ignored) force while its command was fresh.
    threes = [m["f"] for m in seen["meas", 3][first:stale]]
    assert threes and all(f != [0.0, 0.0] and f != [9.0, 9.0] for f in threes)
    # Agent 2 sent nothing usable: no force. The garbage was counted, not fatal.
    assert all(m["f"] == [0.0, 0.0] for m in seen["meas", 2])
    assert final["rejected"] == {"command: bad msgpack": 1}
    assert final["stale_commands"] == 2
    command.close()
    learning.close()
    garbage.undeclare()


async def test_missing_agents_end_with_one_error_line_and_status_3(router_endpoint, ns, children):
    child = start(children, router_endpoint, ns, wait_for_agents=True, wait_timeout_s=0.5)
    code, stderr = await wait_exit(child)
    assert code == 3
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "agents 1, 2, 3 not alive" in lines[0]


# --- user errors, in-process ------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("batch, thread", [(1, True), (4, False)])
async def test_batches_wake_on_the_loop_without_a_ticker_thread(router_endpoint, peer, ns, batch,
                                                                thread):
    """At --batch 1 a thread wakes the simulated rig's loop for every tick (µs resolution); with
    batches the loop's own timer does, once per batch (a thread handing every wake-up over was a
    tenth of the process's CPU at --batch 8). Every tick still goes out; the truth of whole
    batches in one sample, as late as the next batch would take it past TRUTH_FLUSH_S."""
    seen = Collector(peer, ns)
    await asyncio.sleep(0.2)
    opts = HardwareOptions(namespace=ns, connect=(router_endpoint,), rate_hz=RATE_HZ,
                           agents=(1, 2, 3), wait_for_agents=False, batch_ticks=batch,
                           duration_s=100 / RATE_HZ)
    run = asyncio.create_task(run_hardware(opts))
    tickers = 0
    while not run.done():
        tickers = max(tickers, sum(t.name == "hardware-ticker" for t in threading.enumerate()))
        await asyncio.sleep(0.005)
    assert await run == 0
    await asyncio.sleep(0.3)
    assert tickers == (1 if thread else 0)
    assert assert_every_tick(seen, (1, 2, 3)) == 100
    meas, truth = seen.samples["meas", 1], seen.samples["truth", None]
    assert all(len(ks) == batch for ks in meas)
    assert [k for ks in truth for k in ks] == [k for ks in meas for k in ks]
    assert set(accumulate(map(len, truth))) <= set(accumulate(map(len, meas)))  # whole batches
    flush = round(TRUTH_FLUSH_S * RATE_HZ)
    assert len(truth) < len(meas)
    assert all(len(ks) <= flush and len(ks) + batch > flush for ks in truth[:-1])
    assert seen["status", None][-1]["ticks"] == 100


@pytest.mark.slow
async def test_a_stop_message_ends_a_batched_run_with_its_last_ticks_sent(router_endpoint, peer,
                                                                           ns, children):
    seen = Collector(peer, ns)
    child = start(children, router_endpoint, ns, batch_ticks=8, wait_for_agents=False)
    await wait_until(lambda: len(seen.samples["meas", 1]) >= 10, "measurements")
    with Publisher(peer, keys.stop_key(ns), "stop") as stop:
        stop.put({"reason": "test says stop"})
        code, err = await wait_exit(child)
    assert code == 0, err
    final = seen["status", None][-1]
    assert final["state"] == "stopped" and final["reason"] == "test says stop"
    assert assert_every_tick(seen, (1, 2, 3)) == final["ticks"]  # the cut-short batch went too


@pytest.mark.parametrize("options, words", [
    ({"rate_hz": -5.0}, "--rate"),
    ({"rig": "lego"}, "--rig"),
    ({"agents": ()}, "no agents"),
    ({"agents": (1, 1)}, "distinct"),
    ({"duration_s": 0.0}, "--duration"),
    ({"namespace": "a/*"}, "--namespace"),
    ({"sim_profile": "perfect"}, "unknown simulation profile"),
    ({"rig": "rospo"}, "--rig-config"),
    ({"connect": ("nonsense",)}, "endpoint"),
    ({"zenoh_config": Path("/nonexistent/zenoh.json5")}, "does not exist"),
])
def test_bad_options_give_one_line_and_status_2(options, words, capsys):
    assert main(HardwareOptions(**options)) == EXIT_BAD_OPTIONS
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_real_rig_configuration_errors_are_one_line(tmp_path, capsys):
    config = tmp_path / "rig.toml"
    config.write_text("[esc\nport = \n")
    assert main(HardwareOptions(rig="rospo", rig_config=config)) == EXIT_BAD_OPTIONS
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    if importlib.util.find_spec("hardware.rospo.rig") is None:
        assert "hardware.rospo.rig" in err[0]
    else:
        assert str(config) in err[0]


@pytest.mark.slow
async def test_an_agent_that_falls_behind_gets_larger_batches(router_endpoint, peer, ns,
                                                               children):
    """An agent's load report (a fifth of a second of its ticks late) makes the rig double its batch
    at the next tick aligned on it, once the start's settling is over; every measurement names
    its batch, so the agents follow. Bad reports are counted and change nothing."""
    seen = Collector(peer, ns)
    child = start(children, router_endpoint, ns, batch_ticks=4, wait_for_agents=False)
    settled = 2.2 * RATE_HZ  # hardware.batch_growth: nothing judged for 2 s after the start
    await wait_until(lambda: seen["meas", 1] and seen["meas", 1][-1]["k"] > settled,
                     "the start's settling")
    with Publisher(peer, keys.load_key(ns, 2), "load") as load, \
            Publisher(peer, keys.load_key(ns, 9), "load") as stranger:
        peer.put(keys.load_key(ns, 2), b"\xc1 not msgpack")
        stranger.put({"v": 1, "k": 0, "t": 0.0, "late": 0.9, "n": 1, "b": 4})
        # About ticks of the start's settling: asks nothing
        upto = seen["meas", 1][-1]["k"]
        load.put({"v": 1, "k": upto, "t": upto / RATE_HZ, "late": 0.9, "n": upto, "b": 4})
        await asyncio.sleep(0.3)
        assert {m.get("b") for m in seen["meas", 1]} == {4}
        upto = seen["meas", 1][-1]["k"]
        load.put({"v": 1, "k": upto, "t": upto / RATE_HZ, "late": 0.9,
                  "n": upto - int(2 * RATE_HZ), "b": 4})
        await wait_until(lambda: seen["meas", 1][-1].get("b") == 8, "batches of 8")
    await wait_until(lambda: len(seen.samples["meas", 1]) > 2 + next(
        i for i, s in enumerate(seen.msgs["meas", 1]) if s["b"] == 8) // 8, "a few of them")
    with Publisher(peer, keys.stop_key(ns), "stop") as stop:
        stop.put({"reason": "test says stop"})
        code, err = await wait_exit(child)
    assert code == 0, err
    ticks = assert_every_tick(seen, (1, 2, 3))
    by_k = {m["k"]: m["b"] for m in seen["meas", 1]}
    switch = min(k for k, b in by_k.items() if b == 8)
    assert switch % 8 == 0 and switch > settled
    assert all(b == (4 if k < switch else 8) for k, b in by_k.items())
    for sample in seen.samples["meas", 1][:-1]:  # the last one may be cut short by the stop
        assert len(sample) == by_k[sample[0]] and sample[0] % by_k[sample[0]] == 0
    final = seen["status", None][-1]
    assert final["ticks"] == ticks and final["batch"] == 8
    assert [(c["k"], c["batch"]) for c in final["batch_changes"]] == [(switch, 8)]
    assert "agent 2: 90 %" in final["batch_changes"][0]["why"]
    assert sum(final["rejected"].values()) >= 2  # the garbage and the stranger
