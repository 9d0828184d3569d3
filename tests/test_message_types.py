"""The hot message types write their `__init__` out (so that a compiled build compiles it): each
must still take exactly its dataclass fields, in order, with the fields' defaults."""

from __future__ import annotations

import dataclasses

import pytest

from agents.estimator.distance import EdgeSample
from agents.estimator.ledger import Interval, Record
from agents.estimator.messages import Estimate, Measurement, Share
from transport.bridge import Received

# Every field of each type given a distinct value of its type (a compiled __init__ checks types),
# so that a value landing in the wrong field shows.
VALUES: dict[type, dict[str, object]] = {
    Measurement: {"k": 3, "t": 0.5, "f": (1.0, 2.0), "vel": (3.0, 4.0), "tau": 0.25, "batch": 8},
    Share: {"sender": 2, "k": 7, "t": 0.125, "vel": (0.1, 0.2), "deg": 3, "zij": {1: (0.3, 0.4)},
            "z": (0.5, 0.6), "consensus": ((1.0, 2.0, 3.0),), "omega": 0.7, "ready": 4,
            "aux": {"x": (8.0,)}, "flux": {1: (9.0, 10.0, 11.0)}, "zflux": {1: (12.0, 13.0)},
            "ledger": (Record(1, 5, 0, ((1.0, 2.0, 3.0),), True, {2: (0.1, 0.2)}),),
            "past": ((5, 0.01, 0.02), (6, 0.03, 0.04))},
    Record: {"origin": 3, "block": 12, "epoch": 2, "sums": ((1.0, 2.0, 3.0), (0.5, 1.5, 2.5)),
             "ready": True, "edges": {2: (0.1, 0.2), 4: None}},
    Interval: {"first": 4, "last": 6, "total": (1.0, 2.0, 3.0), "ticks": 20, "valid": False},
    Estimate: {"agent": 1, "k": 9, "t": 0.25, "omega": 0.1, "z": (0.2, 0.3), "z_c": (0.4, 0.5),
               "J": 1.5, "m": 2.5, "v_c": (0.6, 0.7), "f_mean": (0.8, 0.9), "eta": 3.5,
               "d": {2: 0.75}, "phase": "complete", "viscous": 1.25, "coulomb": 0.375,
               "rot_viscous": 0.125, "rot_coulomb": 0.0625},
    EdgeSample: {"t": 0.5, "dt": 0.002, "zdot": (0.1, 0.2), "speed": 0.25, "y": (0.6, 0.8),
                 "phi": 1.25, "s": 2.5, "dphi": 0.01, "ds": 0.02, "continuous": True},
    Received: {"key": "ns/meas/1", "payload": b"\x80", "rx_ns": 12345},
}


@pytest.mark.parametrize("cls", list(VALUES), ids=lambda c: c.__name__)
def test_init_takes_the_fields_in_order_with_their_defaults(cls: type) -> None:
    # By behaviour, not by inspect.signature: a compiled __init__ has no signature to read.
    fields = dataclasses.fields(cls)
    given = VALUES[cls]
    assert list(given) == [f.name for f in fields]
    for built in (cls(*given.values()), cls(**given)):
        assert {name: getattr(built, name) for name in given} == given
    required = {f.name: given[f.name] for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    built = cls(**required)
    for f in fields:
        if f.name in required:
            assert getattr(built, f.name) == required[f.name]
        elif f.default_factory is not dataclasses.MISSING:
            assert getattr(built, f.name) == f.default_factory(), f.name
        else:
            assert getattr(built, f.name) == f.default, f.name
    with pytest.raises(TypeError):
        cls(*list(required.values())[:-1])
    with pytest.raises(TypeError):
        cls(*given.values(), 0)


def test_default_containers_are_not_shared() -> None:
    a, b = Share(1, 0, 0.0, (0.0, 0.0), 1), Share(2, 0, 0.0, (0.0, 0.0), 1)
    a.zij[3] = None
    a.aux["x"] = (1.0,)
    assert b.zij == {} and b.aux == {}


def test_eq_and_replace_still_work() -> None:
    m = Measurement(3, 0.006, (1.0, 2.0), (0.1, 0.2))
    assert m == Measurement(3, 0.006, (1.0, 2.0), (0.1, 0.2), 0.0)
    assert dataclasses.replace(m, tau=0.5) == Measurement(3, 0.006, (1.0, 2.0), (0.1, 0.2), 0.5)
    assert m != dataclasses.replace(m, k=4)
