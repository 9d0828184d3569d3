"""Key expressions (transport.keys) and the validated msgpack codec (transport.codec)."""

from __future__ import annotations

import logging
import math
import random

import msgpack
import numpy as np
import pytest
import zenoh

from transport import codec, keys
from transport.codec import MessageError

# --- keys ----------------------------------------------------------------------------------------

BUILDERS_WITH_ID = [
    (keys.meas_key, "rig/meas/{i}", "meas"),
    (keys.share_key, "agent/{i}/share", "share"),
    (keys.estimate_key, "agent/{i}/estimate", "estimate"),
    (keys.command_key, "agent/{i}/command", "command"),
    (keys.faults_ack_key, "agent/{i}/faults_ack", "faults_ack"),
    (keys.desired_key, "agent/{i}/desired", "desired"),
    (keys.load_key, "agent/{i}/load", "load"),
    (keys.alive_agent_key, "alive/agent/{i}", "alive_agent"),
]
BUILDERS_NO_ID = [
    (keys.truth_key, "rig/truth", "truth"),
    (keys.status_key, "rig/status", "status"),
    (keys.faults_key, "ctl/faults", "faults"),
    (keys.stop_key, "ctl/stop", "stop"),
    (keys.alive_rig_key, "alive/rig", "alive_rig"),
]


@pytest.mark.parametrize("ns", ["rospo", "lab/run-7"])
@pytest.mark.parametrize(("builder", "suffix", "kind"), BUILDERS_WITH_ID)
def test_keys_with_agent_id_build_and_parse_back(ns, builder, suffix, kind):
    for i in (1, 4, 12):
        key = builder(ns, i)
        assert key == f"{ns}/{suffix.format(i=i)}"
        assert keys.parse_key(ns, key) == (kind, i)


@pytest.mark.parametrize("ns", ["rospo", "lab/run-7"])
@pytest.mark.parametrize(("builder", "suffix", "kind"), BUILDERS_NO_ID)
def test_keys_without_agent_id_build_and_parse_back(ns, builder, suffix, kind):
    key = builder(ns)
    assert key == f"{ns}/{suffix}"
    assert keys.parse_key(ns, key) == (kind, None)


def test_every_payload_kind_has_a_schema_and_every_key_kind_is_known():
    assert keys.PAYLOAD_KINDS == codec.KINDS
    parsed = {b[2] for b in BUILDERS_WITH_ID + BUILDERS_NO_ID}
    assert parsed == keys.PAYLOAD_KINDS | keys.LIVELINESS_KINDS


@pytest.mark.parametrize(
    ("ns", "needle"),
    [
        ("", "non-empty"),
        ("ros*po", "'*'"),
        ("ros$po", "'$'"),
        ("run#1", "'#'"),
        ("what?", "'?'"),
        ("/rospo", "empty chunk"),
        ("rospo/", "empty chunk"),
        ("a//b", "empty chunk"),
        (" a", "whitespace"),
    ],
)
def test_bad_namespaces_are_refused_with_a_clear_message(ns, needle):
    with pytest.raises(keys.KeyExprError, match="namespace") as info:
        keys.meas_key(ns, 1)
    assert needle in str(info.value)
    with pytest.raises(keys.KeyExprError):
        keys.all_keys_wildcard(ns)


@pytest.mark.parametrize("bad_id", [0, -1, True, 1.0, "1", None])
def test_bad_agent_ids_are_refused(bad_id):
    with pytest.raises(keys.KeyExprError, match="agent id"):
        keys.share_key("rospo", bad_id)


@pytest.mark.parametrize(
    "key",
    [
        "other/rig/truth",
        "rosposx/rig/truth",
        "rospo",
        "rospo/",
        "rospo/rig/meas/01",
        "rospo/rig/meas/0",
        "rospo/rig/meas/x",
        "rospo/rig/meas/-1",
        "rospo/rig/meas/1/extra",
        "rospo/rig/other",
        "rospo/agent/1/unknown",
        "rospo/agent/one/share",
        "rospo/agent/1",
        "rospo/ctl/restart",
        "rospo/alive/agent",
        "rospo/alive/agent/١",  # a non-ASCII digit
    ],
)
def test_parse_key_refuses_keys_outside_the_contract(key):
    with pytest.raises(keys.KeyExprError):
        keys.parse_key("rospo", key)


def test_wildcards_match_exactly_the_keys_they_are_for():
    ns = "rospo"
    concrete = [b(ns, 2) for b, _, _ in BUILDERS_WITH_ID] + [b(ns) for b, _, _ in BUILDERS_NO_ID]
    expected = {
        keys.all_keys_wildcard(ns): set(concrete),
        keys.meas_wildcard(ns): {keys.meas_key(ns, 2)},
        keys.share_wildcard(ns): {keys.share_key(ns, 2)},
        keys.estimate_wildcard(ns): {keys.estimate_key(ns, 2)},
        keys.command_wildcard(ns): {keys.command_key(ns, 2)},
        keys.ctl_wildcard(ns): {keys.faults_key(ns), keys.stop_key(ns)},
        keys.alive_wildcard(ns): {keys.alive_agent_key(ns, 2), keys.alive_rig_key(ns)},
        keys.alive_agents_wildcard(ns): {keys.alive_agent_key(ns, 2)},
    }
    for wildcard, wanted in expected.items():
        ke = zenoh.KeyExpr(wildcard)
        matched = {k for k in concrete if ke.includes(zenoh.KeyExpr(k))}
        assert matched == wanted, wildcard
    # A namespace is a prefix of whole chunks: "rospo/**" must not catch another run's keys.
    assert not zenoh.KeyExpr(keys.all_keys_wildcard("rospo")).includes(
        zenoh.KeyExpr(keys.truth_key("rospo2"))
    )


# --- codec: round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(codec.KINDS))
def test_every_kind_round_trips(kind):
    msg = codec.example(kind)
    payload = codec.encode(kind, msg)
    assert isinstance(payload, bytes)
    assert codec.decode(kind, payload) == msg


@pytest.mark.parametrize("kind", sorted(codec.KINDS))
def test_unknown_extra_keys_are_kept(kind):
    msg = codec.example(kind)
    msg["future_field"] = {"nested": [1, 2, 3]}
    msg["x"] = "y"
    assert codec.decode(kind, codec.encode(kind, msg)) == msg


def test_version_is_added_when_missing_and_optional_defaults_are_filled_on_decode():
    msg = {"k": 3, "t": 0.006, "f": [1.0, 2.0], "vel": [0.1, 0.2]}
    decoded = codec.decode("meas", codec.encode("meas", msg))
    assert decoded == {"v": 1, "k": 3, "t": 0.006, "f": [1.0, 2.0], "vel": [0.1, 0.2], "tau": 0.0}
    assert "wall" not in decoded
    assert "v" not in msg and "tau" not in msg  # the caller's dict is not touched


def test_ctl_messages_may_omit_tick_and_time():
    assert codec.decode("stop", codec.encode("stop", {"reason": "ctrl-c"})) == {
        "v": 1,
        "reason": "ctrl-c",
    }
    spec = {"default": {"drop": 0.3}, "link": [{"between": [2, 3], "burst": {"p": 0.01}}]}
    assert codec.decode("faults", codec.encode("faults", {"spec": spec}))["spec"] == spec


def test_nullable_fields_accept_null_and_ints_pass_as_floats():
    msg = codec.example("estimate")
    for name in ("omega", "z", "z_c", "J", "m", "v_c", "f_mean", "eta", "d"):
        msg[name] = None
    msg["t"] = 3  # an int where a float is expected
    assert codec.decode("estimate", codec.encode("estimate", msg)) == msg


def test_encode_accepts_tuples_and_numpy_floats_and_decodes_lists():
    msg = {
        "k": 1,
        "t": np.float64(0.002),
        "f": (np.float64(1.5), 2.0),
        "vel": np.array([0.25, -0.5]).tolist(),
    }
    decoded = codec.decode("meas", codec.encode("meas", msg))
    assert decoded["f"] == [1.5, 2.0]
    assert decoded["vel"] == [0.25, -0.5]
    assert type(decoded["t"]) is float


# --- codec: rejections ---------------------------------------------------------------------------


def _reason(kind: str, msg) -> str:
    """Reason of the rejection of ``msg`` packed without validation (as a foreign sender would)."""
    payload = msgpack.packb(msg, use_bin_type=True)
    with pytest.raises(MessageError) as info:
        codec.decode(kind, payload)
    return info.value.reason


def _required_fields():
    for kind, schema in sorted(codec.SCHEMAS.items()):
        for name, spec in schema.items():
            if spec.required:
                yield kind, name


@pytest.mark.parametrize(("kind", "name"), list(_required_fields()))
def test_every_missing_required_field_is_named(kind, name):
    msg = codec.example(kind)
    del msg[name]
    assert _reason(kind, msg) == f"missing field {name!r}"
    with pytest.raises(MessageError, match=f"missing field {name!r}"):
        codec.validate(kind, msg)


# A value of the wrong type for each type name (and one more for the numeric ones).
_WRONG_VALUES = {
    "version": [2, "1", True, 1.0],
    "share_version": [2, 4, "3", True, 3.0],
    "int": ["3", 1.5, True],
    "tick": [-1, 1.5, "3", False],
    "pos_int": [0, -2, 1.0, True],
    "batch": [0, 65, 8.0, True, "8"],
    "float": [math.nan, math.inf, -math.inf, "1.0", True, [1.0]],
    "str": [3, b"bytes", ["a"]],
    "bool": [1, "true", 0.0],
    "vec2": [[1.0], [1.0, 2.0, 3.0], [1.0, math.nan], [math.inf, 0.0], ["a", 1.0], 1.0,
             {"x": 1.0}, [True, 1.0]],
    "vec2_list": [[[1.0, 2.0], [3.0]], [[1.0, math.nan]], [1.0, 2.0], {"a": [1.0, 2.0]}],
    "float_list": [[1.0, math.nan], [1.0, "2"], 1.0, [[1.0]], [True]],
    "id_map_vec2": [{"1": [1.0]}, {"x": [1.0, 2.0]}, {"01": [1.0, 2.0]}, {"1": [math.inf, 1.0]},
                    [[1.0, 2.0]], {"1": "near"}],
    "id_map_float": [{"1": math.nan}, {"a": 1.0}, {"1": [1.0]}, [1.0], {"1": "x"}],
    "aux_map": [{"w": math.nan}, {"w": [1.0, math.inf]}, {"w": "x"}, [1.0], {"w": {"a": 1.0}}],
    "records": [[[1, 5, 0, True, [1.0, 2.0], {}]],  # sums not in threes
                [[1, 5, 0, True, [1.0, 2.0, math.nan], {}]], [[0, 5, 0, True, [1.0, 2.0, 3.0], {}]],
                [[1, 5, 6, True, [1.0, 2.0, 3.0], {}]],  # epoch after the block
                [[1, 5, 0, 1, [1.0, 2.0, 3.0], {}]], [[1, 5, 0, True, [], {}]],
                [[1, 5, 0, True, [1.0, 2.0, 3.0], {"2": [1.0]}]], [[1, 5, 0, True]],
                [[1, 5, 0, True, b"\0" * 23, {}]], [[1, 5, 0, True, b"", {}]],  # not whole blocks
                {"1": [1, 5, 0, True, [1.0, 2.0, 3.0], {}]}],
    "tick_vels": [[[1, 0.0]], [[-1, 0.0, 0.0]], [[1.5, 0.0, 0.0]], [[1, "x", 0.0]],
                  [[1, math.inf, 0.0]], [[True, 0.0, 0.0]], [1, 0.0, 0.0], {"1": [0.0, 0.0]},
                  [[k, 0.0, 0.0] for k in range(64)]],  # more than a batch of 64 ticks
    "nested": [[1, 2], "spec", {"a": math.nan}, {"a": {"b": None}}, {"a": b"raw"},
               {"a": [[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]}],
}


def _wrong_type_cases():
    for kind, schema in sorted(codec.SCHEMAS.items()):
        for name, spec in schema.items():
            for bad in _WRONG_VALUES[spec.type]:
                yield pytest.param(kind, name, bad, id=f"{kind}.{name}={bad!r}"[:60])


@pytest.mark.parametrize(("kind", "name", "bad"), list(_wrong_type_cases()))
def test_every_field_refuses_wrong_types_nan_inf_and_bad_lengths(kind, name, bad):
    msg = codec.example(kind)
    msg[name] = bad
    reason = _reason(kind, msg)
    if name == "v":
        assert reason == "unsupported version"
    else:
        assert reason.startswith(f"field {name!r}: expected")
    with pytest.raises(MessageError):
        codec.validate(kind, msg)


def _non_nullable_fields():
    for kind, schema in sorted(codec.SCHEMAS.items()):
        for name, spec in schema.items():
            if not spec.nullable:
                yield kind, name


@pytest.mark.parametrize(("kind", "name"), list(_non_nullable_fields()))
def test_null_is_refused_where_the_schema_does_not_allow_it(kind, name):
    msg = codec.example(kind)
    msg[name] = None
    reason = _reason(kind, msg)
    if name == "v":
        assert reason == "unsupported version"
    else:
        assert reason.startswith(f"field {name!r}: expected")


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "bad msgpack"),
        (b"\xc1", "bad msgpack"),  # the one byte msgpack never uses
        (msgpack.packb({"v": 1, "k": 1})[:-1], "bad msgpack"),  # truncated
        (msgpack.packb({"v": 1}) + b"\x00", "bad msgpack"),  # trailing data
        (b"\x81\xa1\xff\x01", "bad msgpack"),  # invalid UTF-8 in a key
        (msgpack.packb({1: 2}), "bad msgpack"),  # non-string map key
        (msgpack.packb([1, 2, 3]), "not a map"),
        (msgpack.packb(7), "not a map"),
        (msgpack.packb("meas"), "not a map"),
        (msgpack.packb(None), "not a map"),
        (b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1), "payload too large"),
    ],
)
def test_garbage_payloads_are_refused(payload, reason):
    with pytest.raises(MessageError) as info:
        codec.decode("meas", payload)
    assert info.value.reason == reason


def test_oversize_messages_are_refused_on_both_sides():
    msg = codec.example("status")
    msg["rotor_hz"] = [1.0] * 8000  # 9 bytes each packed: > 64 KiB
    with pytest.raises(MessageError, match="payload too large"):
        codec.encode("status", msg)
    with pytest.raises(MessageError, match="payload too large"):
        codec.decode("status", msgpack.packb(msg))
    msg["rotor_hz"] = [1.0] * 7000  # just under the limit passes
    assert len(codec.encode("status", msg)) <= codec.MAX_PAYLOAD_BYTES


def test_encode_refuses_our_own_bugs():
    with pytest.raises(MessageError, match="unknown kind"):
        codec.encode("meaz", codec.example("meas"))
    with pytest.raises(MessageError, match="unknown kind"):
        codec.decode("meaz", b"\x80")
    with pytest.raises(MessageError, match="not a map"):
        codec.encode("meas", [1.0, 2.0])
    bad = codec.example("meas")
    bad["extra"] = object()
    with pytest.raises(MessageError, match="cannot pack"):
        codec.encode("meas", bad)
    bad["extra"] = np.int64(3)  # numpy ints are not ints: a conversion was forgotten
    with pytest.raises(MessageError, match="cannot pack"):
        codec.encode("meas", bad)
    bad = codec.example("share")
    bad["deg"] = np.int64(2)
    with pytest.raises(MessageError, match="field 'deg'"):
        codec.encode("share", bad)


# --- codec: fuzz ---------------------------------------------------------------------------------


def test_fuzz_random_bytes_only_ever_raise_message_error():
    rng = random.Random(1234)
    accepted = 0
    for _ in range(3000):
        payload = rng.randbytes(rng.choice([0, 1, 2, 5, 20, 100, 400]))
        for kind in ("meas", "share", "faults"):
            try:
                codec.decode(kind, payload)
                accepted += 1
            except MessageError:
                pass
    assert accepted == 0  # random bytes are (practically) never a valid message


def test_fuzz_mutated_valid_payloads_only_ever_raise_message_error():
    rng = random.Random(99)
    outcomes = {"ok": 0, "rejected": 0}
    for kind in sorted(codec.KINDS):
        good = bytearray(codec.encode(kind, codec.example(kind)))
        for _ in range(400):
            payload = bytearray(good)
            for _ in range(rng.randint(1, 4)):
                payload[rng.randrange(len(payload))] = rng.randrange(256)
            try:
                msg = codec.decode(kind, bytes(payload))
            except MessageError:
                outcomes["rejected"] += 1
                continue
            outcomes["ok"] += 1
            # Whatever gets through is a valid message: it re-encodes and validates.
            assert codec.decode(kind, codec.encode(kind, msg)) == msg
    assert outcomes["rejected"] > 0 and outcomes["ok"] > 0


def _random_value(rng: random.Random, depth: int = 0):
    choices = ["int", "float", "special", "str", "bool", "none", "bytes", "vec"]
    if depth < 3:
        choices += ["list", "dict"]
    what = rng.choice(choices)
    if what == "int":
        return rng.choice([0, 1, -1, 2, 2**40, -(2**63), 2**64 - 1])
    if what == "float":
        return rng.uniform(-1e3, 1e3)
    if what == "special":
        return rng.choice([math.nan, math.inf, -math.inf, -0.0, 1e308])
    if what == "str":
        return rng.choice(["", "a", "1", "01", "é", "phase"])
    if what == "bool":
        return rng.random() < 0.5
    if what == "none":
        return None
    if what == "bytes":
        return rng.randbytes(3)
    if what == "vec":
        return [rng.uniform(-1, 1) for _ in range(rng.choice([1, 2, 2, 2, 3]))]
    if what == "list":
        return [_random_value(rng, depth + 1) for _ in range(rng.randint(0, 3))]
    keys_ = ["1", "2", "x", "01", rng.choice(["a", "b"])]
    return {rng.choice(keys_): _random_value(rng, depth + 1) for _ in range(rng.randint(0, 3))}


def test_fuzz_random_msgpack_objects_only_ever_raise_message_error():
    rng = random.Random(7)
    accepted = 0
    for _ in range(1500):
        kind = rng.choice(sorted(codec.KINDS))
        msg = codec.example(kind)
        # Replace, drop or add a few fields with random values (many stay almost valid).
        for _ in range(rng.randint(1, 3)):
            name = rng.choice([*msg.keys(), "extra"])
            if rng.random() < 0.2:
                msg.pop(name, None)
            else:
                msg[name] = _random_value(rng)
        payload = msgpack.packb(msg, use_bin_type=True)
        try:
            decoded = codec.decode(kind, payload)
        except MessageError:
            continue
        accepted += 1
        codec.validate(kind, decoded)
    for _ in range(500):
        payload = msgpack.packb(_random_value(rng), use_bin_type=True)
        with pytest.raises(MessageError):
            codec.decode(rng.choice(sorted(codec.KINDS)), payload)
    assert accepted > 0


# --- reject counting -----------------------------------------------------------------------------


def test_reject_counter_counts_per_reason_and_logs_each_reason_once(caplog):
    rejects = codec.RejectCounter("test message")
    good = codec.encode("meas", codec.example("meas"))
    with caplog.at_level(logging.WARNING, logger="transport.codec"):
        assert codec.decode_or_count("meas", good, rejects) is not None
        for _ in range(3):
            assert codec.decode_or_count("meas", b"\xc1", rejects, "rospo/rig/meas/1") is None
        assert codec.decode_or_count("meas", msgpack.packb([1]), rejects) is None
    assert rejects.as_dict() == {"meas: bad msgpack": 3, "meas: not a map": 1}
    assert rejects.total == 4
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert "meas: bad msgpack" in warnings[0] and "rospo/rig/meas/1" in warnings[0]


# --- batches (version 2) ---------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(codec.BATCH_KINDS))
def test_a_batch_round_trips_and_a_single_message_stays_version_1(kind):
    msgs = [dict(codec.example(kind), k=k, t=k * 0.002) for k in range(10)]
    (payload,) = codec.encode_batch(kind, msgs)
    assert msgpack.unpackb(payload)["v"] == 2
    assert [m["k"] for m in codec.decode_batch(kind, payload)] == list(range(10))
    (single,) = codec.encode_batch(kind, msgs[:1])
    assert codec.decode(kind, single)["k"] == 0  # a version-1 reader reads it
    assert codec.decode_batch(kind, single) == [codec.decode(kind, single)]
    with pytest.raises(codec.MessageError):
        codec.decode(kind, payload)  # ... and refuses a batch, not misreads it


@pytest.mark.parametrize("batch", [[], "not a list", [1, 2], list(range(codec.MAX_BATCH + 1))])
def test_a_malformed_batch_is_refused(batch):
    payload = msgpack.packb({"v": 2, "batch": batch})
    with pytest.raises(codec.MessageError):
        codec.decode_batch("meas", payload)


def test_one_bad_item_refuses_the_whole_batch_and_is_counted():
    good = codec.example("meas")
    bad = dict(good, f=[float("nan"), 0.0])
    payload = msgpack.packb({"v": 2, "batch": [good, bad]})
    rejects = codec.RejectCounter()
    assert codec.decode_batch_or_count("meas", payload, rejects) == []
    assert rejects.total == 1


def test_long_batches_split_into_payloads_under_the_size_limit():
    share = codec.example("share")
    share["zij"] = {str(j): [0.1, 0.2] for j in range(1, 200)}  # a large share
    msgs = [dict(share, k=k) for k in range(150)]
    payloads = codec.encode_batch("share", msgs)
    assert len(payloads) > 150 // codec.MAX_BATCH
    assert all(len(p) <= codec.MAX_PAYLOAD_BYTES for p in payloads)
    ks = [m["k"] for p in payloads for m in codec.decode_batch("share", p)]
    assert ks == list(range(150))
