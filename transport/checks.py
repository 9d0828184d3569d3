"""The checks the generated validators (transport/validators.py) make of a message's fields.

They test the exact classes msgpack produces first (``type(x) is float``: a pointer comparison
once compiled) and fall back to the general rule for the subclasses a local encoder may hand over
(numpy.float64, IntEnum). Compiled by mypyc with the receive path (setup.py); they import nothing
from transport.codec, which imports the validators.
"""

from __future__ import annotations

import math
from typing import Any, Final

MAX_NESTING: Final = 16
"""Nesting bound of free-form payload parts (fault specs): deep enough for any real spec,
shallow enough that a hostile payload cannot exhaust the Python stack."""


def is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def num(x: Any) -> bool:
    if type(x) is float:
        return x - x == 0.0  # false for NaN and +-inf; math.isfinite would be a call into Python
    return type(x) is int or is_num(x)


def is_vec2(x: Any) -> bool:
    if type(x) is list and len(x) == 2:
        a, b = x
        if type(a) is float and type(b) is float:
            return a - a == 0.0 and b - b == 0.0
        return num(a) and num(b)
    if isinstance(x, (list, tuple)) and len(x) == 2:
        a, b = x
        return num(a) and num(b)
    return False


def _as_list(x: Any) -> list[Any] | None:
    """``x`` as a list if it is a list or a tuple (rare: a local message; a loop over a list
    compiles to indexing), else None."""
    if type(x) is list:
        return x
    return list(x) if type(x) is tuple else None


def is_vec2_list(x: Any) -> bool:
    items = _as_list(x)
    if items is None:
        return False
    for item in items:  # noqa: SIM110 - a plain loop is cheaper than all() over a generator
        if not is_vec2(item):
            return False
    return True


def is_float_list(x: Any) -> bool:
    items = _as_list(x)
    if items is None:
        return False
    for item in items:
        if type(item) is float:
            if item - item != 0.0:  # NaN or +-inf
                return False
        elif not num(item):
            return False
    return True


def is_agent_id(key: Any) -> bool:
    # Same spelling rule as transport.keys: decimal, no sign, no leading zero.
    return type(key) is str and key.isascii() and key.isdigit() and key[0] != "0"


def is_id_map_vec2(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():
        if not is_agent_id(key):
            return False
        if value is None:
            continue
        if type(value) is list and len(value) == 2:  # what msgpack gives, without a call
            a, b = value
            if type(a) is float and type(b) is float and a - a == 0.0 and b - b == 0.0:
                continue
        if not is_vec2(value):
            return False
    return True


def is_id_map_float(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():  # noqa: SIM110 - a plain loop is cheaper than all()
        if not is_agent_id(key) or (value is not None and not num(value)):
            return False
    return True


def is_aux_map(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():
        if type(key) is not str or not (num(value) or is_float_list(value)):
            return False
    return True


def is_record(x: Any) -> bool:
    if type(x) is not list or len(x) != 6:
        return False
    origin, block, epoch, ready, sums, edges = x
    return (is_int(origin) and origin >= 1 and is_int(block) and block >= 0
            and is_int(epoch) and 0 <= epoch <= block and type(ready) is bool
            and (is_packed_sums(sums) or (is_float_list(sums) and len(sums) > 0
                                          and len(sums) % 3 == 0))
            and is_id_map_vec2(edges))


PACKED_SUM_BYTES: Final = 24
"""A block's three sums packed as little-endian float64 (share version 3)."""


def is_packed_sums(x: Any) -> bool:
    """Packed block sums: whole blocks of PACKED_SUM_BYTES. Their finiteness is checked where
    they are unpacked (agents.formats.wire), which a receiver skips for the records it holds."""
    return type(x) is bytes and len(x) > 0 and len(x) % PACKED_SUM_BYTES == 0


def is_records(x: Any) -> bool:
    if type(x) is not list:
        return False
    for item in x:  # noqa: SIM110 - a plain loop is cheaper than all() over a generator
        if not is_record(item):
            return False
    return True


MAX_PAST: Final = 63
"""Earlier ticks one share may carry (`share.past`): a batch is at most codec.MAX_BATCH = 64 ticks
(codec checks the two agree)."""


def is_tick_vels(x: Any) -> bool:
    items = _as_list(x)
    if items is None or len(items) > MAX_PAST:
        return False
    for item in items:
        entry = _as_list(item)
        if entry is None or len(entry) != 3:
            return False
        k, vx, vy = entry
        if not ((type(k) is int or is_int(k)) and k >= 0 and num(vx) and num(vy)):
            return False
    return True


def is_nested_value(x: Any, depth: int) -> bool:
    cls = type(x)
    if cls is str or cls is bool or num(x):
        return True
    if depth >= MAX_NESTING:
        return False
    if cls is list or cls is tuple:
        return all(is_nested_value(item, depth + 1) for item in x)
    if cls is dict:
        return all(
            type(key) is str and is_nested_value(value, depth + 1)
            for key, value in x.items()
        )
    return False


def is_nested(x: Any) -> bool:
    return type(x) is dict and is_nested_value(x, 0)
