"""transport/validators.py is generated from transport.codec.SCHEMAS (transport/codec_gen.py): the
checked-in file must be what the generator writes now, so that a schema edited without running
``python -m transport.codec_gen`` fails here instead of shipping stale validators."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from transport import codec, codec_gen, validators

ROOT = Path(__file__).resolve().parents[1]


def test_the_checked_in_validators_are_what_the_generator_writes_now():
    # The checkout's file, not validators.__file__: that is a compiled module in a `pip install .`.
    checked_in = (ROOT / "transport" / "validators.py").read_text()
    assert checked_in == codec_gen.validators_source(), (
        "transport/validators.py is stale: run `python -m transport.codec_gen` and commit it")


def test_every_kind_has_its_generated_validator():
    assert set(validators.VALIDATORS) == codec.KINDS
    assert set(codec_gen.REFUSES) == set(codec.TYPES)


def test_a_schema_edit_changes_the_generated_source(monkeypatch):
    before = codec_gen.validators_source()
    monkeypatch.setitem(codec.SCHEMAS, "meas", {**codec.SCHEMAS["meas"],
                                                "rpm": codec.optional("float", default=2.5)})
    after = codec_gen.validators_source()
    assert after != before
    assert 'm["rpm"] = 2.5' in after
    assert "\"field 'rpm': expected finite float\"" in after


@pytest.mark.parametrize("default", [math.nan, math.inf, [0.0, 0.0], (1, 2), b"x"])
def test_a_default_the_generated_module_cannot_hold_as_a_literal_is_refused(monkeypatch, default):
    monkeypatch.setitem(codec.SCHEMAS, "stop", {**codec.SCHEMAS["stop"],
                                                "x": codec.optional("float", default=default)})
    with pytest.raises(ValueError, match="schema default"):
        codec_gen.validators_source()


@pytest.mark.parametrize("default", [None, True, 0, -3, 0.0, 1e-300, "control", "it's \"quoted\""])
def test_defaults_are_written_as_literals_of_the_same_value_and_type(monkeypatch, default):
    monkeypatch.setitem(codec.SCHEMAS, "stop", {**codec.SCHEMAS["stop"],
                                                "x": codec.optional("str", default=default)})
    namespace: dict = {}
    exec(compile(codec_gen.validators_source(), "<generated>", "exec"), namespace)
    msg = {"v": 1, "reason": "test"}
    assert namespace["validate_stop"](msg, True) is None
    assert msg["x"] == default and type(msg["x"]) is type(default)
