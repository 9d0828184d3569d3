"""Fault sweeps (agents.apps.sweep and the modules it runs, `agents sweep`): a tiny grid in real
worker processes, resuming, failures, determinism, realised loss, CSV input, plots and the README;
workers that load no command-line machinery; one meaning for an estimator choice, on the command
line and in a sweep cell."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
import typer
from png_check import assert_png
from typer.testing import CliRunner

from agents.apps import cli_options
from agents.apps.cli_sweep import sweep
from agents.apps.sweep import run_sweep
from agents.apps.sweep_stats import tolerated
from agents.formats.csvfiles import write_measurements, write_truth
from agents.formats.sweep_store import COLUMNS, read_rows
from agents.runtime.estimator_choice import CONSENSUS_CHOICES
from agents.runtime.scoring import QUANTITIES
from agents.runtime.simulate import simulate_load
from agents.runtime.sweep_cell import ConvergenceTracker
from agents.runtime.sweep_grid import CsvInput, SimulatedInput, SweepError, SweepSpec, cell_id
from agents.runtime.targets import NOISY_TARGETS
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport.fault_spec import FaultSpecError

SECONDS = 3.0
RATE = 500
LINE4_LINKS = 6  # directed links of line4
GRID = SweepSpec(drops=(0.0, 0.2), delays_s=(0.0, 0.01), seeds=(1, 2),
                 input=SimulatedInput(duration_s=SECONDS), window_s=1.0)
VOLATILE = ("wall_s", "worker")  # the only columns allowed to differ between identical runs
RESULTS = [c for c in COLUMNS if c.startswith(("rms_", "last_", "conv_"))] + [
    "sent", "delivered", "dropped", "duplicated", "stale", "loss", "delay_p50_ms",
    "delay_p95_ms", "delay_p99_ms", "ticks"]


def stable(row: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in row.items() if k not in VOLATILE}


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object, list]:
    out = tmp_path_factory.mktemp("grid")
    calls: list[tuple[int, int]] = []
    result = run_sweep(GRID, out, workers=2, progress=lambda d, n: calls.append((d, n)))
    return out, result, calls


def test_every_cell_runs_in_worker_processes_and_is_written(grid) -> None:
    out, result, calls = grid
    assert (result.total, result.ran, result.skipped, result.failed) == (8, 8, 0, 0)
    assert calls == [(i, 8) for i in range(9)]
    rows = read_rows(out / "runs.csv")
    assert len(rows) == 8
    assert {(r["drop"], r["delay_ms"], r["seed"]) for r in rows.values()} == {
        (repr(p), repr(d), str(s)) for p in (0.0, 0.2) for d in (0.0, 10.0) for s in (1, 2)}
    workers = {r["worker"] for r in rows.values()}
    assert str(os.getpid()) not in workers
    assert len(workers) == 2  # both worker processes took cells
    for r in rows.values():
        assert r["error"] == ""
        assert int(r["ticks"]) == SECONDS * RATE
        summary = json.loads((out / "runs" / f"{r['cell_id']}.json").read_text())
        assert summary["sweep"]["cell_id"] == r["cell_id"]
        assert summary["ticks"] == SECONDS * RATE
        assert summary["config"]["faults"]["default"]["drop"] == float(r["drop"])
        assert summary["config"]["faults"]["seed"] == int(r["seed"])
        assert set(summary["agents"]) == {"1", "2", "3", "4"}
        assert set(summary["links"]) == {"1->2", "2->1", "2->3", "3->2", "3->4", "4->3"}
        assert sum(s["dropped"] for s in summary["links"].values()) == int(r["dropped"])
        # The row's error is the worst agent's, as in the per-agent summary.
        worst = max(a["rms"]["omega"] for a in summary["agents"].values())
        assert float(r["rms_omega"]) == pytest.approx(worst, rel=1e-12)
    meta = json.loads((out / "sweep.json").read_text())
    assert sorted(meta["cells"]) == sorted(rows)
    assert meta["spec"]["drops"] == [0.0, 0.2]


def test_ideal_network_cells_estimate_omega_within_target(grid) -> None:
    rows = read_rows(grid[0] / "runs.csv").values()
    ideal = [r for r in rows if r["drop"] == "0.0" and r["delay_ms"] == "0.0"]
    assert len(ideal) == 2
    for r in ideal:
        assert float(r["rms_omega"]) < NOISY_TARGETS["omega"]
        assert 0 < float(r["conv_omega_s"]) < SECONDS
        assert int(r["dropped"]) == 0 and int(r["delivered"]) == int(r["sent"])


def test_realised_loss_and_delay_match_the_configured_ones(grid) -> None:
    for r in read_rows(grid[0] / "runs.csv").values():
        p, sent, dropped = float(r["drop"]), int(r["sent"]), int(r["dropped"])
        assert sent == SECONDS * RATE * LINE4_LINKS
        assert int(r["delivered"]) == sent - dropped
        sigma = math.sqrt(p * (1 - p) / sent)
        assert abs(dropped / sent - p) <= 4 * sigma  # p = 0: exactly none
        assert float(r["loss"]) == pytest.approx(dropped / sent)
        delay = float(r["delay_ms"])
        for q in ("p50", "p99"):  # histogram bins are ±0.6 % wide
            assert float(r[f"delay_{q}_ms"]) == pytest.approx(delay, rel=0.01, abs=1e-9)


def test_identical_cells_give_identical_rows_and_seeds_matter(grid, tmp_path: Path) -> None:
    first = read_rows(grid[0] / "runs.csv")
    # One cell of the grid again, in a sweep of its own (and one worker): same id, same row.
    alone = replace(GRID, drops=(0.2,), delays_s=(0.01,), seeds=(2,))
    result = run_sweep(alone, tmp_path, workers=1, plots=False)
    (row,) = result.rows
    assert row["cell_id"] in first
    assert stable(row) == stable(first[row["cell_id"]])
    other_seed = [r for r in first.values()
                  if (r["drop"], r["delay_ms"], r["seed"]) == ("0.2", "10.0", "1")]
    assert other_seed[0]["dropped"] != row["dropped"]


def test_a_rerun_skips_finished_cells_and_redoes_only_lost_ones(grid, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    shutil.copytree(grid[0], out)
    before = read_rows(out / "runs.csv")
    ids = sorted(before)

    def mtimes() -> dict[str, int]:
        return {i: (out / "runs" / f"{i}.json").stat().st_mtime_ns for i in ids}

    stamps = mtimes()
    again = run_sweep(GRID, out, workers=2, plots=False)
    assert (again.ran, again.skipped, again.failed) == (0, 8, 0)
    assert mtimes() == stamps
    assert {k: stable(v) for k, v in read_rows(out / "runs.csv").items()} == \
        {k: stable(v) for k, v in before.items()}

    # What a killed sweep leaves: a cell whose summary never made it, a torn last line.
    lost = ids[3]
    (out / "runs" / f"{lost}.json").unlink()
    with (out / "runs.csv").open("a") as fh:
        fh.write(f"{ids[0][:8]}")
    resumed = run_sweep(GRID, out, workers=2, plots=False)
    assert (resumed.ran, resumed.skipped, resumed.failed) == (1, 7, 0)
    after = read_rows(out / "runs.csv")
    assert sorted(after) == ids
    assert stable(after[lost]) == stable(before[lost])
    assert (out / "runs" / f"{lost}.json").is_file()
    assert {i: t for i, t in mtimes().items() if i != lost} == \
        {i: t for i, t in stamps.items() if i != lost}
    with (out / "runs.csv").open(newline="") as fh:
        table = list(csv.reader(fh))
    assert table[0] == list(COLUMNS)
    assert len(table) == 9 and all(len(line) == len(COLUMNS) for line in table)


def test_a_failing_cell_is_recorded_and_retried_while_others_run(tmp_path: Path) -> None:
    spec = SweepSpec(estimators=("default", "default:consensus_order=9"),
                     input=SimulatedInput(duration_s=2.0), window_s=1.0)
    result = run_sweep(spec, tmp_path, workers=2, plots=False)
    assert (result.total, result.ran, result.failed) == (2, 2, 1)
    rows = {r["estimator"]: r for r in result.rows}
    bad, good = rows["default:consensus_order=9"], rows["default"]
    assert "consensus_order" in bad["error"] and "\n" not in bad["error"]
    assert bad["rms_omega"] == "" and good["error"] == ""
    assert int(good["ticks"]) == 1000
    assert not (tmp_path / "runs" / f"{bad['cell_id']}.json").exists()
    readme = (tmp_path / "README.md").read_text()
    assert "## Failed runs" in readme and bad["cell_id"] in readme
    again = run_sweep(spec, tmp_path, workers=1, plots=False)
    assert (again.ran, again.skipped, again.failed) == (1, 1, 1)
    assert len(read_rows(tmp_path / "runs.csv")) == 2
    with pytest.raises(SweepError, match="consensus_order"):
        spec.check_estimators()


def test_a_worker_killed_from_outside_does_not_stop_the_sweep(tmp_path: Path) -> None:
    spec = SweepSpec(drops=(0.0, 0.1, 0.2), input=SimulatedInput(duration_s=1.0),
                     window_s=0.5)
    killed: list[int] = []

    def kill_first_worker(done: int, total: int) -> None:
        if done == 1:  # between cells: the one worker is idle, the next cell not yet sent
            (row,) = read_rows(tmp_path / "runs.csv").values()
            killed.append(int(row["worker"]))
            os.kill(killed[0], signal.SIGKILL)

    result = run_sweep(spec, tmp_path, workers=1, progress=kill_first_worker, plots=False)
    assert killed and result.total == len(result.rows) == 3
    # The cell sent to the dead pool fails (or is resent, if the pool was seen broken first).
    assert result.failed <= 1
    assert all("worker process died" in r["error"] for r in result.rows if r["error"])
    assert {r["worker"] for r in result.rows if not r["error"]} - {str(killed[0])}
    again = run_sweep(spec, tmp_path, workers=1, plots=False)
    assert (again.ran, again.failed) == (result.failed, 0)


def test_plots_are_pngs_and_the_readme_links_them(grid) -> None:
    out = grid[0]
    readme = (out / "README.md").read_text()
    links = re.findall(r"\]\((plots/[^)]+\.png)\)", readme)
    assert sorted(links) == sorted([f"plots/error_{q}.png" for q in QUANTITIES]
                                   + ["plots/convergence.png"])
    for link in links:
        assert_png(out / link)
    assert "Tolerated loss rate" in readme and "Tolerated delay" in readme
    assert "| ω | 0.008 rad/s |" in readme
    assert "cells: 8; with results: 8; failed: 0" in readme


@pytest.mark.slow
def test_variants_get_their_own_plots(tmp_path: Path) -> None:
    spec = SweepSpec(drops=(0.0, 0.1), estimators=("default", "default:consensus_order=1"),
                     input=SimulatedInput(duration_s=2.0), window_s=1.0)
    result = run_sweep(spec, tmp_path, workers=2)
    assert result.failed == 0
    names = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert names == sorted(f"{stem}__estimator_default{suffix}.png"
                           for stem in [f"error_{q}" for q in QUANTITIES] + ["convergence"]
                           for suffix in ("", "_consensus_order=1"))
    readme = (tmp_path / "README.md").read_text()
    assert "## estimator default\n" in readme and "## estimator default:consensus_order=1" in readme


def test_csv_input_gives_the_simulated_results_and_is_keyed_by_content(grid,
                                                                       tmp_path: Path) -> None:
    topo = load_topology("line4")
    run = simulate_load(LoadParams.rospo(), topo.agents, duration_s=SECONDS, rate_hz=RATE)
    meas, truth = tmp_path / "meas.csv", tmp_path / "truth.csv"
    with meas.open("w") as fh:
        write_measurements(fh, run.ticks)
    with truth.open("w") as fh:
        write_truth(fh, topo.agents, run.truths)
    spec = replace(GRID, drops=(0.2,), delays_s=(0.0,), seeds=(1,), input=CsvInput(meas, truth))
    result = run_sweep(spec, tmp_path / "a", workers=1, plots=False)
    (row,) = result.rows
    assert row["error"] == "" and row["input"] == "meas.csv + truth.csv"
    simulated = [r for r in read_rows(grid[0] / "runs.csv").values()
                 if (r["drop"], r["delay_ms"], r["seed"]) == ("0.2", "0.0", "1")]
    # Noise-free simulation and its CSV (floats written exactly) replay identically.
    assert {c: row[c] for c in RESULTS} == {c: simulated[0][c] for c in RESULTS}

    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(meas, moved / "m.csv")
    shutil.copy(truth, moved / "t.csv")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    again = run_sweep(replace(spec, input=CsvInput(moved / "m.csv", moved / "t.csv")),
                      tmp_path / "b", workers=1, plots=False)
    assert (again.ran, again.skipped) == (0, 1)


def test_an_input_that_fails_fails_every_cell_without_stopping(tmp_path: Path) -> None:
    meas = tmp_path / "meas.csv"
    meas.write_text("t,agent,fx,fy,vx,vy\n0.0,1,0,0,0,0\n")
    truth = tmp_path / "truth.csv"
    truth.write_text("t\n")
    spec = SweepSpec(drops=(0.0, 0.1), input=CsvInput(meas, truth))
    result = run_sweep(spec, tmp_path / "out", workers=1)
    assert (result.total, result.failed) == (2, 2)
    assert all("DataError" in r["error"] for r in result.rows)
    assert (tmp_path / "out" / "README.md").is_file()


def test_convergence_time_is_the_start_of_the_final_stretch_within_target() -> None:
    tracker = ConvergenceTracker({"omega": 0.01}, tau_s=1e-9)  # no smoothing
    for t, err in [(0.0, None), (1.0, 0.005), (2.0, 0.02), (3.0, 0.004), (4.0, 0.003)]:
        tracker.add(t, {"omega": err})
    assert tracker.time("omega") == 3.0
    tracker.add(5.0, {"omega": None})
    assert tracker.time("omega") is None
    smooth = ConvergenceTracker({"omega": 0.01}, tau_s=0.5)
    for k in range(1000):  # one noisy tick in ten over the bound does not reset
        smooth.add(k * 0.002, {"omega": 0.02 if k % 10 == 5 else 0.004})
    assert smooth.time("omega") == 0.0


def test_tolerated_is_the_largest_value_up_to_which_every_median_is_within() -> None:
    assert tolerated([(0.0, 1.0), (0.1, 2.0), (0.2, 5.0), (0.3, 2.0)], 3.0) == 0.1
    assert tolerated([(0.0, 4.0), (0.1, 2.0)], 3.0) is None
    assert tolerated([(0.0, 1.0), (0.1, math.nan)], 3.0) == 0.0
    assert tolerated([(0.0, 1.0), (0.1, 3.0)], 3.0) == 0.1


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"drops": (1.5,)}, "drop: expected a number in"),
    ({"drops": (0.1, 0.1)}, "given twice"),
    ({"delays_s": (-0.01,)}, "delay"),
    ({"seeds": ()}, "seed: give at least one"),
    ({"seeds": (1.5,)}, "seed: expected an integer"),
    ({"estimators": ("fast",)}, "unknown preset 'fast'"),
    ({"estimators": ("default:nope=1",)}, "no parameter 'nope'"),
    ({"estimators": ("default:consensus_order=two",)}, "expected int"),
    ({"estimators": ("default", " default ")}, "given twice"),
    ({"estimators": ("default:consensus=second-order",)}, "consensus must be balanced"),
    ({"distributions": ("cauchy",)}, "distribution"),
    ({"input": SimulatedInput(duration_s=0.0)}, "duration"),
    ({"window_s": 0.0}, "window"),
    ({"targets": {"omega": 1.0}}, "targets"),
])
def test_bad_specs_are_rejected_in_one_line(kwargs: dict, message: str) -> None:
    with pytest.raises(SweepError, match=message) as info:
        SweepSpec(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("preset", ["default", "thesis"])
@pytest.mark.parametrize("consensus", CONSENSUS_CHOICES)
def test_a_consensus_choice_means_the_same_on_the_command_line_and_in_a_sweep_cell(
        preset: str, consensus: str) -> None:
    """`--estimator P --consensus C` and the sweep variant `P:consensus=C` build one configuration
    (centroid balancing only with "balanced"), and a variant spelling out what the choice implies
    is the same cell."""
    cli = cli_options.estimator_config(preset, 250.0, consensus)
    spec = SweepSpec(estimators=(f"{preset}:consensus={consensus}",), rate_hz=250.0)
    (cell,) = spec.cells()
    assert cell.config(spec.rate_hz) == cli
    assert cli.consensus == consensus and cli.centroid_balance == (consensus == "balanced")
    balance = str(consensus == "balanced").lower()
    (explicit,) = replace(spec, estimators=(
        f"{preset}:centroid_balance={balance}:consensus={consensus}",)).cells()
    context = {"rate_hz": spec.rate_hz}
    assert cell_id(explicit, context) == cell_id(cell, context)


def test_a_variant_without_consensus_is_the_preset_as_the_command_line_builds_it() -> None:
    (cell,) = SweepSpec(estimators=("thesis",)).cells()
    assert cell.config(500.0) == cli_options.estimator_config("thesis", 500.0)
    (cell,) = SweepSpec(estimators=("default:consensus_order=3",)).cells()
    assert cell.config(500.0) == replace(cli_options.estimator_config("default", 500.0),
                                         consensus_order=3)


def test_sweep_workers_load_no_command_line_machinery(tmp_path: Path) -> None:
    """A worker process imports the worker module and runs cells: neither that nor a cell pulls
    in typer, rich (the CLI's) or matplotlib (the plots'). Checked in a fresh interpreter, as a
    spawned worker starts."""
    code = textwrap.dedent("""
        import sys
        from agents.apps.sweep_worker import run_task
        from agents.runtime.sweep_cell import CellTask
        from agents.runtime.sweep_grid import SimulatedInput, SweepSpec
        from topologies import load_topology

        spec = SweepSpec(drops=(0.1,), input=SimulatedInput(duration_s=0.2), window_s=0.1)
        topo = load_topology(spec.topology)
        (cell,) = spec.cells()
        task = CellTask("0123456789abcdef", cell, (topo.name, topo.agents, topo.edges),
                        spec.input, spec.input.describe(), spec.rate_hz, spec.window_s,
                        spec.reorder, tuple(spec.targets.items()))
        outcome = run_task(task)
        assert outcome.row["error"] == "", outcome.row["error"]
        loaded = {m.partition(".")[0] for m in sys.modules}
        print(sorted(loaded & {"typer", "click", "rich", "matplotlib"}))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_run_sweep_rejects_what_cannot_run_at_all(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="4 contact points"):
        run_sweep(SweepSpec(topology="ring:5"), tmp_path)
    with pytest.raises(SweepError, match="workers"):
        run_sweep(SweepSpec(), tmp_path, workers=0)


def _cli() -> typer.Typer:
    app = typer.Typer()
    app.command()(sweep)
    return app


def test_cli_sweep_runs_a_grid(tmp_path: Path) -> None:
    res = CliRunner().invoke(_cli(), [
        "--drop", "0,30%", "--delay", "0", "--seeds", "1", "--duration", "2s", "--window", "1s",
        "--workers", "1", "--no-plots", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    rows = read_rows(tmp_path / "runs.csv").values()
    assert sorted(r["drop"] for r in rows) == ["0.0", "0.3"]
    assert "Tolerated loss rate" in (tmp_path / "README.md").read_text()
    assert not (tmp_path / "plots").exists()


@pytest.mark.parametrize(("args", "error", "message"), [
    (["--drop", "0,2"], FaultSpecError, "--drop"),
    (["--drop", "0,,0.1"], FaultSpecError, "--drop: expected a comma-separated list"),
    (["--delay", "10 parsecs"], FaultSpecError, "--delay"),
    (["--burst", "0.1,x"], FaultSpecError, "--burst"),
    (["--seeds", "0"], SweepError, "--seeds"),
    (["--input", "m.csv"], SweepError, "--input needs --truth"),
    (["--input", "m.csv", "--truth", "t.csv", "--noise", "0.1"], SweepError, "--noise"),
    (["--estimator", "default:consensus_order=0"], SweepError, "consensus_order"),
])
def test_cli_sweep_bad_values_raise_one_line_errors(tmp_path: Path, args: list[str],
                                                    error: type, message: str) -> None:
    res = CliRunner().invoke(_cli(), [*args, "--out", str(tmp_path / "x")])
    assert isinstance(res.exception, error), res.output
    assert message in str(res.exception) and "\n" not in str(res.exception)
    assert not (tmp_path / "x").exists()
