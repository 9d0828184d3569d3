"""MCAP recordings (agents.formats.recording): write, read back, metadata, schemas, killed writers."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from agents.formats import recording
from agents.formats.recording import Recorder, read_metadata, read_recording, record_from_zenoh
from transport import codec, keys
from transport.bridge import Publisher, declare_alive
from transport.session import (
    free_tcp_port,
    open_session,
    peer_config,
    router_config,
    tcp_endpoint,
    wait_for_router,
)

NS = "test-rec"
TIMEOUT_S = 15.0


def run_messages(n_ticks: int = 30) -> list[tuple[str, str, dict, int]]:
    """(topic, kind, message, log_time_ns) of a small run: every kind, several agents."""
    out = []
    t0 = 1_700_000_000_000_000_000
    for k in range(n_ticks):
        for i in (1, 2):
            for kind, key in (("meas", keys.meas_key(NS, i)), ("share", keys.share_key(NS, i)),
                              ("estimate", keys.estimate_key(NS, i))):
                msg = codec.example(kind)
                msg["k"], msg["t"] = k, k * 0.002
                out.append((key, kind, msg, t0 + k * 2_000_000 + i))
        if k % 10 == 0:
            for kind, key in (("truth", keys.truth_key(NS)), ("status", keys.status_key(NS)),
                              ("command", keys.command_key(NS, 1))):
                msg = codec.example(kind)
                msg["k"], msg["t"] = k, k * 0.002
                out.append((key, kind, msg, t0 + k * 2_000_000 + 5))
    out.append((keys.faults_key(NS), "faults", codec.example("faults"), t0 + 10**9))
    out.append((keys.stop_key(NS), "stop", codec.example("stop"), t0 + 2 * 10**9))
    return out


CONFIG = {"topology": "line4", "rate_hz": 500, "seed": 1, "faults": {"drop": 0.1}, "rig": "sim"}


def write_run(path: Path, summary: dict | None = None, **kwargs) -> list[tuple[str, int, dict]]:
    expected = []
    with Recorder(path, CONFIG, **kwargs) as rec:
        for topic, kind, msg, log_time in run_messages():
            assert rec.write(topic, kind, msg, log_time)
            expected.append((topic, log_time, msg))
        rec.write_alive(keys.alive_agent_key(NS, 2), False, expected[-1][1] + 1)
        expected.append((keys.alive_agent_key(NS, 2), expected[-1][1] + 1, {"alive": False}))
        rec.write_rejected("test-rec/rig/meas/9", "meas: bad msgpack", b"\xc1\x00", 42)
        expected.append((recording.REJECTED_TOPIC, 42, {
            "key": "test-rec/rig/meas/9", "reason": "meas: bad msgpack", "size": 2,
            "payload_hex": "c100"}))
        if summary is not None:
            rec.close(summary)
    return expected


def test_write_and_read_back_every_message_in_order(tmp_path):
    path = tmp_path / "run.mcap"
    expected = write_run(path)
    assert list(read_recording(path)) == expected


def test_config_and_summary_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    summary = {"ticks": 30, "agents": {"1": {"rejected": 0}}}
    write_run(path, summary=summary)
    meta = read_metadata(path)
    config = meta[recording.CONFIG_METADATA]
    assert config["topology"] == "line4" and config["rig"] == "sim"
    assert json.loads(config["rate_hz"]) == 500  # non-strings are stored as JSON text
    assert json.loads(config["faults"]) == {"drop": 0.1}
    versions = json.loads(config["versions"])
    assert set(versions) >= {"rospo-agents", "eclipse-zenoh", "mcap", "python"}
    assert {k: json.loads(v) for k, v in meta[recording.SUMMARY_METADATA].items()} == summary
    assert recording.read_config(path) == config


def test_no_summary_when_the_run_does_not_end_cleanly(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError), Recorder(path, CONFIG) as rec:
        rec.write(keys.stop_key(NS), "stop", codec.example("stop"), 1)
        raise RuntimeError("the run crashed")
    assert set(read_metadata(path)) == {recording.CONFIG_METADATA}
    assert [m for _, _, m in read_recording(path)] == [codec.example("stop")]


def _validates(schema: dict, value) -> bool:
    """The subset of JSON Schema our schemas use (type, const, minimum, items, min/maxItems,
    properties, required, additionalProperties, anyOf)."""
    if "anyOf" in schema and not any(_validates(s, value) for s in schema["anyOf"]):
        return False
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
        ok = any(
            (t == "integer" and type(value) is int)
            or (t == "number" and type(value) in (int, float))
            or (t in py and type(value) is py[t])
            for t in types
        )
        if not ok:
            return False
    if "const" in schema and value != schema["const"]:
        return False
    if "minimum" in schema and isinstance(value, (int, float)) and value < schema["minimum"]:
        return False
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", 1e9):
            return False
        if "items" in schema and not all(_validates(schema["items"], v) for v in value):
            return False
    if isinstance(value, dict):
        if any(name not in value for name in schema.get("required", [])):
            return False
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for name, v in value.items():
            if name in props:
                if not _validates(props[name], v):
                    return False
            elif extra is False or (isinstance(extra, dict) and not _validates(extra, v)):
                return False
    return True


def test_foxglove_can_open_it_channels_are_json_with_json_schemas(tmp_path):
    path = tmp_path / "run.mcap"
    write_run(path, summary={"ticks": 30})
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # a cleanly closed file has the index Foxglove seeks with
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert keys.estimate_key(NS, 2) in topics and recording.REJECTED_TOPIC in topics
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert schema.name == f"rospo.{channel.metadata['kind']}"
        checked = 0
        for schema, channel, message in reader.iter_messages():
            body = json.loads(message.data)
            assert _validates(json.loads(schema.data), body), (channel.topic, body)
            if "t" in body:
                assert message.publish_time == round(body["t"] * 1e9)
                assert message.sequence == body.get("k", 0)
            checked += 1
        assert checked == len(run_messages()) + 2
        counts = summary.statistics.channel_message_counts
        meas_1 = next(c.id for c in summary.channels.values() if c.topic == keys.meas_key(NS, 1))
        assert counts[meas_1] == 30


@pytest.mark.parametrize("kind", sorted(codec.KINDS))
def test_json_schemas_accept_examples_and_refuse_broken_ones(kind):
    schema = codec.json_schema(kind)
    msg = codec.example(kind)
    assert _validates(schema, msg)
    for name, spec in codec.SCHEMAS[kind].items():
        broken = dict(msg)
        if spec.required:
            del broken[name]
            assert not _validates(schema, broken), name
        broken[name] = "not-a-value" if spec.type != "str" else 3
        assert not _validates(schema, broken), name


def test_a_truncated_file_reads_back_a_prefix_at_every_cut(tmp_path):
    path = tmp_path / "run.mcap"
    expected = write_run(path, flush_every=7)  # many small chunks
    data = path.read_bytes()
    with Recorder(tmp_path / "empty.mcap", CONFIG) as empty:
        # Header and config metadata are on disk as soon as the recorder exists.
        metadata_end = (tmp_path / "empty.mcap").stat().st_size
        assert empty.flushed == 0
    cut_path = tmp_path / "cut.mcap"
    lengths = set()
    for cut in [0, 3, 8, 9, 30, *range(60, len(data), len(data) // 150), len(data) - 1]:
        cut_path.write_bytes(data[:cut])
        got = list(read_recording(cut_path))
        assert got == expected[: len(got)], cut
        lengths.add(len(got))
        assert (recording.CONFIG_METADATA in read_metadata(cut_path)) == (cut >= metadata_end)
    assert len(lengths) > 10  # the cuts really fell inside and between many chunks
    assert max(lengths) >= len(expected) - 7


def test_an_impossible_path_gives_one_clear_error(tmp_path):
    with pytest.raises(recording.RecordingError, match=r"cannot create recording .*missing"):
        Recorder(tmp_path / "missing" / "run.mcap", CONFIG)


def test_a_file_that_is_not_mcap_is_refused_clearly(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("these are not the bytes you are looking for")
    with pytest.raises(recording.RecordingError, match="is not an MCAP file"):
        list(read_recording(path))
    with pytest.raises(recording.RecordingError, match="is not an MCAP file"):
        read_metadata(path)


def test_messages_that_cannot_be_json_are_counted_not_raised(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, CONFIG) as rec:
        odd = codec.example("meas")
        odd["raw"] = b"\x00\x01"  # an unknown extra of a future sender, not JSON-able
        assert rec.write(keys.meas_key(NS, 1), "meas", odd, 1) is False
        odd["raw"] = {"nested": object()}
        assert rec.write(keys.meas_key(NS, 1), "meas", odd, 2) is False
        assert rec.write(keys.meas_key(NS, 1), "meas", codec.example("meas"), 3) is True
    assert rec.rejects.as_dict() == {"meas: not JSON-serialisable": 2}
    assert [(t, m) for _, t, m in read_recording(path)] == [(3, codec.example("meas"))]
    assert rec.write(keys.meas_key(NS, 1), "meas", codec.example("meas"), 4) is False


def test_flush_policy_by_time_and_by_count(tmp_path):
    now = [100.0]
    path = tmp_path / "flush.mcap"
    rec = Recorder(path, CONFIG, flush_interval_s=0.5, flush_every=5, clock=lambda: now[0])
    msgs = [m for _, _, m, _ in run_messages()][:12]
    for k, msg in enumerate(msgs[:3]):
        rec.write(keys.meas_key(NS, 1), "meas", msg, k)
    assert (rec.written, rec.flushed) == (3, 0)
    assert list(read_recording(path)) == []  # still in the open chunk
    rec.flush_if_due()
    assert rec.flushed == 0  # not due yet
    now[0] += 0.5
    rec.flush_if_due()  # what the recorder's timer calls in quiet periods
    assert rec.flushed == 3
    assert [m for _, _, m in read_recording(path)] == msgs[:3]  # readable while open
    for k, msg in enumerate(msgs[3:8], start=3):
        rec.write(keys.meas_key(NS, 1), "meas", msg, k)
    assert rec.flushed == 8  # the fifth message since the last flush flushed
    rec.write(keys.meas_key(NS, 1), "meas", msgs[8], 8)
    now[0] += 0.6
    rec.write(keys.meas_key(NS, 1), "meas", msgs[9], 9)  # due by time on write
    assert rec.flushed == 10
    rec.close()
    assert [m for _, _, m in read_recording(path)] == msgs[:10]


KILLED_WRITER = """
import sys, time
from agents.formats.recording import Recorder
from transport import codec
rec = Recorder(sys.argv[1], {"run": "killed"}, flush_interval_s=0.05, flush_every=10**9)
last = -1
k = 0
while True:
    msg = codec.example("meas")
    msg["k"] = k
    rec.write("rospo/rig/meas/1", "meas", msg, 1_000_000 + k)
    k += 1
    if rec.flushed != last:
        last = rec.flushed
        print(last, flush=True)
    time.sleep(0.0005)
"""


def test_a_writer_killed_with_sigkill_leaves_every_flushed_message_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    flushed = 0
    flushes = 0
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while flushed < 300 or flushes < 4:
            assert time.monotonic() < deadline, "the child did not flush in time"
            line = child.stdout.readline()
            assert line, "the child died"
            flushed = int(line)
            flushes += 1
        child.send_signal(signal.SIGKILL)
        child.wait(TIMEOUT_S)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    got = list(read_recording(path))
    assert len(got) >= flushed
    for k, (topic, log_time, msg) in enumerate(got):
        assert topic == "rospo/rig/meas/1" and log_time == 1_000_000 + k and msg["k"] == k
    assert read_metadata(path)[recording.CONFIG_METADATA]["run"] == "killed"


async def test_record_from_zenoh(tmp_path):
    path = tmp_path / "live.mcap"
    endpoint = tcp_endpoint(free_tcp_port())
    with (
        open_session(router_config([endpoint])) as router,
        open_session(peer_config([endpoint])) as peer,
    ):
        assert wait_for_router(peer, TIMEOUT_S)
        rec = record_from_zenoh(router, NS, path, {"topology": "line4"}, flush_interval_s=0.05)
        token = declare_alive(peer, keys.alive_agent_key(NS, 1))
        meas = Publisher(peer, keys.meas_key(NS, 1), "meas")
        deadline = time.monotonic() + TIMEOUT_S
        while not meas.matched:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.005)
        for k in range(20):
            msg = codec.example("meas")
            msg["k"] = k
            meas.put(msg)
        peer.put(keys.estimate_key(NS, 1), b"\xc1garbage")
        peer.put(f"{NS}/agent/1/diary", codec.encode("stop", {"reason": "x"}))
        peer.put(keys.stop_key(NS), codec.encode("stop", {"reason": "done"}))
        while rec.recorder.written < 24:  # 20 meas, 2 rejected, 1 stop, 1 alive
            assert time.monotonic() < deadline, rec.recorder.written
            await asyncio.sleep(0.005)
        while rec.recorder.flushed < rec.recorder.written:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.01)
        # While the run goes on, a reader already sees everything (the idle timer flushed).
        assert len(list(read_recording(path))) == 24
        rec.close(summary={"ticks": 20})
        token.undeclare()
        meas.close()
    got = list(read_recording(path))
    by_topic: dict[str, list[dict]] = {}
    for topic, _, msg in got:
        by_topic.setdefault(topic, []).append(msg)
    assert [m["k"] for m in by_topic[keys.meas_key(NS, 1)]] == list(range(20))
    assert by_topic[keys.stop_key(NS)] == [{"v": 1, "reason": "done"}]
    assert by_topic[keys.alive_agent_key(NS, 1)] == [{"alive": True}]
    rejected = {(r["key"], r["reason"]) for r in by_topic[recording.REJECTED_TOPIC]}
    assert rejected == {
        (keys.estimate_key(NS, 1), "estimate: bad msgpack"),
        (f"{NS}/agent/1/diary", "unknown key"),
    }
    assert rec.rejects.as_dict() == {"estimate: bad msgpack": 1, "unknown key": 1}
    assert rec.dropped == {}
    meta = read_metadata(path)
    assert meta[recording.CONFIG_METADATA]["topology"] == "line4"
    assert meta[recording.SUMMARY_METADATA] == {"ticks": "20"}


def test_a_non_finite_extra_is_stored_as_null(tmp_path):
    """JSON has no NaN: a future sender's unknown extra that is not finite is kept as null (the
    validated fields are finite by the codec's rules)."""
    path = tmp_path / "run.mcap"
    with Recorder(path, CONFIG) as rec:
        odd = codec.example("meas")
        odd["raw"] = float("nan")
        assert rec.write(keys.meas_key(NS, 1), "meas", odd, 1) is True
    [(_, _, msg)] = list(read_recording(path))
    assert msg == {**codec.example("meas"), "raw": None}
