"""The simulated rig's wake-ups: at --batch 1 a thread wakes its loop for every tick; with
batches the loop's own timer wakes it once per batch (no thread handing every wake-up over: a
tenth of the process's CPU at --batch 8), every tick still goes out, and a stop message still
ends a batched run at once with its last, cut-short batch sent."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from hardware.process import HardwareOptions, run_hardware
from transport import codec, keys
from transport.bridge import Publisher, Received, subscribe_to_queue
from transport.session import open_session, peer_config, wait_for_router

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 30.0  # only reached when something is broken
RATE_HZ = 500.0


@pytest.fixture
def peer(router_endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(peer_config([router_endpoint])) as session:
        assert wait_for_router(session, TIMEOUT_S)
        yield session


@pytest.fixture
def ns() -> str:
    return f"test-rigwake-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def children() -> Iterator[list[subprocess.Popen]]:
    started: list[subprocess.Popen] = []
    yield started
    for child in started:
        if child.poll() is None:
            child.kill()
            child.wait()


class Payloads:
    """Raw meas and truth payloads under the namespace, in arrival order, per key; statuses
    decoded."""

    def __init__(self, session: zenoh.Session, ns: str) -> None:
        self.ns = ns
        self.raw: dict[str, list[bytes]] = defaultdict(list)
        self.status: list[dict] = []
        self.sub = subscribe_to_queue(session, keys.all_keys_wildcard(ns),
                                      asyncio.get_running_loop(), self._on)

    def _on(self, item: Received) -> None:
        kind, _ = keys.parse_key(self.ns, item.key)
        if kind in ("meas", "truth"):
            self.raw[item.key].append(bytes(item.payload))
        elif kind == "status":
            self.status.append(codec.decode("status", item.payload))

    def messages(self, key: str) -> list[dict]:
        kind, _ = keys.parse_key(self.ns, key)
        return [m for p in self.raw[key] for m in codec.decode_batch(kind, p)]

def start(children: list[subprocess.Popen], router_endpoint: str, ns: str,
          **options: object) -> subprocess.Popen:
    opts = {"namespace": ns, "connect": (router_endpoint,), "rate_hz": RATE_HZ,
            "agents": (1, 2, 3, 4), "wait_for_agents": False, **options}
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


def assert_every_tick(seen: Payloads, ticks: int) -> None:
    for key in [keys.meas_key(seen.ns, a) for a in (1, 2, 3, 4)] + [keys.truth_key(seen.ns)]:
        assert [m["k"] for m in seen.messages(key)] == list(range(ticks)), key


# --- the wake-ups -----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("batch, thread", [(1, True), (4, False)])
async def test_batches_wake_on_the_loop_without_a_ticker_thread(router_endpoint, peer, ns, batch,
                                                                thread):
    """At --batch 1 a thread wakes the loop for every tick (µs resolution); with batches the
    loop's own timer does, and the run still ticks every tick."""
    seen = Payloads(peer, ns)
    await asyncio.sleep(0.2)
    opts = HardwareOptions(namespace=ns, connect=(router_endpoint,), rate_hz=RATE_HZ,
                           agents=(1, 2, 3, 4), wait_for_agents=False, batch_ticks=batch,
                           duration_s=100 / RATE_HZ)
    run = asyncio.create_task(run_hardware(opts))
    tickers = 0
    while not run.done():
        tickers = max(tickers, sum(t.name == "hardware-ticker" for t in threading.enumerate()))
        await asyncio.sleep(0.005)
    assert await run == 0
    await asyncio.sleep(0.3)
    assert tickers == (1 if thread else 0)
    assert_every_tick(seen, 100)
    # A tick's truth goes out in the same sample as its measurements, batch for batch.
    samples = {kind: [[m["k"] for m in codec.decode_batch(kind, p)] for p in seen.raw[key]]
               for kind, key in (("meas", keys.meas_key(ns, 1)), ("truth", keys.truth_key(ns)))}
    assert samples["truth"] == samples["meas"]
    assert all(len(ks) == batch for ks in samples["meas"])
    final = seen.status[-1]
    assert final["state"] == "stopped" and final["ticks"] == 100


@pytest.mark.slow
async def test_a_stop_message_ends_a_batched_run_with_its_last_ticks_sent(router_endpoint, peer,
                                                                           ns, children):
    seen = Payloads(peer, ns)
    child = start(children, router_endpoint, ns, batch_ticks=8)
    meas = keys.meas_key(ns, 1)
    await wait_until(lambda: len(seen.raw[meas]) >= 10, "measurements")
    with Publisher(peer, keys.stop_key(ns), "stop") as stop:
        stop.put({"reason": "test says stop"})
        sent = time.monotonic()
        await wait_until(lambda: child.poll() is not None, "the hardware process to exit")
        took = time.monotonic() - sent
    assert child.returncode == 0
    await asyncio.sleep(0.3)
    final = seen.status[-1]
    assert final["state"] == "stopped" and final["reason"] == "test says stop"
    ticks = final["ticks"]
    assert_every_tick(seen, ticks)  # the batch cut short by the stop went out too
    assert took < 5.0
