"""Polled subscriptions (`transport.polled`): every sample, in order, when looked for; a reader
that fell behind is told so; a stop's budget is kept. On a real router on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from transport import codec
from transport.bridge import Publisher, Received
from transport.polled import PolledSubscription

TIMEOUT_S = 15.0  # generous: only reached when something is broken
NS = "test-polled"


def wired(open_peer: Callable[[], zenoh.Session], key: str,
          capacity: int) -> tuple[PolledSubscription, Publisher]:
    sub = PolledSubscription(open_peer(), key, capacity)
    pub = Publisher(open_peer(), key.replace("*", "x"), "stop")
    deadline = time.monotonic() + TIMEOUT_S
    while not pub.matched:
        assert time.monotonic() < deadline, "subscriber never matched"
        time.sleep(0.01)
    return sub, pub


def poll_until(sub: PolledSubscription, n: int) -> list[Received]:
    got: list[Received] = []
    deadline = time.monotonic() + TIMEOUT_S
    while len(got) < n:
        assert time.monotonic() < deadline, f"got {len(got)} of {n}"
        sub.poll(got.append)
        time.sleep(0.01)
    return got


def test_every_sample_in_order_with_its_key(open_peer):
    sub, pub = wired(open_peer, f"{NS}/a/*", capacity=100)
    before = time.time_ns()
    for k in range(50):
        pub.put({"v": 1, "reason": str(k)})
    got = poll_until(sub, 50)
    assert [codec.decode("stop", r.payload)["reason"] for r in got] == [str(k) for k in range(50)]
    assert {r.key for r in got} == {f"{NS}/a/x"}
    assert all(before <= r.rx_ns <= time.time_ns() for r in got)
    assert sub.received == 50 and sub.dropped == {}
    assert sub.poll(got.append) == 0  # nothing twice
    sub.close()
    pub.put({"v": 1, "reason": "late"})
    assert sub.poll(got.append) == 0  # closed: nothing more
    pub.close()


def test_a_reader_that_fell_behind_is_told(open_peer):
    sub, pub = wired(open_peer, f"{NS}/b", capacity=8)
    for k in range(30):
        pub.put({"v": 1, "reason": str(k)})
    time.sleep(0.3)  # all of them delivered into the ring: only the newest 8 are left
    got: list[Received] = []
    deadline = time.monotonic() + TIMEOUT_S
    while not got or codec.decode("stop", got[-1].payload)["reason"] != "29":
        assert time.monotonic() < deadline
        sub.poll(got.append)
        time.sleep(0.01)
    reasons = [int(codec.decode("stop", r.payload)["reason"]) for r in got]
    assert reasons == sorted(reasons) and len(reasons) < 30
    assert sub.dropped["ring full"] >= 1
    sub.close()
    pub.close()


def test_a_deadline_stops_handing_over_and_counts_the_rest(open_peer):
    sub, pub = wired(open_peer, f"{NS}/c", capacity=1000)
    for k in range(300):
        pub.put({"v": 1, "reason": str(k)})
    time.sleep(0.3)  # all delivered into the ring
    handed: list[Received] = []

    def slow(r: Received) -> None:
        handed.append(r)
        time.sleep(0.002)

    taken = sub.poll(slow, deadline=time.monotonic() + 0.02)
    assert taken == len(handed) and 0 < len(handed) < 300
    assert sub.dropped["stopped"] == 300 - len(handed)
    assert sub.poll(handed.append) == 0  # the rest was taken out, not left for later
    sub.close()
    pub.close()
