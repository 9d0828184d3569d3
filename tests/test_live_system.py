"""The live system with real processes and a real Zenoh router on loopback: `agents up` end to end,
an agent killed mid-run, malformed payloads, Ctrl-C. Each test runs its own router on a free port
and its own namespace."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import msgpack
import pytest

from agents.formats.recording import read_config, read_recording
from transport.session import free_tcp_port, open_session, peer_config

pytestmark = pytest.mark.slow


def start_up(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, str, str, Path]:
    port = free_tcp_port()
    ns = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agents", "up", "--listen", endpoint, "--namespace", ns,
         "--logs", str(logs), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, ns, endpoint, logs


def children_of(ns: str) -> list[int]:
    """Pids of processes whose command line names this run's namespace."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if ns.encode() in cmd and b"agents" in cmd:
            pids.append(int(entry.name))
    return pids


def wait_until_ticking(endpoint: str, ns: str, timeout: float = 60.0) -> None:
    """Block until the rig publishes measurements (every process is then up)."""
    import threading

    seen = threading.Event()
    with open_session(peer_config(connect=[endpoint])) as s:
        sub = s.declare_subscriber(f"{ns}/rig/meas/1", lambda _sample: seen.set())
        ok = seen.wait(timeout)
        sub.undeclare()
    assert ok, "the rig never started ticking"


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_up_end_to_end_and_replay_of_the_recording(tmp_path: Path) -> None:
    summary, record = tmp_path / "run.json", tmp_path / "run.mcap"
    proc, ns, _, _logs = start_up(tmp_path, "--duration", "10s", "--summary", str(summary),
                                 "--record", str(record))
    _out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    s = json.loads(summary.read_text())
    assert set(s["agents"]) == {"1", "2", "3", "4"}
    assert any(stop["reason"] == "duration reached" for stop in s["stops"])
    assert isinstance(s["overloaded"], list)  # names the processes that did not keep up
    for a, entry in s["agents"].items():
        assert entry["error"]["omega"] < 0.01, (a, entry["error"])
        peak = entry["error_max_last_5s"]  # the last tick is inside the window
        # None: not estimated at every tick of the window (J and m start late in a 10 s run)
        assert all(peak[q] is None or peak[q] >= v
                   for q, v in entry["error"].items() if v is not None), peak
        assert peak["omega"] < 0.01, (a, peak)
        assert entry["restarts"] == 0 and entry["latency_ms"]["p99"] is not None
    assert set(s["links"]) == {"1->2", "2->1", "2->3", "3->2", "3->4", "4->3"}
    # One share per batch of ticks on every link, 10 s at 500 Hz
    per_batch = s["ticks"] / s["config"]["batch_ticks"]
    assert s["ticks"] > 4000 and all(link["sent"] > 0.8 * per_batch for link in s["links"].values())
    assert not children_of(ns)

    # The recording: every key, the configuration in the metadata; replay it offline.
    topics = {topic for topic, _, _ in read_recording(record)}
    assert {f"{ns}/rig/meas/1", f"{ns}/rig/truth", f"{ns}/agent/3/share",
            f"{ns}/agent/4/estimate", f"{ns}/rig/status"} <= topics
    assert read_config(record)["topology"] == "line4"
    live = {}
    # Live equals offline exactly while every agent's steps all had their neighbours' previous
    # shares in time (the runtime's wait; tests/test_runtime.py shows it deterministically).
    # On a loaded host some waits run out: from then on the two only agree within the targets.
    clean_until = None
    for topic, _, msg in read_recording(record):
        if not topic.endswith("/estimate") or msg.get("final"):
            continue
        health = msg.get("health")
        if health and (health["waits_expired"] or health["missed_ticks"]) and clean_until is None:
            clean_until = msg["k"] - 100  # its last clean report was ≤ 0.2 s before
        if topic == f"{ns}/agent/2/estimate" and msg.get("omega") is not None:
            live[msg["k"]] = msg
    est = tmp_path / "offline.csv"
    done = subprocess.run([sys.executable, "-m", "agents", "replay", str(record), "--out",
                           str(est)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rows = [line.split(",") for line in est.read_text().splitlines()[1:]]
    offline = {round(float(r[0]) * 500): r for r in rows if r[1] == "2" and r[2]}
    common = sorted(set(live) & set(offline))
    assert len(common) > 500  # estimates go out at 100 Hz
    clean = [k for k in common if clean_until is None or k < clean_until]
    if clean:
        assert all(live[k]["omega"] == float(offline[k][2]) for k in clean), "live != offline"
    worst = max(abs(live[k]["omega"] - float(offline[k][2])) for k in common[-500:])
    assert worst < 0.01  # after late steps: within the ideal ω target of the window above


def _pid_of_agent(ns: str, agent: str) -> int:
    for pid in children_of(ns):
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if b"agent" in cmd and agent.encode() in cmd[cmd.index(b"agent") + 1:][:1]:
            return pid
    raise AssertionError(f"agent {agent} not running")


def test_killed_agent_is_dropped_by_neighbours_and_restarted(tmp_path: Path) -> None:
    summary = tmp_path / "run.json"
    proc, ns, endpoint, logs = start_up(tmp_path, "--duration", "14s", "--summary", str(summary))
    wait_until_ticking(endpoint, ns)
    time.sleep(4)
    victim = _pid_of_agent(ns, "2")
    os.kill(victim, signal.SIGKILL)
    _out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    s = json.loads(summary.read_text())
    assert s["agents"]["2"]["restarts"] == 1
    assert any(stop["process"] == "agent 2" and "SIGKILL" in stop["reason"]
               for stop in s["stops"])
    for neighbour in ("1", "3"):
        text = (logs / f"agent-{neighbour}.log").read_text()
        assert "edge to 2 dropped" in text and "edge to 2 restored" in text
    assert not children_of(ns)


def test_malformed_payloads_are_counted_and_nobody_crashes(tmp_path: Path) -> None:
    summary = tmp_path / "run.json"
    proc, ns, endpoint, _logs = start_up(tmp_path, "--duration", "10s", "--summary", str(summary))
    wait_until_ticking(endpoint, ns)
    garbage = [b"\xff\x00garbage", msgpack.packb({"v": 1, "k": "x"}),
               msgpack.packb({"v": 1, "k": 5, "t": float("nan"), "f": [0, 0], "vel": [0, 0]}),
               msgpack.packb([1, 2, 3]), b""]
    with open_session(peer_config(connect=[endpoint])) as s:
        time.sleep(1.0)
        for payload in garbage * 5:
            s.put(f"{ns}/agent/1/share", payload)
            s.put(f"{ns}/rig/meas/2", payload)
            time.sleep(0.01)
        time.sleep(0.5)
    _out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    sm = json.loads(summary.read_text())
    assert sm["agents"]["2"]["rejected"] >= 40  # 25 on its measurement key, 25 from "agent 1"
    assert all(entry["restarts"] == 0 for entry in sm["agents"].values())
    assert sm["agents"]["2"]["error"]["omega"] < 0.01


def test_ctrl_c_stops_everything_and_leaves_a_readable_recording(tmp_path: Path) -> None:
    record = tmp_path / "run.mcap"
    proc, ns, endpoint, _logs = start_up(tmp_path, "--duration", "0", "--record", str(record))
    wait_until_ticking(endpoint, ns)
    time.sleep(2)
    assert len([p for p in children_of(ns) if p != proc.pid]) == 5  # the rig and 4 agents
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=5)  # the bound: everything gone within 5 s
    assert not children_of(ns)
    messages = list(read_recording(record))
    assert len(messages) > 1000
    assert any(topic.endswith("/ctl/stop") for topic, _, _ in messages)


def test_live_fault_statistics_agree_with_offline_and_faults_change_live(tmp_path: Path) -> None:
    summary, record = tmp_path / "run.json", tmp_path / "run.mcap"
    # 14 s: both changes below, each a fresh process waiting for four acks, must reach the run
    # while it lasts, on a machine twice as slow beside a busy loop (8 s was not always enough).
    proc, ns, endpoint, _ = start_up(tmp_path, "--duration", "14s", "--summary", str(summary),
                                     "--record", str(record), "--drop", "0.2", "--delay", "6ms",
                                     "--jitter", "2ms", "--seed", "5")
    wait_until_ticking(endpoint, ns)
    time.sleep(1.0)
    changed = subprocess.run(
        [sys.executable, "-m", "agents", "faults", "set", "--link", "3->4", "--drop", "1",
         "--namespace", ns, "--connect", endpoint], capture_output=True, text=True, timeout=60)
    assert changed.returncode == 0, changed.stderr
    applied = re.findall(r"agent (\d): applied from rig time t = ([\d.]+) s", changed.stderr)
    assert sorted(a for a, _ in applied) == ["1", "2", "3", "4"], changed.stderr
    assert all(0.5 < float(t) < 14.0 for _, t in applied)
    # A change the running topology has no link for: every agent refuses it, and says why.
    refused = subprocess.run(
        [sys.executable, "-m", "agents", "faults", "set", "--link", "1-4", "--drop", "1",
         "--namespace", ns, "--connect", endpoint], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 1, refused.stderr
    assert refused.stderr.count("refused") == 4, refused.stderr
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    live = json.loads(summary.read_text())["links"]
    assert live["3->4"]["dropped"] > live["4->3"]["dropped"] + 500  # cut from ~t=2 s on
    assert any(topic.endswith("/ctl/faults") for topic, _, _ in read_recording(record))

    # The same faults offline on the recorded measurements: the same realised statistics on the
    # links the live change did not touch (same seed, same messages, judged on rig time).
    offline_summary = tmp_path / "offline.json"
    done = subprocess.run(
        [sys.executable, "-m", "agents", "replay", str(record), "--drop", "0.2", "--delay",
         "6ms", "--jitter", "2ms", "--seed", "5", "--summary", str(offline_summary)],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    offline = json.loads(offline_summary.read_text())["links"]
    for link in ("1->2", "2->1", "2->3", "3->2", "4->3"):
        a, b = live[link], offline[link]
        if abs(a["sent"] - b["sent"]) <= 3:  # every message judged live: the very same fates
            assert abs(a["dropped"] - b["dropped"]) <= 3, (link, a, b)
        else:  # a loaded host lost or had not yet read some: the same fault process, fewer draws
            assert 0.9 * b["sent"] <= a["sent"] < b["sent"], (link, a, b)
            assert abs(a["dropped"] / a["sent"] - b["dropped"] / b["sent"]) < 0.03, (link, a, b)
        assert live[link]["delay_ms"]["p50"] == pytest.approx(offline[link]["delay_ms"]["p50"],
                                                             rel=0.02)
