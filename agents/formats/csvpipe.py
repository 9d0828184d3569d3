"""CSV reading and writing in a helper process, so replay's main process only runs estimators.

A minute of 4 agents is 120 000 measurement rows in and as many estimate rows out; parsing and
formatting them costs about as much as a third of the estimation itself. On a machine with a
second core they overlap with it: a child process parses (and validates) the measurement CSV
ahead of the replay, another formats and writes the estimates; the main process exchanges plain
tuples with them in batches. Errors in the input come back as the same one-line `DataError`.
Children ignore SIGINT: on Ctrl-C the main process closes the writer, which flushes what it has.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Iterator, Sequence
from multiprocessing.connection import Connection
from pathlib import Path

from agents.estimator.messages import Estimate, Measurement
from agents.formats.csvfiles import DataError, EstimateWriter, Tick, read_measurement_ticks

BATCH_TICKS = 250
BATCH_ROWS = 2000


def _context() -> mp.context.BaseContext:
    # fork starts in milliseconds; replay holds no sessions or threads when the children start.
    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else "spawn")


def _read_child(path: str, agents: list[int], conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        batch = []
        for tick in read_measurement_ticks(Path(path), agents):
            batch.append((tick.t, [(a, m.f[0], m.f[1], m.vel[0], m.vel[1], m.tau)
                                   for a, m in tick.by_agent.items()]))
            if len(batch) >= BATCH_TICKS:
                conn.send(("ticks", batch))
                batch = []
        conn.send(("ticks", batch))
        conn.send(("end", None))
    except DataError as exc:
        conn.send(("error", str(exc)))
    except (BrokenPipeError, EOFError):
        pass
    finally:
        conn.close()


class BackgroundTicks:
    """Iterate the ticks of a measurement CSV parsed by a child process."""

    def __init__(self, path: Path, agents: Sequence[int]) -> None:
        ctx = _context()
        self._rx, tx = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_read_child, args=(str(path), list(agents), tx),
                                 daemon=True, name="csv-reader")
        self._proc.start()
        tx.close()

    def __iter__(self) -> Iterator[Tick]:
        k = 0
        try:
            while True:
                try:
                    kind, payload = self._rx.recv()
                except EOFError:
                    raise DataError("the CSV reader process died unexpectedly") from None
                if kind == "error":
                    raise DataError(payload)
                if kind == "end":
                    return
                for t, rows in payload:
                    yield Tick(k, t, {a: Measurement(k, t, (fx, fy), (vx, vy), tau)
                                      for a, fx, fy, vx, vy, tau in rows})
                    k += 1
        finally:
            self.close()

    def close(self) -> None:
        self._rx.close()
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=5)


def _write_child(path: str, conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        writer = EstimateWriter(fh)
        while True:
            try:
                batch = conn.recv()
            except EOFError:
                break
            if batch is None:
                break
            for row in batch:
                writer.write(Estimate(*row))


class BackgroundEstimateWriter:
    """`write(estimate)` hands rows to a child process that formats and writes the CSV."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.open("w").close()  # fail here, in one line, if the file cannot be created
        ctx = _context()
        rx, self._tx = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_write_child, args=(str(path), rx), daemon=True,
                                 name="csv-writer")
        self._proc.start()
        rx.close()
        self._batch: list[tuple] = []

    def write(self, e: Estimate) -> None:
        self._batch.append((e.agent, e.k, e.t, e.omega, e.z, e.z_c, e.J, e.m, e.v_c, e.f_mean,
                            e.eta, {}, e.phase, e.viscous, e.coulomb, e.rot_viscous,
                            e.rot_coulomb))
        if len(self._batch) >= BATCH_ROWS:
            self._tx.send(self._batch)
            self._batch = []

    def close(self) -> None:
        """Flush and wait for the file to be complete."""
        try:
            if self._batch:
                self._tx.send(self._batch)
            self._tx.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._batch = []
        self._tx.close()
        self._proc.join(timeout=60)
        if self._proc.exitcode not in (0, None):
            raise OSError(f"the estimate writer process failed (exit code {self._proc.exitcode})")
