"""A live run's recording as replay input: its measurements (and truth) by tick.

`agents replay run.mcap` re-runs the estimators offline on exactly the measurements the live
agents received, so live and offline estimates can be compared (with faults off they agree).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from pathlib import Path

from agents.estimator.messages import Measurement
from agents.formats.csvfiles import DataError, Tick
from agents.formats.recording import RecordingError, read_recording
from agents.formats.run_state import truth_from_wire
from agents.formats.wire import measurement_from_wire
from hardware.sim.load import Truth

log = logging.getLogger(__name__)

_MEAS = re.compile(r"^(?P<ns>.+)/rig/meas/(?P<i>\d+)$")
_TRUTH = re.compile(r"^(?P<ns>.+)/rig/truth$")


def read_recorded_run(path: Path, agents: Sequence[int]) -> tuple[list[Tick], list[Truth] | None]:
    """Ticks with every agent's measurement (incomplete ticks — e.g. the last one of a killed run
    — are left out and counted), and the truth of the same ticks when it was recorded."""
    wanted = set(agents)
    by_tick: dict[int, dict[int, Measurement]] = {}
    times: dict[int, float] = {}
    truths: dict[int, Truth] = {}
    try:
        for topic, _, msg in read_recording(path):
            m = _MEAS.match(topic)
            if m is not None:
                i = int(m["i"])
                if i not in wanted:
                    raise DataError(f"{path}: measurements of agent {i}, which is not in the "
                                    f"topology (agents {sorted(wanted)})")
                k = msg["k"]
                times[k] = msg["t"]
                by_tick.setdefault(k, {})[i] = measurement_from_wire(msg)
            elif _TRUTH.match(topic):
                truths[msg["k"]] = truth_from_wire(msg)
    except RecordingError as exc:
        raise DataError(str(exc)) from None
    except OSError as exc:
        raise DataError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not by_tick:
        raise DataError(f"{path}: no measurements recorded (topics */rig/meas/<i>)")
    complete = sorted(k for k, rows in by_tick.items() if set(rows) == wanted)
    dropped = len(by_tick) - len(complete)
    if dropped:
        log.warning("%s: %d tick(s) without every agent's measurement left out", path, dropped)
    # Replay indexes ticks from 0 (truth is aligned by that index); the measurements keep their
    # recorded tick numbers, which the estimators use.
    ticks = [Tick(idx, times[k], by_tick[k]) for idx, k in enumerate(complete)]
    aligned = [truths.get(k) for k in complete]
    return ticks, aligned if all(t is not None for t in aligned) else None  # type: ignore[return-value]
