"""The one-consumer-thread inbox (`transport.inbox`): loud and quiet subscriptions, on a real
router on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from transport import codec
from transport.bridge import Publisher, Received
from transport.inbox import ThreadInbox

TIMEOUT_S = 15.0  # generous: only reached when something is broken
NS = "test-inbox"


def matched(*pubs: Publisher) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not all(p.matched for p in pubs):
        assert time.monotonic() < deadline, "subscriber never matched"
        time.sleep(0.01)


def drain(inbox: ThreadInbox, n: int, **kw: bool) -> list[tuple[str, object]]:
    out = []
    deadline = time.monotonic() + TIMEOUT_S
    while len(out) < n:
        assert time.monotonic() < deadline, f"got {len(out)} of {n} items"
        out += inbox.take(0.05, **kw)
    return out


def wire(open_peer: Callable[[], zenoh.Session], prefix: str,
         **inbox_options: int) -> tuple[ThreadInbox, Publisher, Publisher]:
    """An inbox with a loud key and a quiet key, and a publisher for each on another peer."""
    inbox = ThreadInbox(**inbox_options)
    sub_session, pub_session = open_peer(), open_peer()
    inbox.subscribe(sub_session, f"{prefix}/loud", "loud")
    inbox.subscribe(sub_session, f"{prefix}/quiet", "quiet", quiet=True)
    loud = Publisher(pub_session, f"{prefix}/loud", "stop")
    quiet = Publisher(pub_session, f"{prefix}/quiet", "stop")
    matched(loud, quiet)
    return inbox, loud, quiet


@pytest.fixture
def wired(open_peer: Callable[[], zenoh.Session]
          ) -> Iterator[tuple[ThreadInbox, Publisher, Publisher]]:
    inbox, loud, quiet = wire(open_peer, NS)
    yield inbox, loud, quiet
    inbox.close()
    loud.close()
    quiet.close()


def stop(reason: str) -> dict[str, object]:
    return {"v": 1, "reason": reason}


def test_every_sample_comes_out_with_its_tag_and_payload(wired) -> None:
    inbox, loud, quiet = wired
    for n in range(5):
        loud.put(stop(f"l{n}"))
        quiet.put(stop(f"q{n}"))
    items = drain(inbox, 10)
    tags = [tag for tag, _ in items]
    assert tags.count("loud") == 5 and tags.count("quiet") == 5
    assert all(isinstance(r, Received) and r.rx_ns > 0 for _, r in items)
    # Each kind keeps its own order.
    for tag in ("loud", "quiet"):
        payloads = [r.payload for t, r in items if t == tag]
        assert payloads == sorted(payloads)


def test_a_quiet_sample_does_not_end_a_plain_wait(wired) -> None:
    inbox, _, quiet = wired
    threading.Timer(0.05, quiet.put, args=(stop("later"),)).start()
    t0 = time.monotonic()
    items = inbox.take(1.0)  # nobody wakes us: the whole timeout passes, then it is handed out
    assert time.monotonic() - t0 >= 0.95
    assert [tag for tag, _ in items] == ["quiet"]
    assert items[0][1].key == f"{NS}/quiet"


def test_a_quiet_sample_ends_the_wait_when_asked_to(wired) -> None:
    inbox, _, quiet = wired
    threading.Timer(0.05, quiet.put, args=(stop("q"),)).start()
    t0 = time.monotonic()
    items = inbox.take(TIMEOUT_S, quiet_wakes=True)
    assert [tag for tag, _ in items] == ["quiet"]
    assert time.monotonic() - t0 < TIMEOUT_S / 2  # woken by the sample, not by the timeout


def test_one_take_hands_over_the_quiet_samples_before_the_loud_one_that_woke_us(wired) -> None:
    inbox, loud, quiet = wired
    quiet.put(stop("q1"))
    quiet.put(stop("q2"))
    time.sleep(0.2)
    loud.put(stop("l"))
    time.sleep(0.2)
    items = inbox.take(TIMEOUT_S)
    assert [tag for tag, _ in items] == ["quiet", "quiet", "loud"]
    assert [r.payload for _, r in items[:2]] == [codec.encode("stop", stop(q)) for q in ("q1", "q2")]
    assert inbox.take(0) == []


@pytest.mark.parametrize("quiet", [True, False], ids=["quiet", "loud"])
def test_a_wildcard_subscription_reports_each_sample_key(
        open_peer: Callable[[], zenoh.Session], quiet: bool) -> None:
    inbox = ThreadInbox()
    prefix = f"{NS}/w-{'quiet' if quiet else 'loud'}"
    inbox.subscribe(open_peer(), f"{prefix}/*", "w", quiet=quiet)
    pubs = [Publisher(open_peer(), f"{prefix}/{n}", "stop") for n in (1, 2)]
    matched(*pubs)
    for pub in pubs:
        pub.put(stop("x"))
    items = drain(inbox, 2)
    assert sorted(r.key for _, r in items) == [f"{prefix}/1", f"{prefix}/2"]
    inbox.close()
    for pub in pubs:
        pub.close()


def test_backlog_and_closed_inbox_drop(open_peer: Callable[[], zenoh.Session]) -> None:
    inbox, loud, quiet = wire(open_peer, f"{NS}/b", max_pending=3)
    for n in range(6):
        loud.put(stop(f"l{n}"))
        quiet.put(stop(f"q{n}"))
    deadline = time.monotonic() + TIMEOUT_S
    while inbox.dropped["backlog full"] < 3:  # loud: the newest are refused, and counted
        assert time.monotonic() < deadline, dict(inbox.dropped)
        time.sleep(0.01)
    time.sleep(0.2)  # the quiet samples are in too
    items = drain(inbox, 6)
    assert inbox.take(0) == []
    # quiet: the ring keeps the newest three
    assert [r.payload for t, r in items if t == "quiet"] == \
        [codec.encode("stop", stop(f"q{n}")) for n in (3, 4, 5)]
    assert [r.payload for t, r in items if t == "loud"] == \
        [codec.encode("stop", stop(f"l{n}")) for n in (0, 1, 2)]
    inbox.close()
    loud.put(stop("after close"))  # the subscriber is undeclared: nothing arrives, nothing breaks
    assert inbox.take(0.1) == []
    loud.close()
    quiet.close()
