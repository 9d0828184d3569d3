"""The hot message types write their `__init__` out (so that a compiled build compiles it): each
must still take exactly its dataclass fields, in order, with the fields' defaults."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from agents.estimator.distance import EdgeSample
from agents.estimator.messages import Estimate, Measurement, Share
from transport.bridge import Received

WRITTEN_INIT = [Measurement, Share, Estimate, EdgeSample, Received]


@pytest.mark.parametrize("cls", WRITTEN_INIT, ids=lambda c: c.__name__)
def test_init_takes_the_fields_in_order_with_their_defaults(cls: type) -> None:
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    required = {}
    for p, f in zip(params, fields, strict=True):
        if f.default is not dataclasses.MISSING:
            assert p.default == f.default, f.name
        elif f.default_factory is not dataclasses.MISSING:
            assert p.default is None, f.name  # None stands for "a fresh default_factory()"
        else:
            assert p.default is inspect.Parameter.empty, f.name
            required[f.name] = object()
    built = cls(**required)
    for f in fields:
        if f.name in required:
            assert getattr(built, f.name) is required[f.name]
        elif f.default_factory is not dataclasses.MISSING:
            assert getattr(built, f.name) == f.default_factory()
        else:
            assert getattr(built, f.name) == f.default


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
