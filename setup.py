"""Build hook: compile the hot paths with mypyc (metadata stays in pyproject.toml; this only adds
extension modules): the estimator and the agent runtime with its delivery queues, an agent process's
receive, step and publish path (inbox, codec, wire format, latency histogram, the process loop), and
the physics the simulated rig runs every tick (load, platform, excitation, forces, allocation,
pose velocity).

The same type-annotated Python, compiled to C: faster replay and less CPU per live agent (the
README's "How fast" and "Live" give the figures), with byte-identical output
(tests/test_compiled_build.py). The .py
files ship too, and Python uses them wherever the compiled modules are missing, so the build
falls back to pure Python, with a warning, when mypyc or a C compiler is not there. It is
skipped on purpose for editable installs (a compiled module next to its source would shadow
every edit) and with ROSPO_PURE_PYTHON=1.
"""

from __future__ import annotations

import os
import sys
from glob import glob

from setuptools import setup

HOT = [*sorted(glob("agents/estimator/*.py")), "agents/runtime/agent_runtime.py",
       "agents/runtime/latency.py", "transport/delivery.py", "agents/apps/agent_process.py",
       "agents/formats/wire.py", "transport/inbox.py", "transport/bridge.py", "transport/codec.py",
       "transport/validators.py", "transport/checks.py",
       # The simulated rig's physics, which it runs every tick. Not hardware/backend.py nor
       # hardware/sim/rig.py: they take the agents' commands apart, and compiled, a command of
       # the wrong type would raise a TypeError at the call instead of their CommandError.
       "hardware/sim/load.py", "hardware/sim/platform.py", "hardware/sim/excitation.py",
       "hardware/forces.py", "hardware/allocation.py", "hardware/pose_velocity.py"]
# Not transport/faults.py: compiled frozen dataclasses cannot be pickled (mypyc/mypyc#1213), and
# a sweep started with the spawn method (macOS) pickles fault plans.


def compiled_extensions() -> list:
    if os.environ.get("ROSPO_PURE_PYTHON") == "1":
        print("rospo-agents: ROSPO_PURE_PYTHON=1, building pure Python", file=sys.stderr)
        return []
    if "editable_wheel" in sys.argv:
        print("rospo-agents: editable install, building pure Python", file=sys.stderr)
        return []
    try:
        from mypyc.build import mypycify

        # numpy, zenoh and msgpack ship no type stubs: calls into them stay dynamic
        extensions = mypycify(["--ignore-missing-imports", *HOT], opt_level="3")
    except (Exception, SystemExit) as exc:  # no mypy, or a type error (mypy exits)
        print(f"rospo-agents: WARNING: not compiling the estimator ({exc}); pure Python, "
              f"about 3x slower replay", file=sys.stderr)
        return []
    for ext in extensions:
        ext.optional = True  # no C compiler: install the pure-Python modules instead
    return extensions


setup(ext_modules=compiled_extensions())
