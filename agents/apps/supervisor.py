"""`agents up`: the router, the hardware process, one process per agent, the live table, the
recording and the run summary — and a clean stop, always.

Order of a run: validate everything (topology, faults, options) before starting anything; open
the Zenoh router; start the recorder; start the children; wait until every process's liveliness
token is up (the hardware process starts ticking only then); run until the rig reports its duration
reached, a process fails for good, or Ctrl-C; then stop: `NS/ctl/stop` → SIGTERM → SIGKILL, each
with a timeout, and write the summary and close the recording.
"""

from __future__ import annotations

import asyncio
import json
import logging
import platform
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.apps.console import err_console
from agents.apps.live_table import live_table
from agents.formats.run_state import RunState
from agents.formats.summary import overload, write_summary
from hardware.processes import ManagedProcess, cli_argv, describe_exit, stop_all
from topologies import Topology
from transport import codec, keys
from transport.bridge import Publisher, Received, subscribe_to_queue, watch_alive
from transport.faults import FaultPlan
from transport.session import open_session, router_config

log = logging.getLogger(__name__)

# A stop must be quick on a loaded machine (Ctrl-C: everything gone within 2 s): the recording
# writes what arrived before the stop for at most this long, and counts the rest as dropped.
RECORD_STOP_BUDGET_S = 0.5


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
    namespace: str = "rospo"
    zenoh_config: Path | None = None
    connect: tuple[str, ...] = ()
    listen: str = "tcp/127.0.0.1:7447"
    logs: Path | None = None
    startup_timeout_s: float = 60.0
    batch_ticks: int = 4
    require_on_time: bool = False


class Supervisor:
    def __init__(self, opts: UpOptions) -> None:
        self.opts = opts
        self.state = RunState(opts.topology.agents)
        self.children: dict[str, ManagedProcess] = {}
        self.stop_reason: str | None = None
        self.failed: list[str] = []
        self.rejects = codec.RejectCounter("supervisor")
        self._subs: list[Any] = []
        self._interrupts = 0
        self.overloaded: list[str] = []

    # -- children --------------------------------------------------------------------------------
    def _common(self) -> list[str]:
        o = self.opts
        args = ["--topology", o.topology_spec, "--rate", repr(o.rate_hz), "--seed", str(o.seed),
                "--namespace", o.namespace, "--batch", str(o.batch_ticks)]
        for ep in self._child_connect():
            args += ["--connect", ep]
        if o.zenoh_config is not None and not o.connect:
            args += ["--zenoh-config", str(o.zenoh_config)]
        return args

    def _child_connect(self) -> list[str]:
        return list(self.opts.connect) or [self.opts.listen]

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
        self._add("hardware", cli_argv(*hw), max_restarts=0)
        for a in o.topology.agents:
            argv = cli_argv("agent", str(a), *self._common(), "--estimator", o.estimator,
                            *o.fault_args)
            self._add(f"agent {a}", argv, max_restarts=3 if o.restart == "on-failure" else 0)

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
                    self.request_stop("rig stopped")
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
        self.request_stop("interrupted (Ctrl-C)")
        if self._interrupts > 1:
            for c in self.children.values():
                c.signal(signal.SIGKILL)

    # -- Zenoh inputs ------------------------------------------------------------------------------
    def _subscribe(self, session: Any, loop: asyncio.AbstractEventLoop) -> None:
        ns = self.opts.namespace
        st = self.state

        def decoded(kind: str, handler: Any) -> Any:
            def on(r: Received) -> None:
                for msg in codec.decode_batch_or_count(kind, r.payload, self.rejects, r.key):
                    handler(r, msg)
            return on

        def on_estimate(r: Received, msg: dict) -> None:
            _, agent = keys.parse_key(ns, r.key)
            if agent is not None:
                st.on_estimate(agent, msg)

        self._subs += [
            subscribe_to_queue(session, keys.estimate_wildcard(ns), loop,
                               decoded("estimate", on_estimate)),
            subscribe_to_queue(session, keys.truth_key(ns), loop,
                               decoded("truth", lambda r, m: st.on_truth(m))),
            subscribe_to_queue(session, keys.status_key(ns), loop,
                               decoded("status", lambda r, m: st.on_status(m))),
            subscribe_to_queue(session, keys.stop_key(ns), loop,
                               decoded("stop", lambda r, m: st.on_stop(m))),
            watch_alive(session, keys.alive_wildcard(ns), loop, self._on_alive),
        ]

    def _on_alive(self, key: str, alive: bool) -> None:
        (self.state.alive.add if alive else self.state.alive.discard)(key)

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
                "batch_ticks": o.batch_ticks,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv[1:]}

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        o = self.opts
        config = router_config(listen=None if o.zenoh_config else [o.listen],
                               connect=o.connect, config_file=o.zenoh_config)
        with open_session(config) as session:
            self._subscribe(session, loop)
            stop_pub = Publisher(session, keys.stop_key(o.namespace), "stop")
            recording = None
            if o.record is not None:
                from agents.formats.recording import record_from_zenoh
                recording = record_from_zenoh(session, o.namespace, o.record,
                                              {k: json.dumps(v) if not isinstance(v, str) else v
                                               for k, v in self.config_record().items()})
            loop.add_signal_handler(signal.SIGINT, self._on_sigint)
            loop.add_signal_handler(signal.SIGTERM, lambda: self.request_stop("SIGTERM"))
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
                try:
                    stop_pub.put({"v": 1, "reason": reason, "t": self.state.rig_t})
                except Exception:
                    log.exception("could not publish the stop message")
                await stop_all(list(self.children.values()))
                await asyncio.sleep(0.05)  # last health reports still in flight
                summary = self.summary()
                summary["overloaded"] = self.overloaded = overload(summary)
                if o.summary is not None:
                    write_summary(o.summary, summary)
                if recording is not None:
                    recording.close(summary, budget_s=RECORD_STOP_BUDGET_S)
                stop_pub.close()
                for sub in self._subs:
                    sub.close()
        self._print_end()
        if self.overloaded and o.require_on_time:
            return 1
        return 1 if self.failed else 0

    async def _wait_for_start(self, started: float) -> None:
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

    async def _supervise(self, started: float) -> None:
        o = self.opts
        title = (f"agents up: {o.topology.name}, rig {o.rig}"
                 + (f"/{o.sim_profile}" if o.rig == "sim" else "")
                 + (f", {o.duration_s:g} s" if o.duration_s else ""))
        if err_console.is_terminal:
            from rich.live import Live

            with Live(live_table(self.state, self.children, title), console=err_console,
                      auto_refresh=False) as live:
                while await self._watch_once(started):
                    live.update(live_table(self.state, self.children, title), refresh=True)
                live.update(live_table(self.state, self.children, title), refresh=True)
            return
        last_print = time.monotonic()
        while await self._watch_once(started):  # no terminal (CI, a service): a line every 5 s
            if time.monotonic() - last_print > 5.0:
                last_print = time.monotonic()
                err_console.print(f"t={self.state.rig_t:.1f}s  " + "  ".join(
                    f"{a}:{v.estimate.phase if v.estimate else '-'}"
                    for a, v in self.state.views.items()))

    async def _watch_once(self, started: float) -> bool:
        """One supervision round (4 per second); False once the run must stop."""
        await asyncio.sleep(0.25)
        self._check_children()
        if self.state.stop_requested is not None:
            self.request_stop(self.state.stop_requested)
        limit = None if self.opts.duration_s is None else self.opts.duration_s + 60.0
        if limit is not None and time.monotonic() - started > limit:
            self.request_stop("wall-clock limit (the rig did not reach its duration)")
            self.failed.append("rig too slow")
        self.state.update_rates()
        return self.stop_reason is None

    # -- the end -----------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        from agents.formats.summary import agent_entry

        st = self.state
        agents: dict[str, Any] = {}
        links: dict[str, Any] = {}
        ticks = 0
        for a, view in st.views.items():
            h = view.health
            child = self.children.get(f"agent {a}")
            if view.estimate is None:
                agents[str(a)] = {"estimate": None, "error": None, "late_ticks": h.get(
                    "late_ticks"), "latency_ms": h.get("latency_ms"), "cpu_s": h.get("cpu_s"),
                    "restarts": child.restarts if child else 0, "rejected": h.get("rejected")}
                continue
            agents[str(a)] = agent_entry(
                view.estimate, st.errors_finite(a), late_ticks=h.get("late_ticks", 0),
                latency_ms=h.get("latency_ms"), cpu_s=h.get("cpu_s"),
                restarts=child.restarts if child else 0, rejected=h.get("rejected", 0),
                ticks=h.get("ticks"), missed_ticks=h.get("missed_ticks"),
                neighbours=h.get("neighbours"), error_max_last_5s=view.peak_errors())
            links.update(h.get("links", {}))
            ticks = max(ticks, view.estimate.k + 1)
        status = dict(st.status)
        return {"config": self.config_record(), "ticks": ticks, "agents": agents,
                "links": dict(sorted(links.items())), "stops": st.stops,
                "rig": {k: status.get(k) for k in ("ticks", "late_ticks", "state", "reason",
                                                    "fault", "cpu_s", "esc_commands", "realtime")},
                "failed": self.failed, "supervisor_rejected": self.rejects.total,
                "supervisor_cpu_s": time.process_time()}

    def _print_end(self) -> None:
        from agents.apps.console import estimates_table

        final = {a: v.estimate for a, v in self.state.views.items() if v.estimate is not None}
        if final:
            errors = {a: self.state.errors_finite(a) for a in final}
            err_console.print(estimates_table(final, None, 0, "final estimates", errors))
        lines = [f"stopped: {self.stop_reason}"]
        if self.failed:
            lines.append("failed: " + "; ".join(self.failed))
        if self.overloaded:
            lines.append("overloaded (the machine did not keep up; estimates are late): "
                         + "; ".join(self.overloaded)
                         + (" — --require-on-time: exit 1" if self.opts.require_on_time else ""))
        if self.opts.record:
            lines.append(f"recording: {self.opts.record}")
        if self.opts.summary:
            lines.append(f"summary: {self.opts.summary}")
        err_console.print("\n".join(lines))


def run_up(opts: UpOptions) -> int:
    return asyncio.run(Supervisor(opts).run())
