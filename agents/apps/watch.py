"""`agents watch`: the live table, recording and summary of a run from any machine.

A split run has one supervisor per machine, each supervising its own processes and summing up
its own agents; `agents watch` joins the run's router as a Zenoh client that only listens (with
`--secure`, as the `observer` role, which may write nothing) and shows the whole team: the same
:class:`RunState`, live table, MCAP recorder and summary as `agents up`.

It waits for the run to start (the rig's truth), and ends when the run does: a stop message on
``NS/ctl/stop``, the rig's status saying "stopped", or no truth for ``idle_s`` once it came. A
Ctrl-C (or SIGTERM) ends it too; the recording and the summary are written in every case.
"""

from __future__ import annotations

import asyncio
import json
import logging
import platform
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from agents.apps.console import err_console
from agents.apps.live_table import live_table
from agents.apps.supervisor import RECORD_STOP_BUDGET_S, RunFeed, team_summary
from agents.formats.run_state import RunState
from agents.formats.summary import write_summary
from topologies import Topology
from transport import codec, keys
from transport.session import (
    client_config,
    open_session,
    secure_client_config,
    split_run_defaults,
    wait_for_router,
)

log = logging.getLogger(__name__)

# After the run's stop: the agents' last reports (final estimates with their health) are on
# their way; collect them this long.
FINAL_REPORTS_S = 1.0
ROUTER_WAIT_S = 15.0


@dataclass
class WatchOptions:
    topology_spec: str
    topology: Topology
    connect: tuple[str, ...]
    namespace: str = "rospo"
    zenoh_config: Path | None = None
    secure: Path | None = None  # certificate directory: connect as the `observer` role
    record: Path | None = None
    summary: Path | None = None
    idle_s: float = 10.0  # no truth this long once it came: the run is over (or unreachable)


class Watcher:
    def __init__(self, opts: WatchOptions) -> None:
        self.opts = opts
        self.state = RunState(opts.topology.agents)
        self.rejects = codec.RejectCounter("watch")
        self.stop_reason: str | None = None
        self.batch_ticks = 0  # the smallest batch in the rig's status: the run's --batch
        self._last_truth: float | None = None
        self._interrupts = 0
        self._feed: RunFeed | None = None

    def session_config(self) -> zenoh.Config:
        o = self.opts
        if o.secure is not None:
            return split_run_defaults(secure_client_config(o.secure, "observer", o.connect,
                                                           o.zenoh_config))
        return client_config(o.connect, o.zenoh_config)

    def _on_truth(self, msgs: list[dict[str, Any]]) -> None:
        self._last_truth = time.monotonic()
        for msg in msgs:
            self.state.on_truth(msg)

    def _on_alive(self, key: str, alive: bool) -> None:
        (self.state.alive.add if alive else self.state.alive.discard)(key)

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
            log.info("watch stopping: %s", reason)

    def _on_sigint(self) -> None:
        self._interrupts += 1
        self.request_stop("interrupted (Ctrl-C)")

    def config_record(self) -> dict[str, Any]:
        o = self.opts
        try:
            from importlib.metadata import version
            versions = {"rospo-agents": version("rospo-agents"),
                        "eclipse-zenoh": version("eclipse-zenoh")}
        except Exception:
            versions = {}
        versions["python"] = platform.python_version()
        return {"topology": o.topology.name, "graph": o.topology.to_dict(),
                "namespace": o.namespace, "recorded_by": "agents watch",
                "connect": list(o.connect), "secure": o.secure is not None,
                "batch_ticks": self.batch_ticks or 1, "versions": versions,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv[1:]}

    def _check_end(self) -> None:
        st = self.state
        batch = st.status.get("batch")
        if type(batch) is int and batch >= 1:  # batches only grow: the first is the run's
            self.batch_ticks = min(self.batch_ticks or batch, batch)
        if st.stop_requested is not None:
            self.request_stop(f"run stopped: {st.stop_requested}")
        elif st.status.get("state") == "stopped":
            self.request_stop(f"rig stopped ({st.status.get('reason') or 'no reason given'})")
        elif (self._last_truth is not None
              and time.monotonic() - self._last_truth > self.opts.idle_s):
            self.request_stop(f"no truth from the rig for {self.opts.idle_s:g} s")

    async def run(self) -> int:
        o = self.opts
        loop = asyncio.get_running_loop()
        with open_session(self.session_config()) as session:
            if not await loop.run_in_executor(None, wait_for_router, session, ROUTER_WAIT_S):
                err_console.print(f"agents: error: no router at {', '.join(o.connect)} after "
                                  f"{ROUTER_WAIT_S:.0f} s")
                return 2
            self._feed = RunFeed(session, o.namespace, self.state, self.rejects, loop,
                                 self._on_alive, on_truth=self._on_truth)
            recording = None
            config = self.config_record()
            if o.record is not None:
                from agents.formats.recording import record_from_zenoh

                recording = record_from_zenoh(session, o.namespace, o.record, _strings(config))
            loop.add_signal_handler(signal.SIGINT, self._on_sigint)
            loop.add_signal_handler(signal.SIGTERM, lambda: self.request_stop("SIGTERM"))
            err_console.print(f"watching namespace {o.namespace!r} at {', '.join(o.connect)}"
                              + (" (mutual TLS, as observer)" if o.secure else "")
                              + "; Ctrl-C stops watching (the run goes on)")
            try:
                await self._show()
                if self._interrupts == 0 and self.stop_reason is not None \
                        and not self.stop_reason.startswith("no truth"):
                    await asyncio.sleep(FINAL_REPORTS_S)
            finally:
                if self._feed is not None:
                    self._feed.poll(final=True)  # the agents' final reports
                config = self.config_record() | {"started": config["started"]}
                summary = team_summary(self.state, config, o.topology.agents, {})
                summary.update({"stopped": self.stop_reason, "watch_rejected": self.rejects.total,
                                "alive_at_end": sorted(self.state.alive)})
                if o.summary is not None:
                    write_summary(o.summary, summary)
                if recording is not None:
                    # the batch is known only now: a later config record wins for readers
                    from agents.formats.recording import CONFIG_METADATA

                    recording.add_metadata(CONFIG_METADATA, _strings(config))
                    recording.close(summary, budget_s=RECORD_STOP_BUDGET_S)
                if self._feed is not None:
                    self._feed.close()
                loop.remove_signal_handler(signal.SIGINT)
                loop.remove_signal_handler(signal.SIGTERM)
        self._print_end()
        return 0

    async def _show(self) -> None:
        o = self.opts
        title = f"agents watch: {o.topology.name}, namespace {o.namespace}"
        ns = o.namespace
        if err_console.is_terminal:
            from rich.live import Live

            with Live(live_table(self.state, {}, title, ns), console=err_console,
                      auto_refresh=False) as live:
                while await self._once():
                    live.update(live_table(self.state, {}, title, ns), refresh=True)
                live.update(live_table(self.state, {}, title, ns), refresh=True)
            return
        last_print = time.monotonic()
        waiting_said = False
        while await self._once():  # no terminal: a line every 5 s
            if self._last_truth is None and not waiting_said:
                waiting_said = True
                err_console.print("waiting for the run to start (the rig's truth)")
            if time.monotonic() - last_print > 5.0:
                last_print = time.monotonic()
                err_console.print(f"t={self.state.rig_t:.1f}s  " + "  ".join(
                    f"{a}:{v.estimate.phase if v.estimate else '-'}"
                    for a, v in self.state.views.items()))

    async def _once(self) -> bool:
        await asyncio.sleep(0.25)
        if self._feed is not None:
            self._feed.poll()
        self._check_end()
        self.state.update_rates()
        return self.stop_reason is None

    def _print_end(self) -> None:
        from agents.apps.console import estimates_table

        final = {a: v.estimate for a, v in self.state.views.items() if v.estimate is not None}
        if final:
            errors = {a: self.state.errors_finite(a) for a in final}
            err_console.print(estimates_table(final, None, 0, "final estimates", errors))
        lines = [f"stopped watching: {self.stop_reason}"]
        missing = [a for a, v in self.state.views.items() if v.estimate is None]
        if missing:
            lines.append(f"no estimates seen from agents {', '.join(map(str, missing))}")
        if self.opts.record:
            lines.append(f"recording: {self.opts.record}")
        if self.opts.summary:
            lines.append(f"summary: {self.opts.summary}")
        err_console.print("\n".join(lines))


def _strings(config: dict[str, Any]) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in config.items()}


def run_watch(opts: WatchOptions) -> int:
    keys.validate_namespace(opts.namespace)
    return asyncio.run(Watcher(opts).run())
