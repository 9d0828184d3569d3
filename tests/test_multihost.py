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

The namespace tests are skipped unless root with `ip netns` working. No netem on this kernel:
the outage is a link taken down (`ip link set ... down`), which is what a pulled cable or a
Wi-Fi drop looks like to TCP; delays and loss would use the project's own fault model
(`--delay`, `--drop`). docs/multi-host.md describes what the tests found.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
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
    truth = state.truths.get(est.k) if est is not None else None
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
                msg = codec.decode_or_count("estimate", sample.payload.to_bytes(), rejects, key)
                _, agent = keys.parse_key(namespace, key)
                if msg is not None and agent is not None:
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


def within_targets(snap: dict[str, Any], after_t: float) -> bool:
    """ω, ẑ_i and every edge length of every agent within the noise-free (ideal) targets."""
    from agents.runtime.targets import NOISE_FREE_TARGETS as T

    if snap["t"] < after_t:
        return False
    for entry in snap["agents"].values():
        err = entry["errors"] or {}
        if err.get("omega") is None or err["omega"] > T["omega"]:
            return False
        if err.get("z") is None or err["z"] > T["z"]:
            return False
        edges = entry["edges"]
        if not edges or any(e is None or e > T["z"] for e in edges.values()):
            return False
    return True


def log_lines(text: str, needle: str) -> list[tuple[float, str]]:
    """(epoch seconds, line) of the log lines containing ``needle``; the log's clock is local
    time of day (`agents` logs HH:MM:SS.mmm), read as today's."""
    today = datetime.datetime.now().replace(hour=0, minute=0, second=0, microsecond=0)
    out = []
    for line in text.splitlines():
        if needle not in line:
            continue
        try:
            clock = datetime.datetime.strptime(line.split(" ", 1)[0], "%H:%M:%S.%f")
        except ValueError:
            continue
        at = today.replace(hour=clock.hour, minute=clock.minute, second=clock.second,
                           microsecond=clock.microsecond)
        out.append((at.timestamp(), line))
    return out


def edge_up(snap: dict[str, Any], agent: int, neighbour: int) -> bool | None:
    return snap["agents"][str(agent)]["up"].get(str(neighbour))


# -- on loopback: the router command, and the secured router's rules (run everywhere) -------------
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


def test_split_line4_run_over_three_hosts_meets_targets_and_survives_an_outage(
        hosts: Hosts) -> None:
    ns = f"mh{hosts.suffix}"
    router_ep = f"tcp/{HOSTS['odroid']}:{PORT}"
    # One Zenoh file for every process: clients of the router (as in a secure run: no direct
    # peer links, whose blocked queues stalled the rig for Zenoh's 5 s `wait_before_close`
    # when lab1 went away), a 2 s lease (so an outage ends the sessions and liveliness tokens
    # go) and quick reconnection afterwards. The router takes the same file, its mode forced to
    # router by `agents router`.
    zcfg = hosts.tmp / "zenoh.json5"
    zcfg.write_text(json.dumps({
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {
            "lease": LEASE_MS, "keep_alive": 4,
            # The project publishes with CongestionControl.BLOCK: the router blocks on the
            # queue to a host that went away until it closes that link, by default after 5 s,
            # and meanwhile forwards nothing for anyone (the whole team stalled for 5 s).
            "queue": {"congestion_control": {"block": {"wait_before_close": BLOCK_CLOSE_US}}},
        }}},
        "connect": {"timeout_ms": 15000,  # a client's open() fails at once without the router
                    "retry": {"period_init_ms": 250, "period_max_ms": 500,
                              "period_increase_factor": 1.5}},
    }))
    common = ["--namespace", ns, "--zenoh-config", str(zcfg)]
    run = ["-m", "agents"]
    topo = ["--topology", "line4"]
    hosts.start("router", "odroid", *run, "router", "--listen", f"tcp/0.0.0.0:{PORT}", *common)
    hosts.start("hardware", "odroid", *run, "hardware", *topo, *common, "--connect", router_ep)
    for agent, host in ((1, "odroid"), (2, "odroid"), (3, "lab1"), (4, "lab1")):
        hosts.start(f"agent-{agent}", host, *run, "agent", str(agent), *topo, *common,
                    "--connect", router_ep, "--silence", SILENCE)
    observer = hosts.start("observer", "lab2", str(Path(__file__).resolve()), "observe",
                           router_ep, ns, "1,2,3,4", str(zcfg), "-", stdout=subprocess.PIPE)
    snaps = Snapshots(observer)

    def diagnose() -> str:
        dead = {n: p.returncode for n, p in hosts.procs.items() if p.poll() is not None}
        return f"exited: {dead}; logs: " + "; ".join(
            f"{n}: {hosts.log(n)[-600:]!r}" for n in dead)

    try:
        assert snaps.ready.wait(30), "observer did not start"
        # 1. Every agent publishes; the rig ticks; after 12 s of rig time, ideal targets.
        snaps.wait_for(lambda s: all(e["count"] > 0 for e in s["agents"].values()), 45,
                       "estimates from every agent")
        converged = snaps.wait_for(lambda s: within_targets(s, 12.0), 30,
                                   "ω, ẑ_i and the edge lengths within the ideal targets")
        assert all(edge_up(converged, a, b) for a, b in ((2, 3), (3, 2)))

        # 2. lab1's cable pulled for 3 s. Agent 2 keeps receiving the rig's measurements, so it
        # drops its edge to 3 on silence, and the edge stays down for the whole outage;
        # agent 3 gets nothing at all and drops its edge to 2 when its session's lease runs
        # out (agent 2's liveliness token goes). Both restore it once the link is back.
        received_before = converged["agents"]["2"]["received"]
        hosts.link("lab1", up=False)
        down_at = time.time()
        snaps.wait_for(lambda s: edge_up(s, 2, 3) is False, 5, "agent 2 dropping its edge to 3")
        seen_during: list[bool | None] = []
        while time.time() < down_at + OUTAGE_S:
            with snaps.changed:
                snaps.changed.wait(0.5)
                seen_during.append(edge_up(snaps.latest, 2, 3))
        hosts.link("lab1", up=True)
        up_at = time.time()
        assert True not in seen_during[1:], f"edge 2-3 up at agent 2 during the outage: " \
            f"{seen_during}"
        back = snaps.wait_for(lambda s: edge_up(s, 2, 3) is True and edge_up(s, 3, 2) is True
                              and s["agents"]["3"]["count"] > converged["agents"]["3"]["count"],
                              20, "the edge 2-3 restored at both ends")
        assert back["agents"]["2"]["received"]["3"] > received_before["3"]
        # Agent 3's reports could not leave lab1 during the outage: its log says what it did.
        log3 = log_lines(hosts.log("agent-3"), "agent 3: edge to 2 ")
        dropped = [t for t, text in log3 if "dropped" in text and down_at <= t <= up_at + 1.0]
        assert dropped, f"agent 3 never dropped its edge to 2 during the outage: {log3[-10:]}"
        assert any("restored" in text and t > dropped[0] for t, text in log3), log3[-10:]
        # ... and the team meets the targets again within 10 s of rig time.
        snaps.wait_for(lambda s: within_targets(s, back["t"]), 20,
                       "the targets met again after the outage")
        # 3. A fault change from a third host reaches every agent (each one answers).
        changed = hosts.run("lab2", "-m", "agents", "faults", "set", "--reset", *common,
                            "--connect", router_ep, "--timeout", "20s")
        assert changed.returncode == 0, changed.stderr[-2000:]
        assert all(f"agent {a}: applied" in changed.stderr for a in (1, 2, 3, 4)), changed.stderr
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{diagnose()}") from None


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
