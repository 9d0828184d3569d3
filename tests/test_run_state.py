"""The supervisor's view of a run (agents/formats/run_state.py): truth kept raw and turned into a
Truth only when an estimate pairs with it, with the same errors as converting every one."""

from __future__ import annotations

import pytest

from agents.estimator.messages import Estimate
from agents.formats.run_state import TRUTH_HISTORY, RunState, truth_from_wire
from agents.formats.wire import estimate_to_wire
from agents.runtime.scoring import estimate_errors
from hardware.sim.load import LoadParams, RigidLoad

AGENTS = (1, 2, 3, 4)


def truth_messages(n: int) -> list[dict[str, object]]:
    """n ticks of a load pushed at its contacts, as the rig's truth messages."""
    load, out = RigidLoad(LoadParams.rospo()), []
    for k in range(n):
        out.append({"v": 1, "k": k, "t": load.t, **load.truth().as_message()})
        load.step([(0.3, 0.1), (-0.1, 0.2), (0.0, -0.2), (0.1, 0.0)], 0.002)
    return out


def estimate(agent: int, k: int, t: float) -> Estimate:
    return Estimate(agent=agent, k=k, t=t, omega=0.01, z=(0.1, -0.2), z_c=(0.02, 0.03), J=0.6,
                    m=5.0, v_c=(0.001, 0.0), f_mean=None, eta=None, d={}, phase="complete")


def test_an_estimate_is_scored_against_its_own_ticks_truth() -> None:
    state, msgs = RunState(AGENTS), truth_messages(40)
    for msg in msgs:
        state.on_truth(msg)
    assert (state.rig_k, state.rig_t) == (39, msgs[39]["t"])
    est = estimate(3, 25, float(msgs[25]["t"]))  # type: ignore[arg-type]
    state.on_estimate(3, estimate_to_wire(est))
    want = estimate_errors(est, truth_from_wire(msgs[25]), AGENTS.index(3))
    got = state.views[3].errors
    assert got is not None and got.keys() == want.keys()
    for q, v in want.items():
        assert got[q] == pytest.approx(v, rel=1e-12, abs=1e-15), q
    assert state.views[3].count == 1
    assert state.truth_at(25) is state.truth_at(25)  # converted once, then kept


def test_truth_history_is_bounded_and_an_unknown_tick_scores_nothing() -> None:
    state, msgs = RunState(AGENTS), truth_messages(TRUTH_HISTORY + 30)
    for msg in msgs:
        state.on_truth(msg)
    assert state.truth_at(0) is None and state.truth_at(29) is None
    assert state.truth_at(30) is not None
    state.on_estimate(2, estimate_to_wire(estimate(2, 5, 0.01)))
    assert state.views[2].count == 1 and state.views[2].errors is None
    state.on_estimate(9, estimate_to_wire(estimate(9, 40, 0.08)))  # not one of the run's agents
    assert 9 not in state.views
