"""Reports (agents.apps.report, `agents report`): from a recording written with the Recorder, from a
run summary, from a sweep directory; bad sources."""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import pytest
import typer
from png_check import assert_png
from typer.testing import CliRunner

from agents.apps.cli_sweep import report
from agents.apps.report import make_report
from agents.apps.report_data import (
    ReportError,
    link_series,
    phase_segments,
    read_run,
    thin,
    windowed_loss,
)
from agents.apps.sweep import run_sweep
from agents.estimator import preset
from agents.formats.recording import Recorder
from agents.formats.summary import estimate_dict
from agents.runtime.replay import replay
from agents.runtime.scoring import QUANTITIES, estimate_errors
from agents.runtime.simulate import simulate_load
from agents.runtime.sweep_grid import SimulatedInput, SweepError, SweepSpec
from hardware.sim.load import LoadParams
from topologies import load_topology
from transport import codec, keys
from transport.faults import FaultPlan, LinkFaults
from transport.link_model import LinkModel

NS = "rospo"
SECONDS = 3.0
RATE = 500
HEALTH_DROP = 0.2


def linked_pngs(page: Path) -> list[Path]:
    return [page.parent / m for m in re.findall(r"\]\(([^)]+\.png)\)", page.read_text())]


def table_row(page: Path, first_cell: str, after: str) -> list[str]:
    """Cells of the first table row starting with `first_cell` after the line containing
    `after`."""
    text = page.read_text()
    section = text[text.index(after):]
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] == first_cell:
            return cells
    raise AssertionError(f"no row {first_cell!r} after {after!r}")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    """A 3 s run of the simulated load on line4 with 5 % loss and 4 ms delay, recorded as a live run would be:
    truth and measurements every tick, every agent's estimate, status at 10 Hz, the summary."""
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    topo = load_topology("line4")
    sim = simulate_load(LoadParams.rospo(), topo.agents, duration_s=SECONDS, rate_hz=RATE,
                        vel_noise_std=0.0005, seed=3)
    plan = FaultPlan(default=LinkFaults(drop=0.05, delay=0.004), seed=1)
    estimates = []
    result = replay(sim.ticks, topo, preset("default"), plan=plan, on_estimate=estimates.append)
    config = {"topology": "line4", "graph": topo.to_dict(), "rate_hz": RATE, "seed": 1,
              "faults": plan.to_dict(), "rig": "sim"}
    base_ns = 1_700_000_000_000_000_000
    per_tick = iter(estimates)
    # the agents' health reports carry their incoming links' counters, as live agents send them
    # every 0.2 s: here from the fault model itself, on a 20 % loss plan of its own
    health_plan = FaultPlan(default=LinkFaults(drop=HEALTH_DROP), seed=4)
    incoming = {i: {j: LinkModel(health_plan, j, i) for j in topo.neighbours(i)}
                for i in topo.agents}
    with Recorder(path, config) as rec:
        for tick, tr in zip(sim.ticks, sim.truths):
            ns = base_ns + int(tick.t * 1e9)
            # z and z_C left out: the report derives them from the contacts.
            rec.write(keys.truth_key(NS), "truth", {
                "v": 1, "k": tick.k, "t": tick.t, "p_c": list(tr.p_c), "theta": tr.theta,
                "v_c": list(tr.v_c), "omega": tr.omega,
                "contacts": [list(c) for c in tr.contacts], "m": tr.m, "J": tr.J}, ns)
            for a, m in tick.by_agent.items():
                rec.write(keys.meas_key(NS, a), "meas", {
                    "v": 1, "k": m.k, "t": m.t, "f": list(m.f), "vel": list(m.vel),
                    "tau": 0.0}, ns)
            for _ in topo.agents:
                e = next(per_tick)
                msg = {"v": 1, "k": e.k, "t": e.t, **estimate_dict(e), "lat_ms": 0.4,
                       "stale": tick.k % 3}
                links = incoming[e.agent]
                for link in links.values():
                    link.transmit(tick.t)
                if tick.k % 100 == 99:
                    msg["health"] = {"links": {f"{j}->{e.agent}": link.stats().to_dict()
                                               for j, link in links.items()}}
                rec.write(keys.estimate_key(NS, e.agent), "estimate", msg, ns + 300_000)
            if tick.k % 50 == 0:
                status = codec.example("status")
                status.update(k=tick.k, t=tick.t, armed=tick.k > 500)
                rec.write(keys.status_key(NS), "status", status, ns)
        # A malformed estimate (no phase): left out of the report and counted.
        bad = {"v": 1, "k": 0, "t": 0.0, **estimate_dict(estimates[0])}
        del bad["phase"]
        rec.write(keys.estimate_key(NS, 1), "estimate", bad, base_ns)
        rec.close({"ticks": result.ticks,
                   "links": {k: s.to_dict() for k, s in result.links.items()}})
    return path, sim, result


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep")
    spec = SweepSpec(drops=(0.0, 0.2), input=SimulatedInput(duration_s=2.0), window_s=1.0)
    assert run_sweep(spec, out, workers=1, plots=False).failed == 0
    return out


@pytest.mark.slow
def test_report_from_a_recording(recording, tmp_path: Path) -> None:
    path, sim, result = recording
    page = make_report(path, tmp_path)
    assert page == tmp_path / "report.md"
    pngs = linked_pngs(page)
    expected = {f"estimate_{q}.png" for q in QUANTITIES} | {
        "errors.png", "consensus.png", "phases.png", "network.png", "measurements.png",
        "status.png", "links.png", "links_over_time.png"}
    assert {p.name for p in pngs} == expected
    assert set(tmp_path.glob("*.png")) == set(pngs)
    for png in pngs:
        assert_png(png)

    text = page.read_text()
    assert "1 recorded message(s) left out: estimate: missing field 'phase'" in text
    # The final table: each agent's last estimate, its errors against the truth of its tick.
    for pos, (agent, est) in enumerate(sorted(result.final.items())):
        row = table_row(page, str(agent), "## Final estimates")
        assert row[1] == est.phase == "centroid"  # ω known, ẑ_i not yet after 3 s
        assert float(row[2]) == pytest.approx(est.omega, rel=1e-3)
        assert row[3] == "—"
        errors = estimate_errors(est, sim.truths[est.k], pos)
        err_row = table_row(page, str(agent), "Errors at the last tick")
        for q, cell in zip(QUANTITIES, err_row[1:]):
            if errors[q] is None:
                assert cell == "—"
            else:
                assert float(cell) == pytest.approx(errors[q], rel=5e-3)
    link = table_row(page, "1->2", "## Links")
    stats = result.links["1->2"]
    assert (int(link[1]), int(link[3])) == (stats.sent, stats.dropped)
    assert "| faults | default: delay 4 ms, drop 5% |" in text
    assert "| topology | line4 |" in text


def test_recording_is_read_whole_and_derived_truth_is_exact(recording) -> None:
    path, sim, _ = recording
    run = read_run(path)
    assert run.agents == [1, 2, 3, 4]
    assert len(run.truth) == SECONDS * RATE
    assert all(len(run.estimates[a]) == SECONDS * RATE for a in run.agents)
    assert len(run.status) == SECONDS * RATE / 50
    assert run.rejects.total == 1
    assert run.summary is not None and "1->2" in run.summary["links"]
    k = 1234
    derived = run.truth[k]
    for got, want in zip(derived.z, sim.truths[k].z, strict=True):
        assert got == pytest.approx(want, abs=1e-12)
    assert derived.z_c == pytest.approx(sim.truths[k].z_c, abs=1e-12)


@pytest.mark.slow
def test_link_statistics_over_time_follow_the_counters(recording) -> None:
    path, _, _ = recording
    series = link_series(read_run(path))
    assert set(series) == {"1->2", "2->1", "2->3", "3->2", "3->4", "4->3"}
    for name, points in series.items():
        # one report every 100 ticks of the 3 s run, cumulative counters
        assert len(points) == int(SECONDS * RATE) // 100, name
        assert [p[1]["sent"] for p in points] == [100 * (n + 1) for n in range(len(points))]
        t, loss = windowed_loss(points)
        assert len(t) == len(points) - 1 and t == sorted(t)
        dropped = points[-1][1]["dropped"] - points[0][1]["dropped"]
        # the windows add up to the counters, and the realised loss is the plan's
        assert sum(r * 100 for r in loss) == pytest.approx(dropped)
        n = 100 * len(loss)
        assert abs(dropped / n - HEALTH_DROP) < 4 * (HEALTH_DROP * (1 - HEALTH_DROP) / n) ** 0.5
    # a restarted agent's counters start again: that window is unknown, not negative
    restarted = [(0.0, {"sent": 500, "dropped": 90}), (0.2, {"sent": 100, "dropped": 20}),
                 (0.4, {"sent": 200, "dropped": 45})]
    rates = windowed_loss(restarted)[1]
    assert math.isnan(rates[0]) and rates[1] == pytest.approx(0.25)


def test_a_torn_recording_still_gives_a_report(recording, tmp_path: Path) -> None:
    path = recording[0]
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) * 2 // 3])
    page = make_report(torn, tmp_path / "out")
    assert "estimate_omega.png" in page.read_text()
    run = read_run(torn)
    assert 0 < len(run.truth) < SECONDS * RATE
    assert run.summary is None  # the summary was at the end


def test_report_from_a_summary(sweep_dir: Path, tmp_path: Path) -> None:
    summary_path = next((sweep_dir / "runs").glob("*.json"))
    summary = json.loads(summary_path.read_text())
    page = make_report(summary_path, tmp_path)
    pngs = linked_pngs(page)
    assert sorted(p.name for p in pngs) == ["final_errors.png", "links.png"]
    for png in pngs:
        assert_png(png)
    for agent, entry in summary["agents"].items():
        row = table_row(page, agent, "## Final estimates")
        assert row[1] == entry["estimate"]["phase"]
        assert float(row[2]) == pytest.approx(entry["estimate"]["omega"], rel=1e-3)
    link = table_row(page, "2->3", "## Links")
    assert int(link[1]) == summary["links"]["2->3"]["sent"]


def test_report_from_a_summary_without_truth_or_links(tmp_path: Path) -> None:
    src = tmp_path / "summary.json"
    src.write_text(json.dumps({"config": {"topology": "line4"}, "ticks": 10, "agents": {
        "1": {"estimate": {"omega": 0.5, "z": None, "z_c": None, "J": None, "m": None,
                           "v_c": None, "f_mean": [1.0, 0.0], "eta": 0.1, "phase": "kinematic"},
              "error": None},
        "2": "garbage"}}))
    page = make_report(src, tmp_path / "out")
    assert linked_pngs(page) == []
    assert table_row(page, "1", "## Final estimates")[1:4] == ["kinematic", "0.5", "—"]
    assert "Errors at the last tick" not in page.read_text()


def test_report_from_a_sweep_directory(sweep_dir: Path, tmp_path: Path) -> None:
    page = make_report(sweep_dir, tmp_path)
    assert page.name == "report.md"
    pngs = linked_pngs(page)
    assert sorted(p.name for p in pngs) == sorted(
        [f"error_{q}.png" for q in QUANTITIES] + ["convergence.png"])
    for png in pngs:
        assert_png(png)
    assert "cells: 2; with results: 2" in page.read_text()


def test_bad_sources_are_one_line_errors(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "empty").mkdir()
    cases = [(tmp_path / "missing.mcap", ReportError, "cannot read"),
             (tmp_path / "notes.txt", ReportError, "neither an MCAP recording"),
             (tmp_path / "list.json", ReportError, "not a run summary"),
             (tmp_path / "empty", SweepError, "not a sweep directory")]
    for source, error, message in cases:
        with pytest.raises(error, match=message) as info:
            make_report(source, tmp_path / "out")
        assert "\n" not in str(info.value)


def test_thinning_keeps_about_max_points_and_the_last() -> None:
    items = list(range(10_001))
    out = thin(items, 2000)
    assert len(out) == 2000 and out[0] == 0 and out[-1] == 10_000
    assert all(4 <= b - a <= 6 for a, b in itertools.pairwise(out))
    assert thin([1, 2, 3], 2000) == [1, 2, 3]
    assert thin([], 2000) == []


def test_phase_segments() -> None:
    msgs = [{"t": t, "phase": p} for t, p in [(0, "kinematic"), (1, "kinematic"),
                                               (2, "centroid"), (3, "complete")]]
    assert phase_segments(msgs) == [("kinematic", 0, 2), ("centroid", 2, 3),
                                    ("complete", 3, 3)]


def test_cli_report(sweep_dir: Path, tmp_path: Path) -> None:
    app = typer.Typer()
    app.command()(report)
    summary = next((sweep_dir / "runs").glob("*.json"))
    res = CliRunner().invoke(app, [str(summary), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "report.md").is_file() and (tmp_path / "links.png").is_file()
    res = CliRunner().invoke(app, [str(tmp_path / "nothing.json"), "--out", str(tmp_path)])
    assert isinstance(res.exception, ReportError)
