"""The decentralized control law of Petitti et al. (ICRA 2016; the thesis's eqs. 2.3-2.4, corrected)
and its desired trajectories: pure, no I/O, no clock (docs/control.md).

``law.py``: one agent's force from its own estimates; ``trajectory.py``: the desired v_C and ω
over rig time (built-ins and CSV files)."""
