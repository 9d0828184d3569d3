"""A split run over real (namespaced) hosts: the router, the hardware process and agents 1-2 on
"odroid", agents 3-4 on "lab1", an observer on "lab2", each host a Linux network namespace with
its own interface on a bridge (itself in a namespace of its own, so the test leaves nothing in
the machine's own network). Every process is a real `agents` command run with `ip netns exec`.

Why namespaces and not loopback: on loopback every process shares one TCP/IP stack, so nothing
tests that the processes find each other by the addresses a lab would use, or what happens when
one machine's link goes away while the others carry on.

The observer is this file run as a script (`python tests/test_multihost.py observe ...`) inside
lab2: it feeds the agents' estimates and the rig's truth into the supervisor's own
:class:`agents.formats.run_state.RunState` (the same pairing and scoring as `agents up`) and
prints a JSON snapshot twice a second, which the test reads.

The same split runs secured (`--secure`: mutual TLS, the router's access control by role), with
an intruder — this file run as `intrude` in lab2 — that tries to get in without a valid
certificate and to write, with agent 3's, what only others may write. The router command and
the secured router's rules are also tested on loopback, without namespaces (those tests run
everywhere).

The same split is also started the way an operator does it — `agents up --run hardware,1,2
--listen` on odroid, `agents up --run 3,4 --connect` on lab1, `agents watch` on lab2 (secured;
and plain, with an outage and a fault change from lab2) — and, on loopback, two supervisors and
a watcher, and `agents up --secure` alone.

The namespace tests are skipped unless root with `ip netns` working. No netem on this kernel:
the outage is a link taken down (`ip link set ... down`), which is what a pulled cable or a
Wi-Fi drop looks like to TCP; delays and loss would use the project's own fault model
(`--delay`, `--drop`). docs/multi-host.md describes what the tests found.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from agents.runtime.agent_runtime import LIVE_BATCH_TICKS

pytestmark = pytest.mark.slow

HOSTS = {"odroid": "10.47.0.1", "lab1": "10.47.0.2", "lab2": "10.47.0.3"}
PREFIX_LEN = 24
PORT = 7447
SNAPSHOT_PERIOD_S = 0.5
LEASE_MS = 2000  # Zenoh's default lease is 10 s: a 3 s outage would not end a session
OUTAGE_S = 3.0
BLOCK_CLOSE_US = 500_000  # Zenoh's default: 5 s
SILENCE = "80ms"  # `agents agent --silence` default, given explicitly: the test relies on it


# -- the observer (runs inside lab2) ---------------------------------------------------------------
def edge_errors(state: Any, agent: int) -> dict[str, float | None]:
    """|d_ij| against the true contact distance ‖c_i - c_j‖, for each of agent's edges."""
    view = state.views[agent]
    est = view.estimate
    out: dict[str, float | None] = {}
    truth = state.truth_at(est.k) if est is not None else None
    if est is None or truth is None:
        return out
    ci = truth.contacts[state.index[agent]]
    for j, d in est.d.items():
        if j not in state.index:
            continue
        cj = truth.contacts[state.index[j]]
        out[str(j)] = None if d is None else abs(abs(d) - math.hypot(ci[0] - cj[0],
                                                                       ci[1] - cj[1]))
    return out


def observe(endpoint: str, namespace: str, agents: list[int], config_file: str | None,
            secure: str | None) -> None:
    """Print a JSON snapshot of every agent's errors and neighbour health twice a second, and
    of the control messages seen (`ctl`)."""
    from agents.formats.run_state import RunState
    from transport import codec, keys
    from transport.session import open_session, peer_config, secure_client_config

    state = RunState(tuple(agents))
    rejects = codec.RejectCounter("observer")
    config = (secure_client_config(secure, "observer", [endpoint], config_file) if secure
              else peer_config([endpoint], config_file=config_file))
    ctl: list[str] = []
    with open_session(config) as session:
        truth_sub = session.declare_subscriber(keys.truth_key(namespace))
        est_sub = session.declare_subscriber(keys.estimate_wildcard(namespace))
        ctl_sub = session.declare_subscriber(keys.ctl_wildcard(namespace))
        print(json.dumps({"ready": True}), flush=True)
        next_print = time.monotonic()
        while True:
            busy = False
            while (sample := truth_sub.try_recv()) is not None:
                busy = True
                for msg in codec.decode_batch_or_count("truth", sample.payload.to_bytes(),
                                                       rejects):
                    state.on_truth(msg)
            while (sample := est_sub.try_recv()) is not None:
                busy = True
                key = str(sample.key_expr)
                _, agent = keys.parse_key(namespace, key)
                for msg in codec.decode_batch_or_count("estimate", sample.payload.to_bytes(),
                                                       rejects, key):
                    if agent is not None:
                        state.on_estimate(agent, msg)
            while (sample := ctl_sub.try_recv()) is not None:
                ctl.append(f"{sample.key_expr} {sample.payload.to_bytes()[:40]!r}")
            if time.monotonic() >= next_print:
                next_print += SNAPSHOT_PERIOD_S
                print(json.dumps({"t": state.rig_t, "ctl": ctl, "agents": {
                    str(a): {"count": v.count, "errors": state.errors_finite(a),
                             "edges": edge_errors(state, a),
                             "up": {j: n.get("up") for j, n in
                                    v.health.get("neighbours", {}).items()},
                             "received": {j: n.get("received") for j, n in
                                          v.health.get("neighbours", {}).items()},
                             "rejected": v.health.get("rejected")}
                    for a, v in state.views.items()}}), flush=True)
            if not busy:
                time.sleep(0.005)


# -- the intruder (runs inside lab2, or in-process on loopback) -----------------------------------
def _connects(config: Any, wait_s: float = 2.0) -> tuple[bool, Any]:
    """Whether a session with ``config`` reaches a router; the open session when it does."""
    from transport.session import TransportError, open_session, wait_for_router

    try:
        session = open_session(config)
    except TransportError:
        return False, None
    if wait_for_router(session, wait_s):
        return True, session
    session.close()
    return False, None


def try_intrusions(endpoint: str, namespace: str, certs: Path, scratch: Path) -> dict[str, Any]:
    """Try to join a secured run without a valid certificate, then, with agent 3's, to write
    what only others may write. Returns what connected and what was attempted."""
    import zenoh

    from agents.apps.certs import make
    from transport import codec, keys
    from transport.session import peer_config, secure_client_config, tls_settings

    out: dict[str, Any] = {}
    host_port = endpoint.split("/", 1)[1]
    ok, s = _connects(peer_config([f"tcp/{host_port}"]))
    out["plain_tcp"] = ok
    if s is not None:
        s.close()
    no_cert = zenoh.Config()
    for key, value in (("mode", "client"), ("connect/endpoints", [endpoint]),
                       ("transport/link/tls/root_ca_certificate", str(certs / "ca.pem"))):
        no_cert.insert_json5(key, json.dumps(value))
    ok, s = _connects(no_cert)
    out["no_cert"] = ok
    if s is not None:
        s.close()
    other = scratch / "other-ca"
    make(other, 4, (host_port.rsplit(":", 1)[0],), force=True)
    wrong = secure_client_config(other, "agent-3", [endpoint])
    # trusts the real CA (so the router's certificate checks out), presents the other CA's
    wrong.insert_json5("transport/link/tls/root_ca_certificate",
                       json.dumps(tls_settings(certs, "agent-3")["root_ca_certificate"]))
    wrong.insert_json5("connect/timeout_ms", "2000")  # it will not get in: do not wait 10 s
    ok, s = _connects(wrong)
    out["wrong_ca"] = ok
    if s is not None:
        s.close()
    ok, s = _connects(secure_client_config(certs, "agent-3", [endpoint]))
    out["agent3"] = ok
    if s is not None:
        stop = codec.encode("stop", {"v": 1, "reason": "intruder"})
        token = s.liveliness().declare_token(keys.alive_rig_key(namespace))
        for _ in range(20):
            s.put(keys.stop_key(namespace), stop)
            s.put(keys.faults_key(namespace), b"\xffintruder")
            s.put(keys.meas_key(namespace, 1), b"\xffintruder")
            s.put(keys.share_key(namespace, 2), b"\xffintruder")
            time.sleep(0.05)
        time.sleep(0.5)
        token.undeclare()
        s.close()
    return out


# -- the hosts ---------------------------------------------------------------------------------
def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def _netns_usable() -> str | None:
    """Why namespaces cannot be used here, or None."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    probe = f"rospo-probe-{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    except (RuntimeError, OSError) as exc:
        return f"`ip netns add` does not work here: {exc}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


@dataclass
class Hosts:
    """Network namespaces for the hosts, a switch namespace with a bridge, and the processes
    started in them; :meth:`close` removes all of it."""

    tmp: Path
    suffix: str = field(default_factory=lambda: uuid.uuid4().hex[:6])
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    created: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"rospo-{host}-{self.suffix}"

    @property
    def switch(self) -> str:
        return self.ns("switch")

    def create(self) -> None:
        # Interface names are per namespace, so they need no suffix: on the switch side each
        # host's port is named after the host, inside each host the interface is eth0.
        for name in (self.switch, *(self.ns(h) for h in HOSTS)):
            _ip("netns", "add", name)
            self.created.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for host, addr in HOSTS.items():
            _ip("-n", self.switch, "link", "add", host, "type", "veth", "peer", "name", "eth0",
                "netns", self.ns(host))
            _ip("-n", self.switch, "link", "set", host, "master", "br0")
            _ip("-n", self.switch, "link", "set", host, "up")
            _ip("-n", self.ns(host), "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", "eth0")
            _ip("-n", self.ns(host), "link", "set", "eth0", "up")

    def link(self, host: str, up: bool) -> None:
        """The host's cable at the switch: plugged in or pulled."""
        _ip("-n", self.switch, "link", "set", host, "up" if up else "down")

    def start(self, name: str, host: str, *argv: str, stdout: int | None = None
              ) -> subprocess.Popen:
        log = (self.tmp / f"{name}.log").open("w")
        env = {**os.environ, "ROSPO_LOG": "INFO", "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns(host), sys.executable, *argv],
            stdout=stdout if stdout is not None else log, stderr=log, env=env,
            text=True, start_new_session=True)
        self.procs[name] = proc
        return proc

    def run(self, host: str, *argv: str, timeout_s: float = 60.0
            ) -> subprocess.CompletedProcess[str]:
        """Run a command in ``host`` to completion."""
        return subprocess.run(["ip", "netns", "exec", self.ns(host), sys.executable, *argv],
                              capture_output=True, text=True, timeout=timeout_s)

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for proc in self.procs.values():
            try:
                proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(5)
        for name in reversed(self.created):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    why = _netns_usable()
    if why is not None:
        pytest.skip(f"multi-host tests skipped: {why}")
    h = Hosts(tmp_path)
    try:
        h.create()
        yield h
    finally:
        h.close()


class Snapshots:
    """The observer's output, read on a thread: the newest snapshot, and a wait on it."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.latest: dict[str, Any] = {}
        self.ready = threading.Event()
        self.changed = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                snap = json.loads(line)
            except ValueError:
                continue
            if snap.get("ready"):
                self.ready.set()
                continue
            with self.changed:
                self.latest = snap
                self.changed.notify_all()

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float,
                 what: str) -> dict[str, Any]:
        """The first snapshot for which ``predicate`` holds (bounded, generous wait)."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while True:
                if self.latest and predicate(self.latest):
                    return self.latest
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}; "
                                         f"last snapshot: {json.dumps(self.latest)[:1500]}")
                self.changed.wait(left)


def _router_process(*args: str) -> subprocess.Popen:
    """`agents router ...`, returned once it says it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "agents", "router", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "ROSPO_LOG": "INFO"})
    assert proc.stderr is not None
    first = proc.stderr.readline()  # blocks until the router listens or fails
    assert "listening on" in first, first + proc.stderr.read()
    proc.first_line = first  # type: ignore[attr-defined]
    return proc


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=15)
    return proc.returncode, proc.first_line + err  # type: ignore[attr-defined]


def test_router_command_routes_until_sigterm() -> None:
    from transport.session import free_tcp_port, open_session, peer_config, wait_for_router

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = _router_process("--listen", endpoint, "--namespace", "rt")
    try:
        got: list[bytes] = []
        with open_session(peer_config([endpoint])) as a, open_session(peer_config([endpoint])) as b:
            assert wait_for_router(a, 15) and wait_for_router(b, 15)
            sub = b.declare_subscriber("rt/x", lambda sample: got.append(
                sample.payload.to_bytes()))
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                a.put("rt/x", b"hello")
                time.sleep(0.1)
            sub.undeclare()
        assert got and got[0] == b"hello"
    finally:
        code, err = _stop(proc)
    assert code == 0, err
    assert f"listening on {endpoint}" in err and "link joined" in err


def test_router_bad_input_is_one_line(tmp_path: Path) -> None:
    from transport.session import free_tcp_port

    port = free_tcp_port()
    cases = [["--listen", "nonsense"], ["--namespace", "a/*"],
             ["--zenoh-config", str(tmp_path / "missing.json5")],
             ["--secure", str(tmp_path / "no-such-dir"), "--listen", f"tls/localhost:{port}"]]
    if shutil.which("openssl"):
        from agents.apps.certs import make

        make(tmp_path / "certs", 2, ("localhost",))
        cases.append(["--secure", str(tmp_path / "certs"), "--listen", f"tcp/127.0.0.1:{port}"])
    for args in cases:
        done = subprocess.run([sys.executable, "-m", "agents", "router", *args],
                              capture_output=True, text=True, timeout=30)
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.startswith("agents: error: ") and done.stderr.count("\n") == 1, \
            (args, done.stderr)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_secure_router_lets_each_role_write_only_its_own_keys(tmp_path: Path) -> None:
    from agents.apps.certs import make
    from transport import keys
    from transport.session import (
        free_tcp_port,
        open_session,
        secure_client_config,
        wait_for_router,
    )

    certs, ns = tmp_path / "certs", "sec"
    make(certs, 4, ("localhost", "127.0.0.1"))
    endpoint = f"tls/localhost:{free_tcp_port()}"
    proc = _router_process("--listen", endpoint, "--secure", str(certs), "--namespace", ns)
    seen: list[str] = []
    tokens: list[str] = []
    try:
        with open_session(secure_client_config(certs, "observer", [endpoint])) as obs:
            assert wait_for_router(obs, 15)
            watched = [keys.stop_key(ns), keys.faults_key(ns), keys.meas_key(ns, 1),
                       keys.share_key(ns, 2), keys.share_key(ns, 3)]
            subs = [obs.declare_subscriber(k, lambda sm: seen.append(
                f"{sm.key_expr} {sm.payload.to_bytes()!r}")) for k in watched]
            subs.append(obs.liveliness().declare_subscriber(
                keys.alive_wildcard(ns), lambda sm: tokens.append(str(sm.key_expr))))
            time.sleep(0.5)
            result = try_intrusions(endpoint, ns, certs, tmp_path)
            assert result == {"plain_tcp": False, "no_cert": False, "wrong_ca": False,
                              "agent3": True}, result
            assert seen == [] and tokens == [], (seen, tokens)
            # ... while each role's own writes go through (the same router, the same rules).
            for role, key in (("hardware", keys.meas_key(ns, 1)), ("agent-3", keys.share_key(ns, 3)),
                              ("supervisor", keys.stop_key(ns))):
                with open_session(secure_client_config(certs, role, [endpoint])) as s:
                    assert wait_for_router(s, 15)
                    time.sleep(0.3)
                    s.put(key, role.encode())
                    time.sleep(0.3)
            with open_session(secure_client_config(certs, "agent-3", [endpoint])) as s:
                assert wait_for_router(s, 15)
                token = s.liveliness().declare_token(keys.alive_agent_key(ns, 3))
                time.sleep(0.5)
                token.undeclare()
            for sub in subs:
                sub.undeclare()
        assert sorted(seen) == sorted([f"{keys.meas_key(ns, 1)} b'hardware'",
                                       f"{keys.share_key(ns, 3)} b'agent-3'",
                                       f"{keys.stop_key(ns)} b'supervisor'"]), seen
        assert keys.alive_agent_key(ns, 3) in tokens and keys.alive_rig_key(ns) not in tokens
    finally:
        code, err = _stop(proc)
    assert code == 0, err
    assert "as 'agent-3'" in err  # the router's log names who joined, by role


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_secure_split_run_keeps_strangers_and_impostors_out(hosts: Hosts) -> None:
    from agents.apps.certs import make

    ns = f"ms{hosts.suffix}"
    certs = hosts.tmp / "certs"
    make(certs, 4, (HOSTS["odroid"],))
    router_ep = f"tls/{HOSTS['odroid']}:{PORT}"
    secure = ["--namespace", ns, "--secure", str(certs)]
    run = ["-m", "agents"]
    topo = ["--topology", "line4"]
    hosts.start("router", "odroid", *run, "router", "--listen", f"tls/0.0.0.0:{PORT}", *secure)
    hosts.start("hardware", "odroid", *run, "hardware", *topo, *secure, "--connect", router_ep)
    for agent, host in ((1, "odroid"), (2, "odroid"), (3, "lab1"), (4, "lab1")):
        hosts.start(f"agent-{agent}", host, *run, "agent", str(agent), *topo, *secure,
                    "--connect", router_ep)
    observer = hosts.start("observer", "lab2", str(Path(__file__).resolve()), "observe",
                           router_ep, ns, "1,2,3,4", "-", str(certs), stdout=subprocess.PIPE)
    snaps = Snapshots(observer)

    def diagnose() -> str:
        return "; ".join(f"{n}: {hosts.log(n)[-800:]!r}" for n in hosts.procs)

    try:
        assert snaps.ready.wait(30), "observer did not start"
        before = snaps.wait_for(lambda s: s["t"] > 3.0 and all(
            e["count"] > 0 and e["errors"] and e["errors"]["omega"] is not None
            for e in s["agents"].values()), 45, "estimates from every agent over mutual TLS")
        intruder = hosts.run("lab2", str(Path(__file__).resolve()), "intrude", router_ep, ns,
                             str(certs))
        assert intruder.returncode == 0, intruder.stderr[-2000:]
        result = json.loads(intruder.stdout.strip().splitlines()[-1])
        assert result == {"plain_tcp": False, "no_cert": False, "wrong_ca": False,
                          "agent3": True}, result
        after = snaps.wait_for(lambda s: s["t"] > before["t"] + 2.0 and all(
            s["agents"][a]["count"] > before["agents"][a]["count"] for a in s["agents"]), 20,
            "the run going on after the intrusions")
        assert after["ctl"] == [], after["ctl"]  # no stop, no fault change got through
        # The garbage on NS/rig/meas/1 and NS/agent/2/share never reached agents 1 and 3.
        assert all(after["agents"][a]["rejected"] == 0 for a in ("1", "3")), after["agents"]
        assert all(p.poll() is None for p in hosts.procs.values())
        # The supervisor's certificate may change the faults, from a third host.
        changed = hosts.run("lab2", "-m", "agents", "faults", "set", "--reset", *secure,
                            "--connect", router_ep, "--timeout", "20s")
        assert changed.returncode == 0, changed.stderr[-2000:]
        assert all(f"agent {a}: applied" in changed.stderr for a in (1, 2, 3, 4)), changed.stderr
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{diagnose()}") from None


# -- `agents up --run` split over supervisors, `agents watch`, `agents up --secure` ---------------
SPLIT_DURATION = "20s"  # rig time; the ideal targets are met after ~12 s (test above)


def _agents(*args: str) -> list[str]:
    return ["-m", "agents", *args]


def _ideal_moments(record: Path, ns: str, agents: list[int]
                   ) -> tuple[list[float], list[tuple[int, float]], dict[str, Any]]:
    """Replay a recording into the supervisor's RunState (as `agents watch` saw the run): the
    rig times at which every agent's latest estimate had ω, ẑ_i and every edge length within
    the ideal targets at once; (receive time ns, rig time) of the truth, to place wall-clock
    events on rig time; and the last state, for a failure's message."""
    from agents.formats.recording import read_recording
    from agents.formats.run_state import RunState
    from agents.runtime.targets import NOISE_FREE_TARGETS as T
    from transport import keys

    state = RunState(tuple(agents))
    ok: dict[int, bool] = {}
    last: dict[str, Any] = {}
    moments: list[float] = []
    clock: list[tuple[int, float]] = []
    for topic, rx_ns, msg in read_recording(record):
        try:
            kind, agent = keys.parse_key(ns, topic)
        except keys.KeyExprError:
            continue
        if kind == "truth":
            state.on_truth(msg)
            clock.append((rx_ns, msg["t"]))
        elif kind == "estimate" and agent is not None and not msg.get("final"):
            state.on_estimate(agent, msg)
            err = state.errors_finite(agent) or {}
            edges = edge_errors(state, agent)
            last[str(agent)] = {"t": msg["t"], "errors": err, "edges": edges}
            ok[agent] = (all(err.get(q) is not None and err[q] <= T[q] for q in ("omega", "z"))
                         and bool(edges)
                         and all(e is not None and e <= T["z"] for e in edges.values()))
            # every agent's latest estimate within the targets, and recent (a host cut off
            # publishes nothing: its last estimate from before must not count)
            if len(ok) == len(agents) and all(ok.values()) and all(
                    entry["t"] >= msg["t"] - 0.5 for entry in last.values()):
                moments.append(msg["t"])
    return moments, clock, last


def _wait_all(hosts: Hosts, procs: dict[str, subprocess.Popen]) -> None:
    """Every command of a split run ends, with status 0 (each gets 150 s)."""
    for name, proc in procs.items():
        try:
            code = proc.wait(150)
        except subprocess.TimeoutExpired:
            code = None
        assert code == 0, f"{name} ended with {code}: {hosts.log(name)[-3000:]}"


def _check_split_summaries(here: dict[str, Any], there: dict[str, Any],
                           watched: dict[str, Any]) -> None:
    """Each supervisor sums up its own agents; the watcher the whole team; all saw the end."""
    assert sorted(here["agents"]) == ["1", "2"] and here["config"]["run"] == ["hardware", "1",
                                                                               "2"]
    assert sorted(there["agents"]) == ["3", "4"] and there["config"]["run"] == ["3", "4"]
    assert sorted(watched["agents"]) == ["1", "2", "3", "4"]
    for s in (here, there):
        assert s["failed"] == [], s["failed"]
        assert any(stop["reason"] == "duration reached" for stop in s["stops"]), s["stops"]
    assert "duration reached" in watched["stopped"], watched["stopped"]
    assert all(e["restarts"] == 0 for e in (*here["agents"].values(),
                                             *there["agents"].values()))


def test_up_run_bad_input_is_one_line() -> None:
    for args in (["--run", ""], ["--run", "1,,2"], ["--run", "1,9"], ["--run", "2,2"],
                 ["--run", "hardware,HARDWARE"], ["--run", "1", "--listen", "tcp/0.0.0.0:1",
                                                  "--connect", "tcp/127.0.0.1:1"]):
        done = subprocess.run([sys.executable, "-m", "agents", "up", *args],
                              capture_output=True, text=True, timeout=30)
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.startswith("agents: error: --run") and done.stderr.count("\n") == 1, \
            (args, done.stderr)


def test_split_up_over_two_supervisors_and_watch_on_loopback(tmp_path: Path) -> None:
    """`agents up --run hardware,1,2` (the router), `agents up --run 3,4 --connect` and
    `agents watch` on loopback, with the deploy files of deploy/README.md: one run, each
    supervisor its own processes and summary."""
    from transport.session import free_tcp_port

    deploy = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
    lab, odroid = ["--zenoh-config", str(deploy / "split-lab.json5")], \
        ["--zenoh-config", str(deploy / "split-odroid.json5")]

    ns = f"lr{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    common = ["--topology", "line4", "--namespace", ns]
    env = {**os.environ, "ROSPO_LOG": "INFO"}

    def start(name: str, *args: str) -> subprocess.Popen:
        log = (tmp_path / f"{name}.log").open("w")
        return subprocess.Popen([sys.executable, *_agents(*args)], stdout=log, stderr=log,
                                env=env, start_new_session=True)

    procs = {
        # the lab machine's supervisor first: it waits for the router, then for the team
        "there": start("there", "up", "--run", "3,4", "--connect", f"tcp/127.0.0.1:{port}",
                       *common, *lab, "--summary", str(tmp_path / "there.json")),
        "here": start("here", "up", "--run", "hardware,1,2", "--listen",
                      f"tcp/127.0.0.1:{port}", "--duration", "8s", *common, *odroid,
                      "--summary", str(tmp_path / "here.json")),
    }
    procs["watch"] = start("watch", "watch", "--connect", f"tcp/127.0.0.1:{port}", *common,
                           *lab, "--record", str(tmp_path / "run.mcap"),
                           "--summary", str(tmp_path / "watch.json"))
    try:
        for name, proc in procs.items():
            assert proc.wait(120) == 0, f"{name}: " + (tmp_path / f"{name}.log").read_text()[-3000:]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(10)
    read = {n: json.loads((tmp_path / f"{n}.json").read_text()) for n in ("here", "there",
                                                                          "watch")}
    _check_split_summaries(read["here"], read["there"], read["watch"])
    # every agent's estimates reached the watcher (accuracy: the namespace tests, 20 s runs)
    for a, entry in read["watch"]["agents"].items():
        assert entry["error"] and entry["error"]["omega"] is not None, (a, entry)
    # The watcher's recording: every agent's keys and the rig's, and the run's batch.
    from agents.formats.recording import read_config, read_metadata, read_recording

    topics = {topic for topic, _, _ in read_recording(tmp_path / "run.mcap")}
    assert {f"{ns}/rig/meas/1", f"{ns}/rig/truth", f"{ns}/rig/status", f"{ns}/ctl/stop",
            *(f"{ns}/agent/{a}/estimate" for a in (1, 2, 3, 4))} <= topics, topics
    config = read_config(tmp_path / "run.mcap")
    assert config["batch_ticks"] == str(LIVE_BATCH_TICKS), config  # the truth's batches said so
    assert config["recorded_by"] == "agents watch", config
    assert "rospo.summary" in read_metadata(tmp_path / "run.mcap")
    replayed = subprocess.run([sys.executable, *_agents("replay", str(tmp_path / "run.mcap"))],
                              capture_output=True, text=True, timeout=120)
    assert replayed.returncode == 0, replayed.stderr[-2000:]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_secure_up_on_loopback(tmp_path: Path) -> None:
    """`agents up --secure`: the router on tls/ only, every child a TLS client with its role's
    certificate; the run goes as an unsecured one, and a process without a certificate cannot
    join it."""
    from agents.apps.certs import make
    from transport.session import free_tcp_port

    certs = tmp_path / "certs"
    make(certs, 4, ("localhost", "127.0.0.1"))
    ns = f"su{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    summary = tmp_path / "run.json"
    proc = subprocess.Popen(
        [sys.executable, *_agents("up", "--secure", str(certs), "--listen",
                                  f"tls/localhost:{port}", "--namespace", ns, "--duration", "8s",
                                  "--summary", str(summary), "--logs", str(tmp_path / "logs"))],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        from transport.session import open_session, peer_config, wait_for_router

        time.sleep(1.0)
        # plain TCP to the TLS port: never a router
        with open_session(peer_config([f"tcp/127.0.0.1:{port}"])) as stranger:
            assert not wait_for_router(stranger, 2.0)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err[-3000:]
    s = json.loads(summary.read_text())
    assert s["config"]["secure"] is True and s["failed"] == []
    assert any(stop["reason"] == "duration reached" for stop in s["stops"]), s["stops"]
    for a, entry in s["agents"].items():
        assert entry["error"]["omega"] < 0.01, (a, entry["error"])


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_secure_split_up_run_over_namespaces_with_watch_meets_targets(hosts: Hosts) -> None:
    """The same split with the commands an operator types, secured: `agents up --run
    hardware,1,2 --listen` on odroid, `agents up --run 3,4 --connect` on lab1, `agents watch` on
    lab2, all with `--secure` — no hand-started processes and no Zenoh file (what the split
    needs is `--run`'s defaults). The plain tcp split of `agents up --run` is the outage test's."""
    ns = f"mu{hosts.suffix}"
    proto = "tls"
    router_ep = f"{proto}/{HOSTS['odroid']}:{PORT}"
    common = ["--topology", "line4", "--namespace", ns]
    from agents.apps.certs import make

    # the odroid's own children reach its router as tls/localhost: the router's certificate
    # must name both
    make(hosts.tmp / "certs", 4, (HOSTS["odroid"], "localhost"))
    common += ["--secure", str(hosts.tmp / "certs")]
    out = {n: hosts.tmp / f"{n}.json" for n in ("here", "there", "watch")}
    record = hosts.tmp / "run.mcap"
    procs = {
        "here": hosts.start("here", "odroid", *_agents(
            "up", "--run", "hardware,1,2", "--listen", f"{proto}/0.0.0.0:{PORT}",
            "--duration", SPLIT_DURATION, *common, "--summary", str(out["here"]),
            "--logs", str(hosts.tmp / "logs-odroid"))),
        "there": hosts.start("there", "lab1", *_agents(
            "up", "--run", "3,4", "--connect", router_ep, *common,
            "--summary", str(out["there"]), "--logs", str(hosts.tmp / "logs-lab1"))),
        "watch": hosts.start("watch", "lab2", *_agents(
            "watch", "--connect", router_ep, *common, "--record", str(record),
            "--summary", str(out["watch"]))),
    }
    try:
        _wait_all(hosts, procs)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n" + "; ".join(
            f"{n}: {hosts.log(n)[-800:]!r}" for n in procs)) from None
    read = {n: json.loads(p.read_text()) for n, p in out.items()}
    _check_split_summaries(read["here"], read["there"], read["watch"])
    assert read["watch"]["config"]["secure"] is True
    # As the hand-started split's test: after 12 s of rig time, the ideal targets.
    moments, _clock, last = _ideal_moments(record, ns, [1, 2, 3, 4])
    assert any(t >= 12.0 for t in moments), f"never within the ideal targets after 12 s: {last}"
    for a, entry in read["watch"]["agents"].items():
        assert entry["error"]["omega"] < 0.01, (a, entry["error"])  # as test_live_system


def test_split_up_run_survives_a_host_outage(hosts: Hosts) -> None:
    """`agents up --run` on odroid and lab1 with the deploy files (lease 2 s), `agents watch`
    on lab2; lab1's cable pulled for 3 s in the middle of a 30 s run, then `agents faults set`
    from lab2 answered by every agent. From the watcher's recording: agent 2 drops its edge to 3
    during the outage and has it back after; lab1's supervisor rides it out (no failure); the
    run ends within the ideal targets."""
    ns = f"mo{hosts.suffix}"
    router_ep = f"tcp/{HOSTS['odroid']}:{PORT}"
    deploy = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
    common = ["--topology", "line4", "--namespace", ns]
    out = {n: hosts.tmp / f"{n}.json" for n in ("here", "there", "watch")}
    record = hosts.tmp / "run.mcap"
    procs = {
        "here": hosts.start("here", "odroid", *_agents(
            "up", "--run", "hardware,1,2", "--listen", f"tcp/0.0.0.0:{PORT}", "--duration",
            "30s", *common, "--zenoh-config", str(deploy / "split-odroid.json5"),
            "--summary", str(out["here"]))),
        "there": hosts.start("there", "lab1", *_agents(
            "up", "--run", "3,4", "--connect", router_ep, *common,
            "--zenoh-config", str(deploy / "split-lab.json5"), "--summary", str(out["there"]))),
        "watch": hosts.start("watch", "lab2", *_agents(
            "watch", "--connect", router_ep, *common, "--zenoh-config",
            str(deploy / "split-lab.json5"), "--record", str(record),
            "--summary", str(out["watch"]))),
    }
    try:
        # wait (bounded) until the run has ticked for a while, from the watcher's log
        deadline = time.monotonic() + 90
        while max((float(t) for t in re.findall(r"t=(\d+\.\d)s", hosts.log("watch"))),
                  default=0.0) < 8.0:
            assert time.monotonic() < deadline, "the run did not get going"
            assert all(p.poll() is None for p in procs.values()), "a command ended early"
            time.sleep(0.2)
        hosts.link("lab1", up=False)
        down_at = time.time_ns()
        time.sleep(OUTAGE_S)
        hosts.link("lab1", up=True)
        up_at = time.time_ns()
        # A fault change from a third host reaches every agent (each one answers).
        changed = hosts.run("lab2", "-m", "agents", "faults", "set", "--reset", *common,
                            "--connect", router_ep, "--timeout", "20s")
        assert changed.returncode == 0, changed.stderr[-2000:]
        assert all(f"agent {a}: applied" in changed.stderr for a in (1, 2, 3, 4)), changed.stderr
        _wait_all(hosts, procs)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n" + "; ".join(
            f"{n}: {hosts.log(n)[-800:]!r}" for n in procs)) from None
    read = {n: json.loads(p.read_text()) for n, p in out.items()}
    _check_split_summaries(read["here"], read["there"], read["watch"])
    # agent 2's view of its edge to 3, from its health reports as recorded (receive time)
    from agents.formats.recording import read_recording

    seen: list[tuple[int, bool | None]] = []
    for topic, rx_ns, msg in read_recording(record):
        if topic == f"{ns}/agent/2/estimate" and "health" in msg and not msg.get("final"):
            seen.append((rx_ns, msg["health"]["neighbours"].get("3", {}).get("up")))
    during = [up for t, up in seen if down_at + 0.5e9 < t < up_at]
    after = [up for t, up in seen if t > up_at]
    assert False in during, f"agent 2 kept its edge to 3 during the outage: {during}"
    # Back after the outage (at the very end agent 3 may stop first: its edge goes then).
    assert True in after, f"edge 2-3 not back after the outage: {after[:10]}"
    # ... and the ideal targets met again within 10 s of rig time after the link is back.
    moments, clock, last = _ideal_moments(record, ns, [1, 2, 3, 4])
    back_t = next(t for rx, t in clock if rx >= up_at)
    assert any(back_t <= t <= back_t + 10.0 for t in moments), \
        f"not within the ideal targets in the 10 s after rig time {back_t:.2f}: {last}"


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "observe":
        observe(sys.argv[2], sys.argv[3], [int(a) for a in sys.argv[4].split(",")],
                None if sys.argv[5] == "-" else sys.argv[5],
                None if sys.argv[6] == "-" else sys.argv[6])
    elif len(sys.argv) == 5 and sys.argv[1] == "intrude":
        import tempfile

        with tempfile.TemporaryDirectory() as scratch:
            print(json.dumps(try_intrusions(sys.argv[2], sys.argv[3], Path(sys.argv[4]),
                                            Path(scratch))), flush=True)
    else:
        sys.exit("usage: test_multihost.py observe ENDPOINT NAMESPACE 1,2,3,4 ZENOH_CONFIG|- "
                 "SECURE_DIR|-\n       test_multihost.py intrude ENDPOINT NAMESPACE CERTS_DIR")
