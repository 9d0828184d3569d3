"""The hardware process (``agents hardware``): the clock of a run (docs/design.md, "Processes and time").

It opens a Zenoh **peer** session, declares ``NS/alive/rig``, waits until every agent's token
``NS/alive/agent/<i>`` is alive (unless told not to; a timeout ends the process with one error
line and exit status 3), then ticks at ``rate_hz``. At tick k (rig time ``t = k / rate_hz``) it
asks its backend for a :class:`~hardware.backend.RigTick` and publishes one ``meas`` per agent on
``NS/rig/meas/<i>`` (with ``"wall"`` = ``time.time()`` at publish, for latency downstream), the
``truth`` on ``NS/rig/truth`` (in open loop, one sample every TRUTH_FLUSH_S of rig time)
and, every 1/10 s of rig time, the ``status`` on ``NS/rig/status`` (with ``"ticks"`` published
so far, ``"late_ticks"``, ``"state": "running"``, ``"cpu_s"`` the process's CPU time). In closed
loop (``control``) the latest ``NS/agent/<i>/command`` of every agent goes to the backend.

Timing — absolute deadlines ``T0 + k / rate_hz`` on ``time.monotonic()``, so the rig clock never
drifts from the wall clock. ``asyncio.sleep`` alone wakes up to ~1 ms late (epoll rounds its
timeout up to whole milliseconds), so a small thread (:class:`hardware.ticker.PeriodicThread`) sleeps with
µs resolution until just before each deadline and wakes the loop with ``call_soon_threadsafe``;
everything else runs on the loop. A tick whose messages leave more than half a period after its
deadline is counted late; a loop that fell behind catches up tick by tick (k stays consecutive).
With batches the simulated rig wakes once per batch, at its last tick's deadline, and computes
the batch's ticks back to back; there (``--batch`` ≥ 2) the loop's own timer wakes it instead of
the thread: a batch may leave half a wake-up period late before it counts as late, so epoll's
millisecond is within the budget, and a thread handing every wake-up over to the loop (its own
wake-ups, a self-pipe write and read, the interpreter lock passed back and forth) was a tenth of
the process's CPU at ``--batch 8``.

Stop — on a ``NS/ctl/stop`` message, SIGINT/SIGTERM, a backend failure, or when ``duration_s`` of
rig time is reached: ``backend.stop(reason)`` first (actuators safe), then a last ``status`` with
``"state": "stopped", "reason": ...`` and, when the duration was reached, a ``NS/ctl/stop``
``{"reason": "duration reached", "t": ...}`` so the agents stop even without a supervisor.

Exit status: 0 after an orderly stop (message, signal, duration), 1 when the rig failed, 2 for
bad options or configuration, 3 when the agents (or the Zenoh network) did not show up in time.
User errors print one line on stderr, never a traceback.

Zenoh rules kept: callbacks only hand off (:mod:`transport.bridge`), nothing calls Zenoh from a
callback, the session is closed with ``with``, publishers, subscribers and the token are kept
referenced until the end.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import inspect
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from hardware.backend import (
    Command,
    CommandError,
    ForceCommand,
    RigBackend,
    RigTick,
    command_parts,
)
from hardware.batch_growth import BatchGrowth, GrowthOptions
from hardware.processes import PARENT_ENV, supervisor_gone
from hardware.realtime import freeze_startup_heap
from hardware.ticker import PeriodicThread
from transport import codec, keys
from transport.bridge import Publisher, Received, declare_alive, subscribe_to_queue, watch_alive
from transport.session import TransportError, open_session, peer_config

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_RIG_FAILED = 1
EXIT_BAD_OPTIONS = 2
EXIT_NOT_READY = 3

DURATION_REACHED = "duration reached"
RIGS = ("sim", "rospo")
STATUS_RATE_HZ = 10.0
FLUSH_S = 0.1
"""Pause between the last messages and closing the session: Zenoh sends in the background, and
closing at once can lose what was just put."""
MAX_RATE_HZ = 10_000.0
TRUTH_FLUSH_S = 0.05
"""Open loop, the truth of the ticks goes out in one sample at most this often (rig time): it
only feeds the supervisor's scoring and the recording, which keep each tick's truth. Closed
loop, it goes with every batch of measurements: an oracle agent steers on it."""
COMMAND_TIMEOUT_S = 0.1
"""A closed-loop command older than this (rig time) is replaced by 0 N."""
_STOPPED = ForceCommand((0.0, 0.0), 1.0)


class HardwareError(Exception):
    """A problem the user can fix (options, configuration, missing backend): one-line message."""


@dataclass(frozen=True)
class HardwareOptions:
    """What ``agents hardware`` runs.

    rig: ``"sim"`` or ``"rospo"``; sim_profile: ``"ideal"`` or ``"rospo"`` (sim only); rig_config:
    the real rig's TOML file (rospo only); arm: let the real rig's motors spin; agents: agent ids
    (agent ``agents[i]`` owns turret i); rate_hz: ticks per second; seed: simulated noise;
    duration_s: rig time after which to stop (None: until told); namespace: key prefix; connect:
    Zenoh endpoints (empty: the local router); zenoh_config: a JSON5 file; control: closed loop
    (apply the agents' commands); wait_for_agents / wait_timeout_s: wait for every agent's
    liveliness token before the first tick, at most this long (s); batch_ticks: measurements
    and truth go out B ticks at a time, one sample per agent (and one of truth) after ticks with
    k mod B = B-1; grow_batch: double B when the rig or an agent falls behind
    (hardware.batch_growth), else keep it.
    """

    rig: str = "sim"
    sim_profile: str = "ideal"
    rig_config: Path | None = None
    arm: bool = False
    agents: tuple[int, ...] = (1, 2, 3, 4)
    rate_hz: float = 500.0
    seed: int = 1
    duration_s: float | None = None
    namespace: str = keys.DEFAULT_NAMESPACE
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    control: bool = False
    wait_for_agents: bool = True
    wait_timeout_s: float = 30.0
    batch_ticks: int = 1
    grow_batch: bool = True

    def validate(self) -> None:
        """Raise :class:`HardwareError` naming the first option that cannot work."""
        if self.rig not in RIGS:
            raise HardwareError(f"--rig must be one of {', '.join(RIGS)}, got {self.rig!r}")
        agents = tuple(self.agents)
        if not agents:
            raise HardwareError("no agents given")
        if any(type(a) is not int or a < 1 for a in agents):
            raise HardwareError(f"agent ids must be positive integers, got {list(agents)}")
        if len(set(agents)) != len(agents):
            raise HardwareError(f"agent ids must be distinct, got {list(agents)}")
        if not (_is_number(self.rate_hz) and 0 < self.rate_hz <= MAX_RATE_HZ):
            raise HardwareError(f"--rate must be a number of Hz in (0, {MAX_RATE_HZ:g}], "
                                f"got {self.rate_hz!r}")
        if self.duration_s is not None and not (_is_number(self.duration_s) and self.duration_s > 0):
            raise HardwareError(f"--duration must be positive, got {self.duration_s!r}")
        if type(self.batch_ticks) is not int or not 1 <= self.batch_ticks <= codec.MAX_BATCH:
            raise HardwareError(f"--batch must be a whole number of ticks in [1, "
                                f"{codec.MAX_BATCH}], got {self.batch_ticks!r}")
        if not (_is_number(self.wait_timeout_s) and self.wait_timeout_s > 0):
            raise HardwareError(f"the wait timeout must be positive, got {self.wait_timeout_s!r}")
        try:
            keys.validate_namespace(self.namespace)
        except keys.KeyExprError as exc:
            raise HardwareError(f"--namespace: {exc}") from None
        if isinstance(self.connect, str):
            raise HardwareError("connect must be a list of endpoints, not a string")
        if self.rig == "rospo" and self.rig_config is None:
            raise HardwareError("--rig rospo needs --rig-config FILE (see deploy/rig/)")
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise HardwareError(f"Zenoh config file {str(self.zenoh_config)!r} does not exist")


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# --- timing ---------------------------------------------------------------------------------------


@dataclass
class TickCounts:
    """Ticks published, late ones (published > half a period after the deadline), worst lateness."""

    ticks: int = 0
    late: int = 0
    max_late_s: float = 0.0
    stale_commands: int = 0

    def record(self, late_by_s: float, late_after_s: float) -> bool:
        """Count a tick published `late_by_s` after its deadline; whether it was late."""
        self.ticks += 1
        late = late_by_s > late_after_s
        self.late += late
        self.max_late_s = max(self.max_late_s, late_by_s)
        return late


# --- the run ----------------------------------------------------------------------------------------


async def make_backend(opts: HardwareOptions) -> RigBackend:
    """The backend of ``opts.rig`` (the real one imported lazily); :class:`HardwareError` if it
    cannot be built from the options."""
    if opts.rig == "sim":
        from hardware.sim.rig import SimRig, SimRigError

        try:
            return SimRig(opts.agents, opts.sim_profile, rate_hz=opts.rate_hz, seed=opts.seed)
        except SimRigError as exc:
            raise HardwareError(str(exc)) from None
    try:
        module = importlib.import_module("hardware.rospo.rig")
    except ModuleNotFoundError as exc:
        if exc.name in ("hardware.rospo.rig", "hardware.rospo"):
            raise HardwareError("the real-rig backend (hardware.rospo.rig) is not available in "
                                "this installation; use --rig sim") from None
        raise
    try:
        backend = module.RospoRig.from_config(opts.rig_config, opts)
        if inspect.isawaitable(backend):
            backend = await backend
    except (ValueError, OSError) as exc:
        message = " ".join(str(exc).split())
        if str(opts.rig_config) not in message:
            message = f"rig configuration {str(opts.rig_config)!r}: {message}"
        raise HardwareError(message) from None
    return backend


class _Run:
    """One run of the hardware process on an open session (all methods run on the loop)."""

    def __init__(self, opts: HardwareOptions, session: zenoh.Session, backend: RigBackend) -> None:
        self.opts = opts
        self.session = session
        self.backend = backend
        self.loop = asyncio.get_running_loop()
        self.period = 1.0 / opts.rate_hz
        # --fixed-batch: a growth capped at the batch it starts with
        self.growth = BatchGrowth(opts.batch_ticks, GrowthOptions.at_rate(
            opts.rate_hz, own_ticks=opts.rig == "sim",
            max_batch=codec.MAX_BATCH if opts.grow_batch else opts.batch_ticks))
        self.wake_every = opts.batch_ticks if opts.rig == "sim" else 1
        self.status_every = max(1, round(opts.rate_hz / STATUS_RATE_HZ))
        self.truth_ticks = 1 if opts.control else \
            min(codec.MAX_BATCH, max(1, round(TRUTH_FLUSH_S * opts.rate_hz)))
        self.n_ticks = (max(1, round(opts.duration_s * opts.rate_hz))
                        if opts.duration_s is not None else None)
        self.rejects = codec.RejectCounter("hardware input")
        self.publish_errors = codec.RejectCounter("hardware output")
        self.commands: dict[int, ForceCommand] = {}
        self.command_k: dict[int, int] = {}  # the tick each agent's command was computed for
        self.alive: set[int] = set()
        self.alive_changed = asyncio.Event()
        self.wake = asyncio.Event()
        self.stop_reason: str | None = None
        self.failed = False
        self.counts = TickCounts()
        self.last_k = 0
        self.last_t = 0.0
        self.last_status: dict[str, Any] = {}
        self._wake_pending = False
        self._lost_agents: set[int] = set()
        self.duration_reached = False

        ns = opts.namespace
        # References kept on self: Zenoh undeclares what gets garbage-collected.
        self.token = declare_alive(session, keys.alive_rig_key(ns))
        self.pending_meas: dict[int, list[dict[str, Any]]] = {a: [] for a in opts.agents}
        self.pending_truth: list[dict[str, Any]] = []
        # (agent, its pending list) in publishing order, for the per-tick loop; the lists are
        # only ever cleared in place, so these stay the very lists of pending_meas.
        self._meas_slots = list(self.pending_meas.items())
        # The simulated rig's measurements and truth are built here from the floats of our own
        # simulation, 2 500 messages a second: receivers validate them (as the agents' shares),
        # the encoder need not — that was half of their encoding. The real rig's values come
        # from devices and stay checked before they leave.
        checked = opts.rig != "sim"
        self.meas_pubs = {a: Publisher(session, keys.meas_key(ns, a), "meas", validate=checked)
                          for a in opts.agents}
        self.truth_pub = Publisher(session, keys.truth_key(ns), "truth", validate=checked)
        self.status_pub = Publisher(session, keys.status_key(ns), "status")
        self.stop_pub = Publisher(session, keys.stop_key(ns), "stop")
        self.subs = [subscribe_to_queue(session, keys.stop_key(ns), self.loop, self._on_stop),
                     watch_alive(session, keys.alive_agents_wildcard(ns), self.loop, self._on_alive)]
        if opts.control:
            self.subs.append(subscribe_to_queue(session, keys.command_wildcard(ns), self.loop,
                                                self._on_command))
        if opts.grow_batch:
            self.subs.append(subscribe_to_queue(session, keys.load_wildcard(ns), self.loop,
                                                self._on_load))

    # --- inputs (loop thread, handed off by transport.bridge) ------------------------------------

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
            log.info("stopping: %s", reason)
        self.wake.set()
        self.alive_changed.set()

    def _on_stop(self, item: Received) -> None:
        msg = codec.decode_or_count("stop", item.payload, self.rejects, item.key)
        if msg is not None:
            self.request_stop(msg["reason"])

    def _on_command(self, item: Received) -> None:
        try:
            kind, agent = keys.parse_key(self.opts.namespace, item.key)
        except keys.KeyExprError:
            self.rejects.add("command: bad key", item.key)
            return
        if kind != "command" or agent not in self.meas_pubs:
            self.rejects.add("command: unknown agent", item.key)
            return
        msg = codec.decode_or_count("command", item.payload, self.rejects, item.key)
        if msg is None:
            return
        try:  # the backends' own check, here at the boundary, counted by reason
            f, w = command_parts(ForceCommand(tuple(msg["f"]), msg.get("w", 1.0)))
        except CommandError as exc:
            self.rejects.add(f"command: {exc.reason}", item.key)
            return
        if msg["k"] < self.command_k.get(agent, -1):
            self.rejects.add("command: older than the one applied", item.key)
            return
        self.commands[agent] = ForceCommand(f, w)
        self.command_k[agent] = msg["k"]

    def _on_load(self, item: Received) -> None:
        """An agent fell behind: larger batches from the next aligned tick on."""
        try:
            kind, agent = keys.parse_key(self.opts.namespace, item.key)
        except keys.KeyExprError:
            kind, agent = "", None
        if kind != "load" or agent not in self.meas_pubs:
            self.rejects.add("load: unknown agent", item.key)
            return
        msg = codec.decode_or_count("load", item.payload, self.rejects, item.key)
        if msg is not None:
            self.growth.agent_load(self.last_k, agent, msg["late"], msg["b"],
                                   msg["k"] - msg["n"] + 1)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            kind, agent = keys.parse_key(self.opts.namespace, key)
        except keys.KeyExprError:
            self.rejects.add("liveliness: bad key", key)
            return
        if kind != "alive_agent" or agent is None:
            return
        if alive:
            self.alive.add(agent)
        else:
            self.alive.discard(agent)
            if (agent in self.meas_pubs and self.counts.ticks and self.stop_reason is None
                    and agent not in self._lost_agents):
                self._lost_agents.add(agent)
                log.warning("agent %d's liveliness token disappeared during the run", agent)
        self.alive_changed.set()

    def _wake_from_thread(self) -> None:
        # Runs on the ticker thread: one pending wake-up at most, so a busy loop sees one
        # late tick instead of a queue of them.
        if not self._wake_pending:
            self._wake_pending = True
            self.loop.call_soon_threadsafe(self._on_wake)

    def _on_wake(self) -> None:
        self._wake_pending = False
        self.wake.set()

    # --- phases ----------------------------------------------------------------------------------

    async def _wait_until(self, ready: Callable[[], bool], deadline: float) -> bool:
        while not ready():
            if self.stop_reason is not None:
                return True
            remaining = deadline - self.loop.time()
            if remaining <= 0:
                return False
            self.alive_changed.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.alive_changed.wait(), min(remaining, 0.05))
        return True

    def _connected(self) -> bool:
        info = self.session.info
        return bool(info.routers_zid()) or bool(info.peers_zid())

    async def wait_ready(self) -> str | None:
        """None when the network and (if asked) every agent are there, else the error text."""
        deadline = self.loop.time() + self.opts.wait_timeout_s
        if not await self._wait_until(self._connected, deadline):
            where = ", ".join(self.opts.connect) or "the local router"
            return (f"no Zenoh router or peer reachable ({where}) after "
                    f"{self.opts.wait_timeout_s:g} s")
        if not self.opts.wait_for_agents:
            return None
        needed = set(self.opts.agents)
        log.info("waiting for agents %s", sorted(needed))
        if not await self._wait_until(lambda: needed <= self.alive, deadline):
            missing = ", ".join(str(a) for a in sorted(needed - self.alive))
            return (f"agents {missing} not alive after {self.opts.wait_timeout_s:g} s (no "
                    f"liveliness token {keys.alive_agents_wildcard(self.opts.namespace)})")
        return None

    async def tick_loop(self) -> None:
        period = self.period
        lead = min(2e-4, period / 10.0)
        t0 = time.monotonic() + period
        # The simulated rig has no devices to serve between batches: it wakes once per batch
        # and computes its ticks back to back (their messages go out together anyway).
        wake = self.wake_every
        ticker: PeriodicThread | None = None
        timer: asyncio.TimerHandle | None = None
        if wake == 1:
            ticker = PeriodicThread(period, t0, self._wake_from_thread, lead_s=lead,
                                    name="hardware-ticker")
            ticker.start()
        monotonic, wake_event = time.monotonic, self.wake
        k = 0
        try:
            while self.stop_reason is None:
                if ticker is None:
                    # Wake at the deadline of the last tick of k's batch, as the thread would
                    # (after a stall, k having caught up: the next batch still ahead), taken
                    # over to the loop's clock.
                    if timer is not None:
                        timer.cancel()
                    wake = self._batch_at(k)
                    last = k - k % wake + wake - 1
                    timer = self.loop.call_later(t0 + last * period - lead - monotonic(),
                                                 wake_event.set)
                await wake_event.wait()
                wake_event.clear()
                while self.stop_reason is None:
                    deadline = t0 + k * period
                    if monotonic() < deadline - lead:
                        break
                    await self._tick(k, k * period, deadline)
                    k += 1
                    if self.n_ticks is not None and k >= self.n_ticks:
                        self.duration_reached = True
                        self.request_stop(DURATION_REACHED)
        finally:
            if ticker is not None:
                ticker.stop()
            if timer is not None:
                timer.cancel()

    def _current_commands(self, k: int) -> dict[int, Command]:
        """Each agent's newest command; one computed more than COMMAND_TIMEOUT_S of rig time ago
        (an agent stopped, frozen or cut off) becomes 0 N: never its last value."""
        limit = COMMAND_TIMEOUT_S * self.opts.rate_hz
        out: dict[int, Command] = {}
        for agent, command in self.commands.items():
            if k - self.command_k[agent] > limit and command is not _STOPPED:
                log.warning("agent %d's command is %.0f ms old: 0 N", agent,
                            1e3 * (k - self.command_k[agent]) / self.opts.rate_hz)
                self.commands[agent] = command = _STOPPED
                self.counts.stale_commands += 1
            out[agent] = command
        return out

    async def _tick(self, k: int, t: float, deadline: float) -> None:
        commands = self._current_commands(k) if self.opts.control else None
        try:
            rig_tick: RigTick = await self.backend.tick(k, t, commands)
        except Exception as exc:
            log.debug("rig tick %d failed", k, exc_info=True)
            self.failed = True
            self.request_stop(f"rig failure: {' '.join(str(exc).split()) or type(exc).__name__}")
            return
        meas = rig_tick.meas
        b = self._batch_at(k)
        for agent, pending in self._meas_slots:
            m = meas.get(agent)
            if m is None:
                self.publish_errors.add("meas: missing from the rig tick", str(agent))
                continue
            f, vel = m.f, m.vel
            pending.append({"v": 1, "k": k, "t": t, "f": [f[0], f[1]], "vel": [vel[0], vel[1]],
                            "tau": m.tau, "b": b})
        if rig_tick.truth is not None:
            self.pending_truth.append({"v": 1, "k": k, "t": t, **rig_tick.truth})
        if k % b == b - 1:
            self.publish_measurements()
            if len(self.pending_truth) + b > self.truth_ticks:  # the next batch would overrun
                self.publish_truth()
        self.last_k, self.last_t = k, t
        self.last_status = rig_tick.status
        fault = rig_tick.status.get("fault")
        # Late: published more than half a wake-up period (one tick, or a batch for the
        # simulated rig, whose ticks are computed back to back) after its wake-up's deadline.
        wake_deadline = deadline + (self.wake_every - 1 - k % self.wake_every) * self.period
        late = self.counts.record(time.monotonic() - wake_deadline,
                                  0.5 * self.period * self.wake_every)
        self.growth.tick_done(k, late)
        if k % self.status_every == 0:
            self.publish_status("running")
        if fault is not None and not self.failed:
            # A faulted rig (ESC emergency, lost serial or mocap: motors already stopped) ends
            # the run.
            self.failed = True
            self.request_stop(f"rig fault: {fault}")

    def _batch_at(self, k: int) -> int:
        """Tick k's batch (`hardware.batch_growth`); the simulated rig wakes once per batch."""
        b = self.growth.batch_for(k)
        if self.wake_every > 1:  # the simulated rig on its loop's timer (tick_loop)
            self.wake_every = b
        return b

    def publish_measurements(self) -> None:
        """Send every agent's pending measurements (one sample each), stamped with the wall
        time of sending (`wall`: latency downstream)."""
        for agent, msgs in self.pending_meas.items():
            if not msgs:
                continue
            wall = time.time()
            for m in msgs:
                m["wall"] = wall
            self._send(self.meas_pubs[agent], msgs)
            msgs.clear()

    def publish_truth(self) -> None:
        """Send the pending ticks' truth (one sample per batch, like the measurements)."""
        if self.pending_truth:
            self._send(self.truth_pub, self.pending_truth)
            self.pending_truth = []

    def _put(self, pub: Publisher, msg: dict[str, Any]) -> None:
        self._send(pub, [msg])

    def _send(self, pub: Publisher, msgs: list[dict[str, Any]]) -> None:
        """Publish (a batch where the kind has them); an error is counted, not fatal."""
        try:
            pub.put_batch(msgs)
        except codec.MessageError as exc:
            self.publish_errors.add(f"{pub.kind}: {exc.reason}")
        except zenoh.ZError as exc:
            self.publish_errors.add(f"{pub.kind}: zenoh error", str(exc))

    def publish_status(self, state: str, reason: str | None = None) -> None:
        status = self.last_status
        msg: dict[str, Any] = {
            "rotor_hz": [], "servo_rad": [], "battery_v": None, "armed": False, "fault": None,
            "rig": self.opts.rig, **status,
            "v": 1, "k": self.last_k, "t": self.last_t,
            "ticks": self.counts.ticks, "late_ticks": self.counts.late, "state": state,
            "cpu_s": time.process_time(), "batch": self.growth.batch,
        }
        if self.growth.changes:
            msg["batch_changes"] = [{"k": k, "batch": b, "why": why}
                                    for k, b, why in self.growth.changes]
        if reason is not None:
            msg["reason"] = reason
        if self.rejects.total:
            msg["rejected"] = self.rejects.as_dict()
        if self.opts.control:
            msg["stale_commands"] = self.counts.stale_commands
        self._put(self.status_pub, msg)

    async def finish(self) -> None:
        """Backend stopped first, then the last status (and the stop message on duration)."""
        reason = self.stop_reason or "stopped"
        try:
            await self.backend.stop(reason)
        except Exception as exc:
            self.failed = True
            log.error("stopping the rig failed: %s", exc, exc_info=log.isEnabledFor(logging.DEBUG))
        self.publish_measurements()  # a batch cut short by the stop
        self.publish_truth()
        self.publish_status("stopped", reason)
        if self.duration_reached and reason == DURATION_REACHED and self.n_ticks is not None:
            self._put(self.stop_pub, {"v": 1, "k": self.n_ticks, "t": self.n_ticks * self.period,
                                      "reason": DURATION_REACHED})
        c = self.counts
        log.info("stopped after %d ticks (%d late, worst %.2f ms): %s", c.ticks, c.late,
                 1e3 * c.max_late_s, reason)
        if self.rejects.total:
            log.info("rejected inputs: %s", self.rejects.as_dict())
        if self.publish_errors.total:
            log.warning("messages not published: %s", self.publish_errors.as_dict())
        await asyncio.sleep(FLUSH_S)

    def close(self) -> None:
        for sub in self.subs:
            sub.close()
        for pub in (*self.meas_pubs.values(), self.truth_pub, self.status_pub, self.stop_pub):
            pub.close()
        with contextlib.suppress(zenoh.ZError):
            self.token.undeclare()


def _error(message: str) -> None:
    print(f"agents hardware: error: {message}", file=sys.stderr, flush=True)


def _install_signals(loop: asyncio.AbstractEventLoop, run: _Run) -> list[int]:
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, run.request_stop, signal.Signals(sig).name)
            installed.append(sig)
        except (RuntimeError, ValueError, NotImplementedError):
            # Not the main thread (or no signal support): whoever runs us handles signals.
            pass
    return installed


async def run_hardware(opts: HardwareOptions) -> int:
    """Run the hardware process until it is stopped; the exit status (see the module docstring)."""
    try:
        opts.validate()
        backend = await make_backend(opts)
    except HardwareError as exc:
        _error(str(exc))
        return EXIT_BAD_OPTIONS
    try:
        config = peer_config(list(opts.connect) or None, opts.zenoh_config)
        session = open_session(config)
    except TransportError as exc:
        _error(str(exc))
        return EXIT_BAD_OPTIONS
    loop = asyncio.get_running_loop()
    with session:
        run = _Run(opts, session, backend)
        installed = _install_signals(loop, run)
        orphan_watch = loop.create_task(_watch_parent(run))
        try:
            return await _run_phases(run)
        finally:
            orphan_watch.cancel()
            for sig in installed:
                loop.remove_signal_handler(sig)
            run.close()


async def _watch_parent(run: _Run) -> None:
    """Under `agents up`: stop the rig if the supervisor dies, so no orphan keeps the motors or
    the simulation running."""
    if not os.environ.get(PARENT_ENV):
        return
    while not supervisor_gone():
        await asyncio.sleep(0.5)
    run.request_stop("supervisor gone")


async def _run_phases(run: _Run) -> int:
    opts = run.opts
    try:
        await run.backend.__aenter__()
    except Exception as exc:
        log.debug("starting the rig failed", exc_info=True)
        _error(f"cannot start the {opts.rig} rig: {' '.join(str(exc).split()) or type(exc).__name__}")
        return EXIT_RIG_FAILED
    status = EXIT_OK
    try:
        problem = await run.wait_ready()
        if problem is not None:
            run.request_stop(problem)
            await run.finish()
            _error(problem)
            return EXIT_NOT_READY
        if run.stop_reason is None:
            log.debug("%d start-up objects frozen", freeze_startup_heap())
            await run.tick_loop()
        await run.finish()
        if run.failed:
            _error(run.stop_reason or "the rig failed")
            status = EXIT_RIG_FAILED
    finally:
        try:
            await run.backend.__aexit__(None, None, None)
        except Exception as exc:
            log.error("closing the rig failed: %s", exc)
            status = EXIT_RIG_FAILED
    return status


def main(opts: HardwareOptions) -> int:
    """Synchronous entry point: run the process on a fresh event loop; the exit status."""
    try:
        return asyncio.run(run_hardware(opts))
    except KeyboardInterrupt:
        # A second Ctrl-C while stopping: the backend already had its stop.
        return EXIT_OK
