"""An estimator configuration from what a user chose: a preset, the tick rate, optionally a
consensus protocol and field overrides.

One function for the command line (``--estimator``, ``--rate``, ``--consensus``) and the fault
sweep (variants ``PRESET[:FIELD=VALUE...]``, where ``consensus=...`` is the same choice), so that
"first-order" means one thing everywhere. A consensus choice sets more than the ``consensus``
field: centroid balancing (``centroid_balance``, stage 5's repair of each edge's flux mismatch) is
part of the "balanced" protocol, so "first-order" (Zhu & Martínez as in the thesis) and "pi"
switch it off. Errors name the command-line options: the sweep checks its variants' names and
types before they get here (agents.runtime.sweep_grid).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from agents.estimator import EstimatorConfig, preset

CONSENSUS_CHOICES = ("balanced", "first-order", "pi")


def config_fields(consensus: str | None, overrides: Mapping[str, Any] | None = None
                  ) -> dict[str, Any]:
    """The EstimatorConfig fields that a consensus choice (None: the preset's) and `overrides`
    set; an explicit override wins over what the choice implies. ValueError for an unknown
    consensus."""
    fields: dict[str, Any] = {}
    if consensus is not None:
        if consensus not in CONSENSUS_CHOICES:
            raise ValueError(f"--consensus must be balanced, first-order or pi, got {consensus!r}")
        fields = {"consensus": consensus, "centroid_balance": consensus == "balanced"}
    fields.update(overrides or {})
    return fields


def estimator_config(name: str, rate_hz: float, consensus: str | None = None,
                     overrides: Mapping[str, Any] | None = None) -> EstimatorConfig:
    """Preset `name` at `rate_hz` with a consensus choice and field overrides (config_fields).
    ValueError for an unknown preset or consensus, a rate that is not positive or a value the
    estimator rejects."""
    if rate_hz <= 0:
        raise ValueError(f"--rate must be positive, got {rate_hz}")
    return replace(preset(name), **config_fields(consensus, overrides)).with_rate(rate_hz)
