"""The emulated rig in a process of its own, as :class:`~hardware.rospo.rig.RospoRig` runs it.

Real devices are separate hardware; an emulated rig inside the hardware process would share its
interpreter lock, and the emulator's 1 kHz physics then delays the 1 kHz ESC command tick. So
the backend starts ``python -m hardware.rospo.emulated_rig`` as a child, waits until it prints
its resolved endpoints, and receives the platform's exact state from it as truth datagrams on
loopback UDP (`hardware.rospo.truth_link`). The child stops with us: SIGTERM on close, and it
watches for its parent's death (``--exit-with-parent``), so a killed hardware process leaves no
emulator behind. It runs at normal priority: raising it (``python -m
hardware.rospo.emulated_rig --priority N``: ``SCHED_FIFO`` one below the hardware process)
removed the early stops for lack of mocap frames beside a busy loop, but on a quiet 2-core
machine it took the agents' CPU (15–28 % of their ticks late instead of 1–4 %) and made more of
the 1 kHz ESC periods late (10–12 % in two runs of three), so it is not the default.

At a safety stop the backend asks :meth:`EmulatedRigProcess.health` whether the child was alive,
when it was last heard from and how long its threads waited for a CPU, to say which side missed
its deadline (`hardware.rospo.deadlines`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from hardware.rospo.config import RigConfig, RigConfigError, load_rig_config
from hardware.rospo.config_toml import rig_config_to_toml
from hardware.rospo.deadlines import CpuWaitProbe, EmulatorHealth, process_state
from hardware.rospo.truth_link import TruthDatagramError, decode_truth
from hardware.sim.load import Truth

log = logging.getLogger(__name__)

START_TIMEOUT_S = 15.0  # the child imports numpy and opens ptys; generous on a loaded machine
STOP_TIMEOUT_S = 5.0


class EmulatedProcessError(RuntimeError):
    """The emulated rig process did not come up (one line)."""


class EmulatedRigProcess:
    """A running emulated-rig child: its resolved `config`, and `truth_at` from its datagrams.

    Duck-compatible with :class:`~hardware.rospo.emulated_rig.EmulatedRig` for what the
    backend uses (`config`, `truth_at`, `closed`, `close`).
    """

    def __init__(self, config: RigConfig) -> None:
        self.requested = config
        self.config = config
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self._latest: tuple[float, Truth] | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="rospo-emulated-")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.setblocking(False)
        self._proc: subprocess.Popen[bytes] | None = None
        self._closed = False
        self._cpu: CpuWaitProbe | None = None

    def start(self) -> EmulatedRigProcess:
        """Start the child and wait until it serves (:class:`EmulatedProcessError` if not)."""
        folder = Path(self._dir.name)
        requested, resolved = folder / "requested.toml", folder / "resolved.toml"
        requested.write_text(rig_config_to_toml(self.requested), encoding="utf-8")
        port = self._sock.getsockname()[1]
        argv = [sys.executable, "-m", "hardware.rospo.emulated_rig", "--config", str(requested),
                "--write-config", str(resolved), "--truth-to", f"127.0.0.1:{port}",
                "--exit-with-parent"]
        self._proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=None)
        log.info("emulated rig process started (pid %d)", self._proc.pid)
        self._cpu = CpuWaitProbe(self._proc.pid)
        try:
            self._wait_ready()
            self.config = load_rig_config(resolved)
        except (EmulatedProcessError, RigConfigError, OSError) as exc:
            self.close()
            raise EmulatedProcessError(f"emulated rig process: {exc}") from None
        return self

    def _wait_ready(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        out = self._proc.stdout
        deadline = time.monotonic() + START_TIMEOUT_S
        buffer = b""
        while b"\nconfig: " not in b"\n" + buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise EmulatedProcessError(f"not ready within {START_TIMEOUT_S:g} s")
            readable, _, _ = select.select([out], [], [], left)
            if not readable:
                continue
            chunk = os.read(out.fileno(), 4096)
            if not chunk:
                code = self._proc.wait(timeout=STOP_TIMEOUT_S)
                raise EmulatedProcessError(f"exited with status {code} before it was ready")
            buffer += chunk
        for line in buffer.decode(errors="replace").splitlines():
            log.info("emulated rig: %s", line)

    def truth_at(self, when: float) -> Truth | None:
        """The platform's exact state at ``time.monotonic()`` instant ``when``, from the newest
        datagram (None before the first)."""
        self._drain()
        if self._latest is None:
            return None
        at, truth = self._latest
        return truth.advanced(when - at)

    def _drain(self) -> None:
        while True:
            try:
                data = self._sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. the socket closed under us
                self.rejected[f"socket error: {exc}"] += 1
                return
            try:
                at, truth = decode_truth(data)
            except TruthDatagramError as exc:
                self.rejected[str(exc)] += 1
                if sum(self.rejected.values()) == 1:
                    log.warning("truth datagram rejected: %s (further ones only counted)", exc)
                continue
            self.received += 1
            if self._latest is None or at >= self._latest[0]:
                self._latest = (at, truth)

    def sample(self, now: float) -> None:
        """Keep the child's CPU waits up to date (cheap, at most every 0.1 s; the rig's tick)."""
        if self._cpu is not None and not self._closed:
            self._cpu.sample(now)

    def health(self, now: float, window_s: float) -> EmulatorHealth:
        """What a stop reason says of the child at ``time.monotonic()`` instant ``now``: alive
        or its exit status, its newest truth datagram's age, and the longest a thread of it
        waited for a CPU over the last ``window_s``."""
        self._drain()
        proc = self._proc
        code = proc.poll() if proc is not None else None
        heard = now - self._latest[0] if self._latest is not None else None
        wait = self._cpu.waited_s(now, window_s) if self._cpu is not None and code is None \
            else None
        state = process_state(proc.pid) if proc is not None and code is None else None
        return EmulatorHealth(self.pid, code, heard, wait, state)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop the child (SIGTERM, then SIGKILL) and release the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    log.warning("emulated rig process did not stop: killing it")
                    proc.kill()
                    proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        self._sock.close()
        with contextlib.suppress(OSError):
            self._dir.cleanup()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None


def start_emulated_process(config: RigConfig) -> EmulatedRigProcess:
    """Start the emulated rig of ``config`` in its own process; returns once it serves."""
    return EmulatedRigProcess(config).start()
