"""Child processes of `agents up`: start, watch, restart, and stop them without leaving orphans.

Children are started in their own session (Ctrl-C in the terminal reaches only the supervisor,
which then stops them in order) with `subprocess` and no `preexec_fn`, so the fork is the C-level
fork+exec that is safe after Zenoh's threads exist. A child learns its supervisor's pid from
ROSPO_PARENT_PID and stops on its own when it finds itself reparented (the supervisor died).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

PARENT_ENV = "ROSPO_PARENT_PID"


def supervisor_gone() -> bool:
    """In a child of `agents up`: whether its supervisor (ROSPO_PARENT_PID) has died, i.e. the
    child has been reparented. Always False outside `agents up`."""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return False
    return os.getppid() != int(parent)


@dataclass
class ManagedProcess:
    """One child: its command, its current Popen, its restart history."""

    name: str
    argv: list[str]
    log_path: Path | None = None
    max_restarts: int = 3
    restarts: int = 0
    proc: subprocess.Popen | None = None
    exits: list[tuple[float, int]] = field(default_factory=list)
    failed: bool = False
    _log_fh: object = None

    def start(self) -> None:
        # PYTHONSAFEPATH (3.11+): `python -m` must not put the working directory first on the
        # path, or a run started from a checkout would import its .py files instead of the
        # installed, compiled estimator (setup.py).
        env = dict(os.environ, **{PARENT_ENV: str(os.getpid()), "PYTHONSAFEPATH": "1"})
        out = subprocess.DEVNULL
        if self.log_path is not None:
            env.setdefault("ROSPO_LOG", "INFO")
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_fh = self.log_path.open("ab")
            out = self._log_fh  # type: ignore[assignment]
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=out,
                                     stderr=subprocess.STDOUT, start_new_session=True, env=env)
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def poll_exit(self) -> int | None:
        """The exit code if the child has exited since the last call, else None."""
        if self.proc is None:
            return None
        code = self.proc.poll()
        if code is None:
            return None
        self.exits.append((time.time(), code))
        self.proc = None
        return code

    def signal(self, sig: signal.Signals) -> None:
        if self.running:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)  # type: ignore[union-attr]

    def close_log(self) -> None:
        if self._log_fh is not None:
            self._log_fh.close()  # type: ignore[attr-defined]
            self._log_fh = None


def describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


async def stop_all(children: Sequence[ManagedProcess], *, grace_s: float = 1.0,
                   term_s: float = 0.5) -> None:
    """After the stop message: wait `grace_s` for the children to leave, then SIGTERM, wait
    `term_s`, then SIGKILL and reap. Never returns with a child still running."""
    for sig, wait in ((None, grace_s), (signal.SIGTERM, term_s), (signal.SIGKILL, 5.0)):
        if sig is not None:
            for c in children:
                if c.running:
                    log.warning("%s did not stop: sending %s", c.name, sig.name)
                    c.signal(sig)
        deadline = time.monotonic() + wait
        while any(c.running for c in children) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        if not any(c.running for c in children):
            break
    for c in children:
        if c.proc is not None:
            c.proc.wait()
        c.close_log()


def cli_argv(*args: str) -> list[str]:
    """`agents <args>` run with this interpreter (works from a checkout and an install)."""
    return [sys.executable, "-m", "agents", *args]
