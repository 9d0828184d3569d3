"""Writes transport/validators.py, the per-kind validators of :mod:`transport.codec`, from its
:data:`~transport.codec.SCHEMAS`: ``python -m transport.codec_gen``, after any change to a schema
or to a check below (tests/test_codec_generated.py fails until then).

Why ahead of time and not at import: the validators are on every agent's receive path, and setup.py
compiles transport/validators.py with mypyc like the rest of that path, while code built at run
time (exec) would always run interpreted. Why generated at all: one straight-line function per
kind costs a dict lookup and a few instructions per field, not a loop over field specs.

The checks are written here as Python that ruff and mypy read, and copied verbatim into the
generated module: it may import nothing from transport.codec, which imports it. They test the exact
classes msgpack produces first (``type(x) is float``: a pointer comparison once compiled) and fall
back to the general rule for the subclasses a local encoder may hand over (numpy.float64, IntEnum).
"""

from __future__ import annotations

import ast
import inspect
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from transport.codec import _ABSENT, MAX_NESTING, SCHEMAS, TYPES, Field

TARGET = Path(__file__).with_name("validators.py")

# --- the checks (copied into the generated module) -----------------------------------------------


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _num(x: Any) -> bool:
    if type(x) is float:
        return x - x == 0.0  # false for NaN and +-inf; math.isfinite would be a call into Python
    return type(x) is int or _is_num(x)


def _is_vec2(x: Any) -> bool:
    if type(x) is list and len(x) == 2:
        a, b = x
        if type(a) is float and type(b) is float:
            return a - a == 0.0 and b - b == 0.0
        return _num(a) and _num(b)
    if isinstance(x, (list, tuple)) and len(x) == 2:
        a, b = x
        return _num(a) and _num(b)
    return False


def _is_vec2_list(x: Any) -> bool:
    if type(x) is tuple:
        x = list(x)  # rare (a local message); a loop over a list compiles to indexing
    if type(x) is not list:
        return False
    for item in x:  # noqa: SIM110 - a plain loop is cheaper than all() over a generator
        if not _is_vec2(item):
            return False
    return True


def _is_float_list(x: Any) -> bool:
    if type(x) is tuple:
        x = list(x)  # rare (a local message); a loop over a list compiles to indexing
    if type(x) is not list:
        return False
    for item in x:
        if type(item) is float:
            if item - item != 0.0:  # NaN or +-inf
                return False
        elif not _num(item):
            return False
    return True


def _is_agent_id(key: Any) -> bool:
    # Same spelling rule as transport.keys: decimal, no sign, no leading zero.
    return type(key) is str and key.isascii() and key.isdigit() and key[0] != "0"


def _is_id_map_vec2(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():
        if not _is_agent_id(key):
            return False
        if value is None:
            continue
        if type(value) is list and len(value) == 2:  # what msgpack gives, without a call
            a, b = value
            if type(a) is float and type(b) is float and a - a == 0.0 and b - b == 0.0:
                continue
        if not _is_vec2(value):
            return False
    return True


def _is_id_map_float(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():
        if not _is_agent_id(key) or (value is not None and not _num(value)):
            return False
    return True


def _is_aux_map(x: Any) -> bool:
    if type(x) is not dict:
        return False
    for key, value in x.items():
        if type(key) is not str or not (_num(value) or _is_float_list(value)):
            return False
    return True


def _is_record(x: Any) -> bool:
    if type(x) is not list or len(x) != 6:
        return False
    origin, block, epoch, ready, sums, edges = x
    return (_is_int(origin) and origin >= 1 and _is_int(block) and block >= 0
            and _is_int(epoch) and 0 <= epoch <= block and type(ready) is bool
            and _is_float_list(sums) and len(sums) > 0 and len(sums) % 3 == 0
            and _is_id_map_vec2(edges))


def _is_records(x: Any) -> bool:
    if type(x) is not list:
        return False
    for item in x:  # noqa: SIM110 - a plain loop is cheaper than all() over a generator
        if not _is_record(item):
            return False
    return True


def _is_nested_value(x: Any, depth: int) -> bool:
    cls = type(x)
    if cls is str or cls is bool or _num(x):
        return True
    if depth >= MAX_NESTING:
        return False
    if cls is list or cls is tuple:
        return all(_is_nested_value(item, depth + 1) for item in x)
    if cls is dict:
        return all(
            type(key) is str and _is_nested_value(value, depth + 1)
            for key, value in x.items()
        )
    return False


def _is_nested(x: Any) -> bool:
    return type(x) is dict and _is_nested_value(x, 0)


#: What the generated module holds before the validators, in order.
_COPIED: tuple[Callable[..., bool], ...] = (
    _is_int, _is_num, _num, _is_vec2, _is_vec2_list, _is_float_list, _is_agent_id,
    _is_id_map_vec2, _is_id_map_float, _is_aux_map, _is_record, _is_records, _is_nested_value,
    _is_nested,
)

#: Type name -> a Python expression, true when the value ``x`` is NOT of that type. The scalars'
#: and a vec2 of two floats are tested inline (a call per field costs as much as the test itself
#: in interpreted Python; compiled, either is a few instructions), the exact classes msgpack
#: produces first. None has an ``or`` at the top, so that ``x is not None and <it>`` means what it
#: says.
REFUSES: dict[str, str] = {
    "version": "not (type(x) is int and x == 1)",
    "int": "not (type(x) is int or _is_int(x))",
    "tick": "not ((type(x) is int or _is_int(x)) and x >= 0)",
    "pos_int": "not ((type(x) is int or _is_int(x)) and x >= 1)",
    "float": "not ((type(x) is float and x - x == 0.0) or _num(x))",
    "str": "type(x) is not str",
    "bool": "type(x) is not bool",
    "vec2": ("not ((type(x) is list and len(x) == 2 and type(a := x[0]) is float\n"
             "            and type(b := x[1]) is float and a - a == 0.0 and b - b == 0.0) or _is_vec2(x))"),
    "vec2_list": "not _is_vec2_list(x)",
    "float_list": "not _is_float_list(x)",
    "id_map_vec2": "not _is_id_map_vec2(x)",
    "id_map_float": "not _is_id_map_float(x)",
    "aux_map": "not _is_aux_map(x)",
    "records": "not _is_records(x)",
    "nested": "not _is_nested(x)",
}
assert set(REFUSES) == set(TYPES)
assert not any(isinstance(body := ast.parse(e, mode="eval").body, ast.BoolOp)
               and isinstance(body.op, ast.Or) for e in REFUSES.values())
assert {name for e in REFUSES.values() for name in re.findall(r"\b(_\w+)\(", e)} <= {
    check.__name__ for check in _COPIED}

# --- the generator -------------------------------------------------------------------------------

_HEADER = '''\
"""The validators of transport.codec, one per message kind. GENERATED by transport/codec_gen.py
from transport.codec.SCHEMAS: do not edit; after changing a schema or a check, regenerate with

    python -m transport.codec_gen

``validate_<kind>(m, fill)`` returns None when ``m`` fits the schema of ``<kind>`` (and, with
``fill``, sets the absent optional fields that have a default), else the reason it does not,
the text of transport.codec.MessageError's ``reason``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Final'''


_LITERALS = (type(None), bool, int, float, str)


def _q(text: str) -> str:
    """``text`` as a Python string literal, double-quoted as in the rest of the code if it can be."""
    return f'"{text}"' if text.isprintable() and '"' not in text and "\\" not in text else repr(text)


def _literal(value: Any) -> str:
    """``value`` as Python source, for a default written into the generated module."""
    source = _q(value) if type(value) is str else repr(value)
    try:
        same = ast.literal_eval(source)
    except (ValueError, SyntaxError):
        same = _ABSENT
    if type(same) is not type(value) or same != value or type(value) not in _LITERALS:
        raise ValueError(f"default {value!r}: a schema default must be None, a bool, an int, a "
                         f"finite float or a str, which the generated module holds as a literal")
    return source


def _type_reason(name: str, spec: Field) -> str:
    if spec.type == "version":
        return "unsupported version"
    return f"field {name!r}: expected {TYPES[spec.type]}{' or null' if spec.nullable else ''}"


def _validator_source(kind: str, schema: Mapping[str, Field]) -> list[str]:
    lines = [
        f"def validate_{kind}(m: Any, fill: bool) -> str | None:",
        "    if type(m) is not dict:",
        '        return "not a map"',
    ]
    for name, spec in schema.items():
        bad = REFUSES[spec.type]
        if spec.nullable:
            bad = f"x is not None and {bad}"
        if spec.required:
            lines += [
                "    try:",
                f"        x = m[{_q(name)}]",
                "    except KeyError:",
                f"        return {_q(f'missing field {name!r}')}",
                f"    if {bad}:",
            ]
        elif spec.default is _ABSENT:
            lines += [
                f"    x = m.get({_q(name)}, _ABSENT)",
                f"    if x is not _ABSENT and {bad}:",
            ]
        else:
            lines += [
                f"    x = m.get({_q(name)}, _ABSENT)",
                "    if x is _ABSENT:",
                "        if fill:",
                f"            m[{_q(name)}] = {_literal(spec.default)}",
                f"    elif {bad}:",
            ]
        lines.append(f"        return {_q(_type_reason(name, spec))}")
    return [*lines, "    return None"]


def validators_source() -> str:
    """The text of transport/validators.py for the schemas and checks of now."""
    constants = (f"MAX_NESTING: Final = {MAX_NESTING!r}\n"
                 "_ABSENT: Final = object()  # what m.get gives for a key m lacks")
    parts = [f"{_HEADER}\n\n{constants}"]
    parts += [inspect.getsource(check).rstrip("\n") for check in _COPIED]
    parts += ["\n".join(_validator_source(kind, schema)) for kind, schema in SCHEMAS.items()]
    table = "".join(f"    {_q(kind)}: validate_{kind},\n" for kind in SCHEMAS)
    parts.append(f"VALIDATORS: Final[dict[str, Callable[[Any, bool], str | None]]] = {{\n{table}}}")
    return "\n\n\n".join(parts) + "\n"


if __name__ == "__main__":
    TARGET.write_text(validators_source())
    print(f"wrote {TARGET}")
