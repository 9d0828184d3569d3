"""`agents up`: the router, the hardware process, one process per agent, the live table, the
recording and the run summary — and a clean stop, always.

Order of a run: validate everything (topology, faults, options) before starting anything; open
the Zenoh router; start the recorder; start the children; wait until every process's liveliness
token is up (the hardware process starts ticking only then); run until the rig reports its duration
reached, a process fails for good, or Ctrl-C; then stop: `NS/ctl/stop` → SIGTERM → SIGKILL, each
with a timeout, and write the summary and close the recording.

Split runs (`--run hardware,1,2` here, `--run 3,4` on another machine): each supervisor starts
and supervises only the processes named, and waits for the whole team's liveliness tokens. The
one without `--connect` runs the router; one with `--connect` joins it as a Zenoh client, and its
children are clients too (docs/multi-host.md: peers' direct links and Zenoh's 5 s
`wait_before_close` stalled the team when a host went away). The run is the rig's: the
supervisor that runs `hardware` ends it for everyone (`NS/ctl/stop`); the others stop when it
ends (the stop message, the rig's status "stopped", or the rig's token gone for
`RIG_GONE_S`), and a Ctrl-C there stops only that machine's processes.
"""

from __future__ import annotations

import asyncio
import json
import logging
import platform
import signal
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.apps.console import err_console
from agents.apps.live_table import live_table, tracking_line
from agents.formats.run_state import RunState
from agents.formats.summary import overload, write_summary
from agents.runtime.agent_runtime import LIVE_BATCH_TICKS
from agents.runtime.control_link import ControlOptions
from hardware.processes import ManagedProcess, cli_argv, describe_exit, stop_all
from hardware.realtime import freeze_startup_heap
from topologies import Topology
from transport import codec, keys
from transport.bridge import Publisher, Received, Subscription, subscribe_to_queue, watch_alive
from transport.codec import MAX_BATCH
from transport.faults import FaultPlan
from transport.polled import PolledSubscription
from transport.session import (
    client_config,
    local_endpoint,
    open_session,
    router_config,
    secure_client_config,
    secure_router,
    split_run_defaults,
    tls_settings,
    write_config,
)

log = logging.getLogger(__name__)

# A stop must be quick on a loaded machine (Ctrl-C: everything gone within 2 s): the recording
# writes what arrived before the stop for at most this long, and counts the rest as dropped.
RECORD_STOP_BUDGET_S = 0.5
MAX_WAITING_ESTIMATES = 20_000
"""Estimates held back for their tick's truth at most (a rig that stopped sending truth)."""
# A split run's supervisor without the hardware process stops when the rig's liveliness token has
# been gone this long (its machine is down or cut off; a short outage is survived).
RIG_GONE_S = 15.0
RIG_REASON_WAIT_S = 0.5
"""After the hardware process ended by itself, its stop message (the run's reason) gets this long
to arrive before the run stops as "rig stopped" (s)."""


@dataclass
class UpOptions:
    topology_spec: str
    topology: Topology
    plan: FaultPlan
    fault_args: list[str] = field(default_factory=list)  # passed to every agent as given
    rig: str = "sim"
    sim_profile: str = "ideal"
    rig_config: Path | None = None
    arm: bool = False
    duration_s: float | None = 30.0
    rate_hz: float = 500.0
    seed: int = 1
    restart: str = "on-failure"
    estimator: str = "default"
    record: Path | None = None
    summary: Path | None = None
    control: bool = False
    control_options: ControlOptions | None = None  # with control: the agents' controller
    namespace: str = "rospo"
    zenoh_config: Path | None = None
    connect: tuple[str, ...] = ()
    listen: str = "tcp/127.0.0.1:7447"
    logs: Path | None = None
    startup_timeout_s: float = 60.0
    batch_ticks: int = LIVE_BATCH_TICKS
    fixed_batch: bool = False  # the rig keeps batch_ticks even when the machine falls behind
    require_on_time: bool = False
    # Split runs: the processes this machine starts, "hardware" and agent ids as text (None:
    # all of them, the whole run on one machine). See the module docstring.
    run: tuple[str, ...] | None = None
    secure: Path | None = None  # certificate directory: mutual TLS, access control by role

    @property
    def split(self) -> bool:
        return self.run is not None

    @property
    def joins(self) -> bool:
        """Whether this supervisor joins another machine's router instead of running one."""
        return self.run is not None and bool(self.connect)

    @property
    def runs_hardware(self) -> bool:
        return self.run is None or "hardware" in self.run

    @property
    def local_agents(self) -> tuple[int, ...]:
        return tuple(a for a in self.topology.agents if self.run is None or str(a) in self.run)


class Supervisor:
    def __init__(self, opts: UpOptions) -> None:
        self.opts = opts
        self.state = RunState(opts.topology.agents)
        self.children: dict[str, ManagedProcess] = {}
        self.stop_reason: str | None = None
        self.failed: list[str] = []
        self.rejects = codec.RejectCounter("supervisor")
        self._feed: RunFeed | None = None
        self._interrupts = 0
        self.overloaded: list[str] = []
        self._child_config: Path | None = None  # split runs: the children's Zenoh file
        self._rig_gone_since: float | None = None
        self._own_stop = False  # stopped for a reason of this machine (Ctrl-C, SIGTERM)
        self._ready_at: float | None = None  # every process of the team alive
        self._rig_exited_at: float | None = None  # the hardware process ended by itself

    # -- children --------------------------------------------------------------------------------
    def _common(self) -> list[str]:
        o = self.opts
        args = ["--topology", o.topology_spec, "--rate", repr(o.rate_hz), "--seed", str(o.seed),
                "--namespace", o.namespace, "--batch", str(o.batch_ticks)]
        if self._child_config is not None:
            # split run: a client of the router; endpoints and settings in the file
            args += ["--zenoh-config", str(self._child_config)]
        else:
            for ep in self._child_connect():
                args += ["--connect", ep]
            if o.zenoh_config is not None and not o.connect:
                args += ["--zenoh-config", str(o.zenoh_config)]
        if o.secure is not None:
            args += ["--secure", str(o.secure)]
        return args

    def _child_connect(self) -> list[str]:
        if self.opts.split or self.opts.secure is not None:
            return list(self.opts.connect) if self.opts.joins else \
                [local_endpoint(self.opts.listen)]
        return list(self.opts.connect) or [self.opts.listen]

    def _session_config(self) -> zenoh.Config:
        """This supervisor's own session: the router, or (joining) a client of another's."""
        o = self.opts
        if o.joins:
            wait_ms = int(o.startup_timeout_s * 1000)
            if o.secure is not None:
                config = secure_client_config(o.secure, "supervisor", o.connect, o.zenoh_config,
                                              timeout_ms=wait_ms)
                return split_run_defaults(config)
            return client_config(o.connect, o.zenoh_config, timeout_ms=wait_ms)
        if o.split or o.secure is not None:
            config = router_config(listen=[o.listen], connect=() if o.split else o.connect,
                                   config_file=o.zenoh_config)
        else:
            config = router_config(listen=None if o.zenoh_config else [o.listen],
                                   connect=o.connect, config_file=o.zenoh_config)
        if o.secure is not None:
            secure_router(config, o.secure, o.namespace)
        return split_run_defaults(config) if o.split else config

    def _check_roles(self) -> None:
        """With --secure: every certificate this machine's processes need, before any starts."""
        o = self.opts
        if o.secure is None:
            return
        roles = [f"agent-{a}" for a in o.local_agents]
        if o.runs_hardware:
            roles.insert(0, "hardware")
        roles.append("supervisor" if o.joins else "router")
        for role in roles:
            tls_settings(o.secure, role)

    def _make_children(self) -> None:
        o = self.opts
        hw = ["hardware", "--rig", o.rig, "--sim", o.sim_profile, *self._common()]
        if o.duration_s is not None:
            hw += ["--duration", f"{o.duration_s}s"]
        if o.rig_config is not None:
            hw += ["--rig-config", str(o.rig_config)]
        if o.arm:
            hw.append("--arm")
        if o.control:
            hw.append("--control")
        if o.fixed_batch:
            hw.append("--fixed-batch")
        if o.runs_hardware:
            self._add("hardware", cli_argv(*hw), max_restarts=0)
        for a in o.local_agents:
            argv = cli_argv("agent", str(a), *self._common(), "--estimator", o.estimator,
                            *o.fault_args, *self._control_args())
            self._add(f"agent {a}", argv, max_restarts=3 if o.restart == "on-failure" else 0)

    def _control_args(self) -> list[str]:
        c = self.opts.control_options
        if not self.opts.control or c is None:
            return []
        gains = c.controller.gains
        args = ["--control", "--trajectory", c.trajectory, "--k-v", repr(gains.k_v),
                "--k-omega", repr(gains.k_omega)]
        return [*args, "--control-oracle"] if c.oracle else args

    def _add(self, name: str, argv: list[str], max_restarts: int) -> None:
        log_path = None
        if self.opts.logs is not None:
            log_path = self.opts.logs / f"{name.replace(' ', '-')}.log"
        self.children[name] = ManagedProcess(name, argv, log_path, max_restarts)

    def _check_children(self) -> None:
        for name, child in self.children.items():
            code = child.poll_exit()
            if code is None:
                continue
            if self.stop_reason is not None:
                continue  # stopping: exits are expected
            what = describe_exit(code)
            if name == "hardware":
                if code == 0:
                    # Its stop message (why: "duration reached") went out before it exited,
                    # but may reach the loop after this round: `_watch_once` waits for it.
                    self._rig_exited_at = time.monotonic()
                else:
                    self.state.add_stop("rig", f"failed: {what}")
                    self.failed.append(f"{name}: {what}")
                    child.failed = True
                    self.request_stop(f"hardware process failed ({what})")
                continue
            if code == 0:
                # An orderly exit: the agent obeyed a stop message the supervisor has not
                # processed yet (the rig's "duration reached" races with the exit).
                self.state.add_stop(name, "stopped")
                continue
            self.state.add_stop(name, f"exited unexpectedly: {what}")
            if child.restarts < child.max_restarts:
                child.restarts += 1
                err_console.print(f"[yellow]{name} {what}: restart {child.restarts}/"
                                  f"{child.max_restarts}[/yellow]")
                log.warning("%s %s: restarting (%d/%d)", name, what, child.restarts,
                            child.max_restarts)
                child.start()
            else:
                child.failed = True
                self.failed.append(f"{name}: {what}")
                err_console.print(f"[red]{name} {what}: failed for good[/red]")

    # -- stop ------------------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
            log.info("stopping: %s", reason)

    def _on_sigint(self) -> None:
        self._interrupts += 1
        self._own_stop = self._own_stop or self.stop_reason is None
        self.request_stop("interrupted (Ctrl-C)")
        if self._interrupts > 1:
            for c in self.children.values():
                c.signal(signal.SIGKILL)

    def _on_sigterm(self) -> None:
        self._own_stop = self._own_stop or self.stop_reason is None
        self.request_stop("SIGTERM")

    # -- Zenoh inputs ------------------------------------------------------------------------------
    def _subscribe(self, session: Any, loop: asyncio.AbstractEventLoop) -> None:
        self._feed = RunFeed(session, self.opts.namespace, self.state, self.rejects, loop,
                             self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        (self.state.alive.add if alive else self.state.alive.discard)(key)
        if key == keys.alive_rig_key(self.opts.namespace):
            self._rig_gone_since = None if alive else time.monotonic()

    def _all_alive(self) -> bool:
        ns = self.opts.namespace
        want = {keys.alive_rig_key(ns)} | {keys.alive_agent_key(ns, a)
                                           for a in self.opts.topology.agents}
        return want <= self.state.alive

    # -- the run -----------------------------------------------------------------------------------
    def config_record(self) -> dict[str, Any]:
        o = self.opts
        try:
            from importlib.metadata import version
            versions = {"rospo-agents": version("rospo-agents"), "eclipse-zenoh":
                        version("eclipse-zenoh")}
        except Exception:
            versions = {}
        versions["python"] = platform.python_version()
        return {"topology": o.topology.name, "graph": o.topology.to_dict(), "rate_hz": o.rate_hz,
                "seed": o.seed, "faults": o.plan.to_dict(), "rig": o.rig,
                "sim": o.sim_profile, "estimator": o.estimator, "duration_s": o.duration_s,
                "control": o.control, "namespace": o.namespace, "versions": versions,
                "batch_ticks": o.batch_ticks, "secure": o.secure is not None,
                **({"run": list(o.run)} if o.run is not None else {}),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv[1:]}

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        o = self.opts
        self._check_roles()
        config = self._session_config()
        with tempfile.TemporaryDirectory(prefix="rospo-up-") as tmp, \
                open_session(config) as session:
            if o.split:
                self._child_config = write_config(
                    client_config(self._child_connect(), o.zenoh_config), Path(tmp) / "child.json5")
            self._subscribe(session, loop)
            stop_pub = Publisher(session, keys.stop_key(o.namespace), "stop")
            recording = None
            if o.record is not None:
                from agents.formats.recording import record_from_zenoh
                recording = record_from_zenoh(session, o.namespace, o.record,
                                              {k: json.dumps(v) if not isinstance(v, str) else v
                                               for k, v in self.config_record().items()})
            loop.add_signal_handler(signal.SIGINT, self._on_sigint)
            loop.add_signal_handler(signal.SIGTERM, self._on_sigterm)
            freeze_startup_heap()  # its pauses would come while the run ticks
            self._make_children()
            for child in self.children.values():
                child.start()
            started = time.monotonic()
            try:
                await self._wait_for_start(started)
                await self._supervise(started)
            finally:
                reason = self.stop_reason or "stopped"
                self.state.add_stop("supervisor", reason)
                if o.runs_hardware:  # the run is the rig's: its supervisor ends it for everyone
                    try:
                        stop_pub.put({"v": 1, "reason": reason, "t": self.state.rig_t})
                    except Exception:
                        log.exception("could not publish the stop message")
                elif self._own_stop:
                    # Without the stop message (this machine's own stop): SIGTERM at once.
                    err_console.print("stopping this machine's processes only; the run goes on")
                    for child in self.children.values():
                        child.signal(signal.SIGTERM)
                await stop_all(list(self.children.values()))
                await asyncio.sleep(0.05)  # last health reports still in flight
                summary = self.summary()
                summary["overloaded"] = self.overloaded = overload(summary)
                if o.summary is not None:
                    write_summary(o.summary, summary)
                if recording is not None:
                    recording.close(summary, budget_s=RECORD_STOP_BUDGET_S)
                stop_pub.close()
                if self._feed is not None:
                    self._feed.close()
        self._print_end()
        if self.overloaded and o.require_on_time:
            return 1
        return 1 if self.failed else 0

    async def _wait_for_start(self, started: float) -> None:
        if self.opts.split:
            o = self.opts
            here = ", ".join(o.run or ())
            err_console.print(f"this machine runs: {here}; "
                              + (f"joined the router at {', '.join(o.connect)}" if o.joins
                                 else f"router listening on {o.listen}")
                              + f"; waiting up to {o.startup_timeout_s:.0f} s for the rest of "
                              "the team")
        while not self._all_alive():
            self._check_children()
            if self.stop_reason is not None:
                return
            if time.monotonic() - started > self.opts.startup_timeout_s:
                missing = sorted(
                    {keys.alive_rig_key(self.opts.namespace)}
                    | {keys.alive_agent_key(self.opts.namespace, a)
                       for a in self.opts.topology.agents} - self.state.alive)
                self.failed.append("startup timeout")
                self.request_stop(f"not every process came up within "
                                  f"{self.opts.startup_timeout_s:.0f} s: missing {missing}")
                return
            await asyncio.sleep(0.05)
        log.info("all processes alive after %.2f s", time.monotonic() - started)
        self._ready_at = time.monotonic()

    async def _supervise(self, started: float) -> None:
        o = self.opts
        title = (f"agents up: {o.topology.name}, rig {o.rig}"
                 + (f"/{o.sim_profile}" if o.rig == "sim" else "")
                 + (f", {o.duration_s:g} s" if o.duration_s else "")
                 + (f"; here: {', '.join(o.run)}" if o.run is not None else ""))
        ns = o.namespace if o.split else None
        if err_console.is_terminal:
            from rich.live import Live

            with Live(live_table(self.state, self.children, title, ns), console=err_console,
                      auto_refresh=False) as live:
                while await self._watch_once(started):
                    live.update(live_table(self.state, self.children, title, ns), refresh=True)
                live.update(live_table(self.state, self.children, title, ns), refresh=True)
            return
        last_print = time.monotonic()
        while await self._watch_once(started):  # no terminal (CI, a service): a line every 5 s
            if time.monotonic() - last_print > 5.0:
                last_print = time.monotonic()
                err_console.print(f"t={self.state.rig_t:.1f}s  " + "  ".join(
                    f"{a}:{v.estimate.phase if v.estimate else '-'}"
                    for a, v in self.state.views.items()))
                if self.state.desired:
                    err_console.print("  " + tracking_line(self.state))

    async def _watch_once(self, started: float) -> bool:
        """One supervision round (4 per second); False once the run must stop."""
        await asyncio.sleep(0.25)
        self._poll()
        self._check_children()
        if self.state.stop_requested is not None:
            self.request_stop(self.state.stop_requested)
        elif self._rig_exited_at is not None \
                and time.monotonic() - self._rig_exited_at > RIG_REASON_WAIT_S:
            self.request_stop("rig stopped")
        if not self.opts.runs_hardware:
            # The rig is another machine's: stop with it; its duration is not ours to judge.
            self._follow_the_rig()
            self.state.update_rates()
            return self.stop_reason is None
        if self.opts.split:
            started = self._ready_at or started
        limit = None if self.opts.duration_s is None else self.opts.duration_s + 60.0
        if limit is not None and time.monotonic() - started > limit:
            self.request_stop("wall-clock limit (the rig did not reach its duration)")
            self.failed.append("rig too slow")
        self.state.update_rates()
        return self.stop_reason is None

    def _follow_the_rig(self) -> None:
        st = self.state.status
        if st.get("state") == "stopped":
            self.request_stop(f"rig stopped ({st.get('reason') or 'no reason given'})")
        elif (self._rig_gone_since is not None
              and time.monotonic() - self._rig_gone_since > RIG_GONE_S):
            self.failed.append("rig gone")
            self.request_stop(f"the rig's liveliness token has been gone for {RIG_GONE_S:.0f} s "
                              "(its machine is down or cut off)")

    # -- the end -----------------------------------------------------------------------------------
    def _poll(self, final: bool = False) -> None:
        if self._feed is not None:
            self._feed.poll(final)

    def summary(self) -> dict[str, Any]:
        o = self.opts
        self._poll(final=True)  # the agents' final reports
        restarts = {a: child.restarts for a in o.topology.agents
                    if (child := self.children.get(f"agent {a}")) is not None}
        # A split run's supervisor summarizes its own agents (`agents watch` the whole team).
        out = team_summary(self.state, self.config_record(), o.local_agents, restarts)
        out.update({"failed": self.failed, "supervisor_rejected": self.rejects.total,
                    "supervisor_cpu_s": time.process_time()})
        return out

    def _print_end(self) -> None:
        from agents.apps.console import estimates_table

        final = {a: v.estimate for a, v in self.state.views.items() if v.estimate is not None}
        if final:
            errors = {a: self.state.errors_finite(a) for a in final}
            err_console.print(estimates_table(final, None, 0, "final estimates", errors))
        lines = [f"stopped: {self.stop_reason}"]
        rig = self.state.status
        reason = rig.get("reason") if rig.get("state") == "stopped" else None
        if reason and str(reason) not in (self.stop_reason or ""):
            # The hardware process's exit is seen before its last status (which says why, and
            # who missed a deadline): say that too, not only "exit status 1".
            lines.append(f"rig: {reason}")
        if self.state.desired:
            lines.append(tracking_line(self.state))
        if self.failed:
            lines.append("failed: " + "; ".join(self.failed))
        grown = batch_growth_line(rig)
        if grown:
            lines.append(grown)
        if self.overloaded:
            lines.append("overloaded (the machine did not keep up; estimates are late): "
                         + "; ".join(self.overloaded)
                         + (" — --require-on-time: exit 1" if self.opts.require_on_time else ""))
            if self.opts.batch_ticks < MAX_BATCH and not grown:
                # Most of an agent's CPU is per message, not per tick (README, "Live").
                lines.append(f"  a larger --batch (this run: {self.opts.batch_ticks}) costs less "
                             "CPU per tick, for later estimates")
        if self.opts.record:
            lines.append(f"recording: {self.opts.record}")
        if self.opts.summary:
            lines.append(f"summary: {self.opts.summary}")
        err_console.print("\n".join(lines))


class RunFeed:
    """A run's messages into a :class:`RunState`: what `agents up` and `agents watch` show and
    sum up.

    Estimates, truth and desired motion (hundreds of samples a second) are polled
    (:mod:`transport.polled`): they wait in Zenoh's ring channels until :meth:`poll`, which
    the table's round calls four times a second and the summary once more at the end — the
    table samples, it is not woken for every message. Status, stop messages and liveliness
    changes (a few a second) come through the loop as they arrive. ``on_truth`` gets each
    truth sample's ticks (default: into ``state``).
    """

    def __init__(self, session: Any, ns: str, state: RunState, rejects: codec.RejectCounter,
                 loop: asyncio.AbstractEventLoop, on_alive: Callable[[str, bool], Any],
                 on_truth: Callable[[list[dict[str, Any]]], Any] | None = None) -> None:
        self.ns, self.state, self.rejects = ns, state, rejects
        self._on_truth = on_truth
        self._truth = PolledSubscription(session, keys.truth_key(ns))
        self._estimates = PolledSubscription(session, keys.estimate_wildcard(ns))
        self._desired = PolledSubscription(session, keys.desired_wildcard(ns))
        self._take_desired = self._decoded("desired", self._on_desired)
        self._waiting: list[tuple[int, dict[str, Any]]] = []  # estimates ahead of the truth
        self._take_estimate = self._decoded("estimate", self._on_estimate)
        self._subs: list[Subscription] = [
            subscribe_to_queue(session, keys.status_key(ns), loop,
                               self._decoded("status", lambda r, m: state.on_status(m))),
            subscribe_to_queue(session, keys.stop_key(ns), loop,
                               self._decoded("stop", lambda r, m: state.on_stop(m))),
            watch_alive(session, keys.alive_wildcard(ns), loop, on_alive),
        ]

    def _decoded(self, kind: str, handler: Callable[[Received, dict[str, Any]], Any]
                 ) -> Callable[[Received], None]:
        def on(r: Received) -> None:
            for msg in codec.decode_batch_or_count(kind, r.payload, self.rejects, r.key):
                handler(r, msg)
        return on

    def _agent_of(self, r: Received) -> int | None:
        try:
            return keys.parse_key(self.ns, r.key)[1]
        except keys.KeyExprError:
            return None

    def poll(self, final: bool = False) -> None:
        """Take in everything that arrived since the last poll. Estimates are taken out before
        the truth and applied after it, so that every estimate finds its tick's truth; one
        newer than the newest truth (the rig sends truth less often than the agents send
        estimates: hardware.process.TRUTH_FLUSH_S) waits for the next poll, unless `final`."""
        fresh: list[Received] = []
        self._estimates.poll(fresh.append)
        self._truth.poll(self._truth_batch)
        self._desired.poll(self._take_desired)
        for r in fresh:
            self._take_estimate(r)  # after those that waited: in order
        waiting, self._waiting = self._waiting, []
        newest = self.state.rig_k
        for agent, msg in waiting:
            if (not final and newest is not None and msg["k"] > newest
                    and len(self._waiting) < MAX_WAITING_ESTIMATES):
                self._waiting.append((agent, msg))
            else:
                self.state.on_estimate(agent, msg)

    def _truth_batch(self, r: Received) -> None:
        msgs = codec.decode_batch_or_count("truth", r.payload, self.rejects, r.key)
        if self._on_truth is not None:
            self._on_truth(msgs)
        else:
            for msg in msgs:
                self.state.on_truth(msg)

    def _on_estimate(self, r: Received, msg: dict[str, Any]) -> None:
        agent = self._agent_of(r)
        if agent is not None:
            self._waiting.append((agent, msg))

    def _on_desired(self, r: Received, msg: dict[str, Any]) -> None:
        agent = self._agent_of(r)
        if agent is not None:
            self.state.on_desired(agent, msg)

    @property
    def dropped(self) -> dict[str, int]:
        """Samples lost before they reached the state, per reason."""
        out: Counter[str] = Counter()
        for sub in (self._truth, self._estimates, self._desired):
            out.update(sub.dropped)
        for s in self._subs:
            out.update(s.dropped)
        return dict(out)

    def close(self) -> None:
        for polled in (self._truth, self._estimates, self._desired):
            polled.close()
        for sub in self._subs:
            sub.close()


def team_summary(state: RunState, config: Mapping[str, Any], agents: Iterable[int],
                 restarts: Mapping[int, int]) -> dict[str, Any]:
    """The run summary's configuration, per-agent (``agents``) estimates, errors and health,
    their links, the stops seen and the rig's status (restarts: of the agents supervised here;
    absent ones are reported as 0)."""
    from agents.formats.summary import agent_entry

    st = state
    entries: dict[str, Any] = {}
    links: dict[str, Any] = {}
    ticks = 0
    for a in agents:
        view = st.views[a]
        h = view.health
        if view.estimate is None:
            entries[str(a)] = {"estimate": None, "error": None, "late_ticks": h.get(
                "late_ticks"), "latency_ms": h.get("latency_ms"), "age_ms": h.get("age_ms"),
                "cpu_s": h.get("cpu_s"),
                "restarts": restarts.get(a, 0), "rejected": h.get("rejected")}
            continue
        entries[str(a)] = agent_entry(
            view.estimate, st.errors_finite(a), late_ticks=h.get("late_ticks", 0),
            latency_ms=h.get("latency_ms"), age_ms=h.get("age_ms"), cpu_s=h.get("cpu_s"),
            restarts=restarts.get(a, 0), rejected=h.get("rejected", 0),
            ticks=h.get("ticks"), missed_ticks=h.get("missed_ticks"),
            neighbours=h.get("neighbours"), error_max_last_5s=view.peak_errors())
        links.update(h.get("links", {}))
        ticks = max(ticks, view.estimate.k + 1)
    status = dict(st.status)
    out = {"config": dict(config), "ticks": ticks, "agents": entries,
           "links": dict(sorted(links.items())), "stops": st.stops,
           "rig": {k: status.get(k) for k in ("ticks", "late_ticks", "state", "reason",
                                               "fault", "cpu_s", "esc_commands", "realtime",
                                               "batch", "batch_changes")}}
    if st.desired:  # closed loop
        st.tracking.saturated = dict(status.get("limit_counts") or {})
        out["tracking"] = {**st.tracking.to_dict(),
                           "stale_commands": status.get("stale_commands", 0)}
    return out


def batch_growth_line(status: Mapping[str, Any]) -> str:
    """What the rig's status says of batches grown under load (hardware.batch_growth), or ""."""
    changes = status.get("batch_changes")
    if not isinstance(changes, list) or not changes:
        return ""
    rate = status.get("k") / status["t"] if status.get("t") else None
    steps = []
    for c in changes:
        if not isinstance(c, dict):
            continue
        at = f" at {c.get('k', 0) / rate:.1f} s" if rate else f" from tick {c.get('k')}"
        steps.append(f"{c.get('batch')} ticks{at} ({c.get('why')})")
    return ("fell back to larger batches (the machine did not keep up): " + "; ".join(steps)
            + " — --batch sets the first one, --fixed-batch keeps it")


def run_up(opts: UpOptions) -> int:
    return asyncio.run(Supervisor(opts).run())
