"""The codec's fast paths keep its contract: its Packers, reused per thread (strict first, the usual
one for what strict refuses), give msgpack.packb's bytes and errors, on every thread, also after a
message they could not pack; non-dict mappings are still encoded; agent ids stay ASCII decimal."""

from __future__ import annotations

import enum
import threading
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from types import MappingProxyType
from typing import Any

import msgpack
import numpy as np
import pytest

from transport import codec


def _packb(msg: Any) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


@pytest.mark.parametrize("kind", sorted(codec.KINDS))
def test_encode_gives_the_bytes_of_msgpack_packb(kind):
    msg = codec.example(kind)
    assert codec.encode(kind, msg) == _packb(msg)
    msgs = [dict(msg, k=k) for k in range(3)]
    if kind in codec.BATCH_KINDS:
        assert codec.encode_batch(kind, msgs) == [_packb({"v": 2, "batch": msgs})]


class _Mode(str, enum.Enum):
    CONTROL = "control"


class _Id(enum.IntEnum):
    TWO = 2


@pytest.mark.parametrize("extra", [
    (1.0, 2.0), [np.float64(0.5), 1.0], {"deg": _Id.TWO}, _Mode.CONTROL, OrderedDict(a=1),
    [[1.0, (2.0, 3.0)], {"x": (None, True)}], np.float64(-0.0), bytearray(b"ab"), b"cd",
])
def test_what_a_strict_packer_refuses_is_packed_as_packb_does(extra):
    msg = dict(codec.example("meas"), extra=extra)
    assert codec.encode("meas", msg) == _packb(msg)
    assert codec.encode_batch("meas", [msg, msg]) == [_packb({"v": 2, "batch": [msg, msg]})]


def _deep(n: int) -> list:
    value: list = []
    for _ in range(n):
        value = [value]
    return value


@pytest.mark.parametrize("bad", [object(), np.int64(3), 2**64, -(2**63) - 1, {1.5j: 1},
                                 _deep(1100)])
def test_what_cannot_be_packed_is_refused_with_packbs_own_error(bad):
    msg = dict(codec.example("meas"), extra=bad)
    with pytest.raises((TypeError, ValueError, OverflowError)) as packb_error:
        _packb(msg)
    with pytest.raises(codec.MessageError) as info:
        codec.encode("meas", msg)
    assert info.value.reason == f"cannot pack: {packb_error.value}"


def test_a_message_that_cannot_be_packed_leaves_no_bytes_behind():
    good = codec.example("meas")
    bad = dict(good, extra=[1.0, 2.0, object()])  # fails half-way through the map
    with pytest.raises(codec.MessageError, match="cannot pack"):
        codec.encode("meas", bad)
    with pytest.raises(codec.MessageError, match="cannot pack"):
        codec.encode_batch("meas", [good, bad], validate_first=False)
    assert codec.encode("meas", good) == _packb(good)


def test_threads_packing_at_once_each_get_their_own_bytes():
    kinds = ["meas", "share", "truth", "estimate"]
    errors: list[str] = []
    packers: list[Any] = []  # kept alive, so that no two can share an id
    start = threading.Barrier(len(kinds))

    def work(kind: str) -> None:
        start.wait()
        for k in range(2000):
            msg = dict(codec.example(kind), k=k)
            if codec.encode(kind, msg) != _packb(msg):
                errors.append(f"{kind} k={k}")
                return
        packers.extend(pack.__self__ for pack in codec._local.packers)

    threads = [threading.Thread(target=work, args=(kind,)) for kind in kinds]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len({id(p) for p in packers}) == 2 * len(kinds)  # a thread's Packers are its own


class _Frozen(Mapping[str, Any]):
    def __init__(self, data: dict[str, Any]) -> None:
        self._data = data

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)


@pytest.mark.parametrize("wrap", [MappingProxyType, _Frozen])
def test_any_mapping_is_encoded_with_or_without_a_version(wrap):
    msg = codec.example("meas")
    assert codec.encode("meas", wrap(msg)) == _packb(msg)
    del msg["v"]
    assert codec.decode("meas", codec.encode("meas", wrap(msg))) == {"v": 1, **msg}


@pytest.mark.parametrize("key", ["²", "١", "1²", "٣4", "01", "0", "", "+1", "1 ", "x"])
def test_an_agent_id_key_is_ascii_decimal_without_leading_zero(key):
    share = codec.example("share")
    share["zij"] = {"1": [0.5, 0.1], key: [0.5, 0.1]}
    with pytest.raises(codec.MessageError, match="field 'zij'"):
        codec.decode("share", _packb(share))
    share["zij"] = {"1": [0.5, 0.1], "10": None, "23": [0.0, 0.0]}
    assert codec.decode("share", _packb(share))["zij"] == share["zij"]
