"""The live table of `agents up`: per agent its tick, estimates, errors against truth, message
rate, staleness and latency; the rig's tick, timing and state underneath."""

from __future__ import annotations

from rich.table import Table

from agents.estimator.messages import Estimate
from agents.formats.run_state import RunState
from hardware.processes import ManagedProcess
from transport import keys


def _f(x: float | None, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt)


def _v(v: tuple[float, float] | None) -> str:
    return "-" if v is None else f"{v[0]:+.3f},{v[1]:+.3f}"


def _friction(e: Estimate | None) -> str:
    """The friction estimates "β,K_c|b,K_ω" (N·s/m, N | N·m·s/rad, N·m; docs/friction.md)."""
    if e is None:
        return "-"
    return (f"{_f(e.viscous, '.2g')},{_f(e.coulomb, '.2g')}|"
            f"{_f(e.rot_viscous, '.2g')},{_f(e.rot_coulomb, '.2g')}")


def live_table(state: RunState, children: dict[str, ManagedProcess], title: str,
               namespace: str | None = None) -> Table:
    """With ``namespace``, an agent that is not one of ``children`` (another machine's, in a
    split run or `agents watch`) is "up" while its liveliness token is."""
    table = Table(title=title, title_justify="left", expand=False)
    for col in ("agent", "tick", "phase", "ω", "ẑ_C", "J", "m", "friction β,K_c|b,K_ω", "err ω",
                "err ẑ_C", "err J", "err m", "msg/s", "stale", "lat|age p99 ms", "up"):
        table.add_column(col, justify="right")
    for a in state.agents:
        view = state.views[a]
        e = view.estimate
        err = view.errors or {}
        h = view.health
        stale = sum(n.get("stale", 0) for n in h.get("neighbours", {}).values())
        # latency from the batch's publication | the measurement's age (from its tick)
        lat, age = (h.get("latency_ms") or {}).get("p99"), (h.get("age_ms") or {}).get("p99")
        child = children.get(f"agent {a}")
        up = "yes" if child and child.running else "restarting" if child and not child.failed \
            else "no"
        if child is None and namespace is not None:
            up = "remote" if keys.alive_agent_key(namespace, a) in state.alive else "gone"
        if child and child.restarts:
            up += f" ({child.restarts}r)"
        table.add_row(
            str(a), str(e.k) if e else "-", e.phase if e else "-", _f(e.omega if e else None),
            _v(e.z_c if e else None), _f(e.J if e else None), _f(e.m if e else None),
            _friction(e), _f(err.get("omega"), ".1e"), _f(err.get("z_c"), ".1e"), _f(err.get("J"), ".1e"),
            _f(err.get("m"), ".1e"), f"{view.rate_hz:.0f}", str(stale),
            f"{_f(lat, '.1f')}|{_f(age, '.1f')}", up)
    st = state.status
    rig = children.get("hardware")
    rotors = st.get("rotor_hz")
    table.caption = (
        f"rig: tick {state.rig_k if state.rig_k is not None else '-'}  t={state.rig_t:.1f}s  "
        f"late ticks {st.get('late_ticks', '-')}  rotors "
        f"{' '.join(f'{r:.0f}' for r in rotors) if rotors else '-'} Hz  "
        f"state {st.get('state', 'running' if rig and rig.running else '-')}"
        + (f"  fault {st['fault']}" if st.get("fault") else "")
        + ("\n" + tracking_line(state) if state.desired else ""))
    return table


def tracking_line(state: RunState) -> str:
    """Closed loop: each agent's controller phase and the tracking RMS of the last 20 s ("" in
    open loop)."""
    if not state.desired:
        return ""
    modes = " ".join(f"{a}:{state.desired[a]['mode']}" if a in state.desired else f"{a}:-"
                     for a in state.agents)
    tr = state.tracking.to_dict()
    if tr["rms_v_last"] is None:
        return f"control: {modes}"
    return (f"control: {modes}  tracking (last {tr['window_s']:.0f} s) RMS |v_C − v_C^d| "
            f"{1e3 * tr['rms_v_last']:.2f} mm/s, |ω − ω^d| {1e3 * tr['rms_omega_last']:.2f} mrad/s")
