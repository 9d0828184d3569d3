"""Zenoh sessions, the callback -> asyncio bridge and liveliness, on a real router on loopback."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from transport import codec, keys
from transport.bridge import (
    Publisher,
    Received,
    declare_alive,
    subscribe_to_queue,
    watch_alive,
)
from transport.session import (
    TransportError,
    client_config,
    free_tcp_port,
    open_session,
    peer_config,
    router_config,
    tcp_endpoint,
    wait_for_router,
)

NS = "test-transport"
TIMEOUT_S = 15.0  # generous: only reached when something is broken


async def wait_until(predicate: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


def meas(k: int) -> dict:
    msg = codec.example("meas")
    msg["k"] = k
    msg["t"] = k * 0.002
    return msg


# --- sessions ------------------------------------------------------------------------------------


def test_peer_config_defaults_scouting_off_and_local_listen():
    config = peer_config()
    assert config.get_json("mode") == '"peer"'
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert config.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    remote = peer_config(["tcp/192.168.1.2:7447"])
    assert "127.0.0.1:0" not in remote.get_json("listen/endpoints")


def test_router_config_defaults():
    config = router_config()
    assert config.get_json("mode") == '"router"'
    assert config.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert config.get_json("scouting/multicast/enabled") == "false"


def test_shared_memory_is_off_unless_a_config_file_names_it(tmp_path):
    assert zenoh.Config().get_json("transport/shared_memory/enabled") == "true"  # Zenoh's own
    for config in (peer_config(), router_config(), client_config(["tcp/127.0.0.1:7447"])):
        assert config.get_json("transport/shared_memory/enabled") == "false"
    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "peer" }')
    assert peer_config(config_file=silent).get_json("transport/shared_memory/enabled") == "false"
    on = tmp_path / "shm.json5"
    on.write_text('{ mode: "peer", transport: { shared_memory: { enabled: true } } }')
    assert peer_config(config_file=on).get_json("transport/shared_memory/enabled") == "true"


async def test_config_file_session_talks_to_a_default_peer(tmp_path, router_endpoint, open_peer):
    path = tmp_path / "lab.json5"
    path.write_text(
        textwrap.dedent(
            f"""\
            // a lab machine's config, JSON5: comments and trailing commas allowed
            {{
              mode: "peer",
              connect: {{ endpoints: ["{router_endpoint}"], }},
              listen: {{ endpoints: ["tcp/127.0.0.1:0"] }},
            }}
            """
        )
    )
    config = peer_config(config_file=path)
    # The file does not mention multicast: it stays off.
    assert config.get_json("scouting/multicast/enabled") == "false"
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[Received] = asyncio.Queue()
    with open_session(config) as from_file:
        assert wait_for_router(from_file, TIMEOUT_S)
        listener = open_peer()
        with subscribe_to_queue(listener, keys.command_key(NS, 3), loop, queue) as sub:
            pub = Publisher(from_file, keys.command_key(NS, 3), "command")
            await wait_until(lambda: pub.matched, "the subscriber to match")
            pub.put(codec.example("command"))
            item = await asyncio.wait_for(queue.get(), TIMEOUT_S)
            assert codec.decode("command", item.payload) == codec.example("command")
            assert sub.received == 1
            pub.close()


def test_config_file_can_turn_multicast_on(tmp_path):
    path = tmp_path / "scout.json5"
    path.write_text('{ mode: "client", scouting: { multicast: { enabled: true } } }')
    config = peer_config(config_file=path)
    assert config.get_json("scouting/multicast/enabled") == "true"
    assert config.get_json("mode") == '"client"'
    with_connect = peer_config(["tcp/10.0.0.1:7447"], config_file=path)
    assert with_connect.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447"]'


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("{ mode: 'peer', connect: { endpoints: [ }", "invalid Zenoh config file"),
        ("{ mode: 'banana' }", "banana"),
        ("{ nonsense_key: 3 }", "nonsense_key"),
        ("{ connect: { endpoints: ['bogus'] } }", "invalid Zenoh config file"),
    ],
)
def test_bad_config_file_gives_one_line_error(tmp_path, content, needle):
    path = tmp_path / "bad.json5"
    path.write_text(content)
    with pytest.raises(TransportError) as info:
        peer_config(config_file=path)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message and len(message) < 500
    assert "cargo" not in message  # no Rust source locations for the user


def test_unreadable_config_file_gives_one_line_error(tmp_path):
    with pytest.raises(TransportError, match="does not exist"):
        router_config(config_file=tmp_path / "missing.json5")
    with pytest.raises(TransportError, match="does not exist or is not a file"):
        peer_config(config_file=tmp_path)
    if os.geteuid() != 0:  # root reads anything
        locked = tmp_path / "locked.json5"
        locked.write_text("{}")
        locked.chmod(0)
        with pytest.raises(TransportError, match="cannot read"):
            peer_config(config_file=locked)


@pytest.mark.parametrize("endpoint", ["bogus", "", "127.0.0.1:7447"])
def test_bad_endpoints_are_refused(endpoint):
    with pytest.raises(TransportError, match="endpoint"):
        peer_config([endpoint])
    with pytest.raises(TransportError, match="endpoint"):
        router_config([endpoint])


def test_port_already_in_use_gives_one_line_error(router_endpoint):
    with pytest.raises(TransportError) as info:
        open_session(router_config([router_endpoint]))
    message = str(info.value)
    assert message == f"cannot open Zenoh session: {router_endpoint} is already in use"


def test_wait_for_router_gives_up_without_a_router():
    with open_session(peer_config([tcp_endpoint(free_tcp_port())])) as lonely:
        assert wait_for_router(lonely, timeout_s=0.2) is False


# --- bridge --------------------------------------------------------------------------------------


async def test_pub_sub_through_the_bridge_into_asyncio(open_peer):
    publisher_session, subscriber_session = open_peer(), open_peer()
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[Received] = asyncio.Queue()
    seen_in_callback: list[tuple[str, int]] = []

    def on_estimate(item: Received) -> None:
        # Runs in the loop's thread, not in Zenoh's.
        assert threading.current_thread() is threading.main_thread()
        seen_in_callback.append((item.key, codec.decode("estimate", item.payload)["k"]))

    with (
        subscribe_to_queue(subscriber_session, keys.meas_wildcard(NS), loop, queue) as sub,
        subscribe_to_queue(subscriber_session, keys.estimate_wildcard(NS), loop, on_estimate),
        Publisher(publisher_session, keys.meas_key(NS, 2), "meas") as pub,
        Publisher(publisher_session, keys.estimate_key(NS, 4), "estimate") as est,
    ):
        await wait_until(lambda: pub.matched and est.matched, "subscribers to match")
        before = time.time_ns()
        for k in range(50):
            pub.put(meas(k))
            msg = codec.example("estimate")
            msg["k"] = k
            est.put(msg)
        received = [await asyncio.wait_for(queue.get(), TIMEOUT_S) for _ in range(50)]
        after = time.time_ns()
        await wait_until(lambda: len(seen_in_callback) == 50, "estimates")

        assert [codec.decode("meas", r.payload) for r in received] == [meas(k) for k in range(50)]
        assert {r.key for r in received} == {keys.meas_key(NS, 2)}
        assert all(before <= r.rx_ns <= after for r in received)
        assert seen_in_callback == [(keys.estimate_key(NS, 4), k) for k in range(50)]
        assert sub.received == 50 and sub.dropped == {}
        assert pub.sent == 50
        with pytest.raises(codec.MessageError):
            pub.put({"k": 1})  # invalid messages never reach the network


async def test_a_blocked_consumer_stalls_neither_zenoh_nor_other_subscriptions(open_peer):
    publisher_session, subscriber_session = open_peer(), open_peer()
    main_loop = asyncio.get_running_loop()

    # A second loop whose thread we block, as a consumer stuck in a slow callback would be.
    stuck_loop = asyncio.new_event_loop()
    gate = threading.Event()
    thread = threading.Thread(target=stuck_loop.run_forever, daemon=True)
    thread.start()
    stuck_loop.call_soon_threadsafe(gate.wait, TIMEOUT_S)
    slow_items: list[Received] = []
    tiny_items: list[Received] = []
    fast_queue: asyncio.Queue[Received] = asyncio.Queue()
    try:
        slow = subscribe_to_queue(
            subscriber_session, keys.share_key(NS, 1), stuck_loop, slow_items.append
        )
        tiny = subscribe_to_queue(
            subscriber_session, keys.share_key(NS, 1), stuck_loop, tiny_items.append,
            max_pending=5,
        )
        fast = subscribe_to_queue(subscriber_session, keys.share_key(NS, 2), main_loop, fast_queue)
        pub_slow = Publisher(publisher_session, keys.share_key(NS, 1), "share")
        pub_fast = Publisher(publisher_session, keys.share_key(NS, 2), "share")
        await wait_until(lambda: pub_slow.matched and pub_fast.matched, "subscribers to match")
        for k in range(20):
            msg = codec.example("share")
            msg["k"] = k
            pub_slow.put(msg)
            pub_fast.put(msg)

        got = [await asyncio.wait_for(fast_queue.get(), TIMEOUT_S) for _ in range(20)]
        assert [codec.decode("share", g.payload)["k"] for g in got] == list(range(20))
        # Zenoh's callbacks for the stuck loop all returned: the samples wait in the hand-off.
        await wait_until(lambda: slow.received == 20, "the hand-off to the stuck loop")
        await wait_until(lambda: tiny.dropped.get("backlog full") == 15, "backlog drops")
        assert slow_items == [] and tiny_items == []
        assert tiny.received == 5
    finally:
        gate.set()
    await wait_until(lambda: len(slow_items) == 20 and len(tiny_items) == 5, "the catch-up")
    # Nothing lost or reordered while waiting; the bounded one kept the oldest five.
    assert [codec.decode("share", s.payload)["k"] for s in slow_items] == list(range(20))
    assert [codec.decode("share", s.payload)["k"] for s in tiny_items] == list(range(5))
    stuck_loop.call_soon_threadsafe(stuck_loop.stop)
    thread.join(TIMEOUT_S)
    stuck_loop.close()
    for thing in (slow, tiny, fast, pub_slow, pub_fast):
        thing.close()


async def test_full_queues_and_failing_callbacks_are_counted_and_the_rest_delivered(open_peer):
    publisher_session, subscriber_session = open_peer(), open_peer()
    loop = asyncio.get_running_loop()
    small: asyncio.Queue[Received] = asyncio.Queue(maxsize=3)
    delivered: list[int] = []

    def picky(item: Received) -> None:
        k = codec.decode("command", item.payload)["k"]
        if k % 2:
            raise ValueError("odd ticks upset this consumer")
        delivered.append(k)

    key = keys.command_key(NS, 5)
    with (
        subscribe_to_queue(subscriber_session, key, loop, small) as queued,
        subscribe_to_queue(subscriber_session, key, loop, picky) as failing,
        Publisher(publisher_session, key, "command") as pub,
    ):
        await wait_until(lambda: pub.matched, "the subscribers to match")
        for k in range(10):
            msg = codec.example("command")
            msg["k"] = k
            pub.put(msg)
        await wait_until(lambda: len(delivered) == 5 and queued.received == 10, "deliveries")
        await wait_until(lambda: failing.dropped == {"callback error": 5}, "counted errors")
        assert delivered == [0, 2, 4, 6, 8]
        assert queued.dropped == {"queue full": 7}
        assert [codec.decode("command", small.get_nowait().payload)["k"] for _ in range(3)] == [
            0, 1, 2
        ]


async def test_samples_for_a_closed_loop_are_counted_not_raised(open_peer, capfd):
    publisher_session, subscriber_session = open_peer(), open_peer()
    dead_loop = asyncio.new_event_loop()
    dead_loop.close()
    sub = subscribe_to_queue(subscriber_session, keys.truth_key(NS), dead_loop, lambda _: None)
    pub = Publisher(publisher_session, keys.truth_key(NS), "truth")
    await wait_until(lambda: pub.matched, "the subscriber to match")
    for _ in range(10):
        pub.put(codec.example("truth"))
    await wait_until(lambda: sub.dropped.get("loop closed") == 10, "drops to be counted")
    assert sub.received == 0
    sub.close()
    pub.close()
    assert "Traceback" not in capfd.readouterr().err


# --- liveliness ----------------------------------------------------------------------------------


async def test_liveliness_appear_disappear_and_history(open_peer):
    owner, watcher = open_peer(), open_peer()
    loop = asyncio.get_running_loop()
    early = declare_alive(owner, keys.alive_rig_key(NS))
    changes: list[tuple[str, bool]] = []

    def on_change(key: str, alive: bool) -> None:
        changes.append((key, alive))

    with watch_alive(watcher, keys.alive_wildcard(NS), loop, on_change):
        # history=True: the token that was there before the watch is reported.
        await wait_until(lambda: (keys.alive_rig_key(NS), True) in changes, "history")
        token = declare_alive(owner, keys.alive_agent_key(NS, 3))
        await wait_until(lambda: (keys.alive_agent_key(NS, 3), True) in changes, "appear")
        token.undeclare()
        await wait_until(lambda: (keys.alive_agent_key(NS, 3), False) in changes, "disappear")
        early.undeclare()
        await wait_until(lambda: (keys.alive_rig_key(NS), False) in changes, "rig gone")
    assert changes == [
        (keys.alive_rig_key(NS), True),
        (keys.alive_agent_key(NS, 3), True),
        (keys.alive_agent_key(NS, 3), False),
        (keys.alive_rig_key(NS), False),
    ]


CHILD_WITH_TOKEN = """
import sys, time
from transport.bridge import declare_alive
from transport.session import open_session, peer_config, wait_for_router
session = open_session(peer_config([sys.argv[1]]))
assert wait_for_router(session, 15)
token = declare_alive(session, sys.argv[2])
print("ready", flush=True)
time.sleep(60)
"""


async def test_token_of_a_killed_process_disappears(open_peer, router_endpoint):
    watcher = open_peer()
    loop = asyncio.get_running_loop()
    key = keys.alive_agent_key(NS, 7)
    changes: list[tuple[str, bool]] = []
    with watch_alive(watcher, key, loop, lambda k, alive: changes.append((k, alive))):
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD_WITH_TOKEN, router_endpoint, key],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            line = await asyncio.wait_for(loop.run_in_executor(None, child.stdout.readline),
                                          TIMEOUT_S)
            assert line.strip() == "ready"
            await wait_until(lambda: (key, True) in changes, "the child's token")
            child.send_signal(signal.SIGKILL)
            child.wait(TIMEOUT_S)
            await wait_until(lambda: (key, False) in changes, "the killed child's token to go")
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            child.stdout.close()
    assert changes == [(key, True), (key, False)]
    assert child.returncode == -signal.SIGKILL
