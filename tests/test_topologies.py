"""Topologies: shipped files, generators, validation messages, Metropolis weights, λ₂, the CLI."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from topologies import (
    Topology,
    TopologyError,
    algebraic_connectivity,
    load_topology,
    metropolis_weight,
    metropolis_weights,
    shipped_names,
)


def test_shipped_topologies() -> None:
    assert {"line4", "ring4", "star4", "complete4"} <= set(shipped_names())
    line = load_topology("line4")
    assert line.agents == (1, 2, 3, 4)
    assert line.edges == ((1, 2), (2, 3), (3, 4))
    assert [line.degree(a) for a in line.agents] == [1, 2, 2, 1]
    assert line.neighbours(2) == (1, 3)
    assert load_topology("star4").neighbours(1) == (2, 3, 4)
    assert len(load_topology("complete4").edges) == 6


@pytest.mark.parametrize(("name", "lam2"), [
    ("line4", 2.0 - math.sqrt(2.0)),  # path P4: 2 - 2cos(π/4)
    ("ring4", 2.0),                   # cycle C4: 2 - 2cos(2π/4)
    ("star4", 1.0),
    ("complete4", 4.0),
])
def test_algebraic_connectivity(name: str, lam2: float) -> None:
    assert algebraic_connectivity(load_topology(name)) == pytest.approx(lam2, abs=1e-12)


@pytest.mark.parametrize("name", ["line4", "ring4", "star4", "complete4", "ring:7", "grid:3x3",
                                  "random:9:0.3:4"])
def test_metropolis_weights_symmetric_doubly_stochastic(name: str) -> None:
    topo = load_topology(name)
    W = metropolis_weights(topo)
    assert np.allclose(W, W.T)
    assert np.allclose(W.sum(axis=0), 1.0) and np.allclose(W.sum(axis=1), 1.0)
    assert (W >= -1e-15).all()
    for a, b in topo.edges:
        i, j = topo.agents.index(a), topo.agents.index(b)
        assert W[i, j] == metropolis_weight(topo.degree(a), topo.degree(b))


def test_line4_weights_by_hand() -> None:
    W = metropolis_weights(load_topology("line4"))
    third = 1.0 / 3.0
    expected = np.array([[2 * third, third, 0, 0], [third, third, third, 0],
                         [0, third, third, third], [0, 0, third, 2 * third]])
    assert np.allclose(W, expected)


def test_generators() -> None:
    ring = load_topology("ring:5")
    assert ring.n == 5 and all(ring.degree(a) == 2 for a in ring.agents)
    grid = load_topology("grid:2x3")
    assert grid.n == 6 and len(grid.edges) == 7
    a, b = load_topology("random:8:0.2:3"), load_topology("random:8:0.2:3")
    assert a.edges == b.edges  # same seed, same graph
    assert load_topology("random:8:0.2:4").edges != a.edges
    assert load_topology("line:3").edges == ((1, 2), (2, 3))


@pytest.mark.parametrize(("text", "message"), [
    ('agents = [1, 2, 3]\nedges = [[1, 2], [2, 4]]', "unknown agent 4"),
    ('agents = [1, 2]\nedges = [[1, 1]]', "self-loop"),
    ('agents = [1, 2, 2]\nedges = [[1, 2]]', "duplicate agent id 2"),
    ('agents = [1, 2, 3, 4]\nedges = [[1, 2], [3, 4]]', "disconnected"),
    ('agents = [1, 2]\nedges = [[1, 2], [2, 1]]', "duplicate edge"),
    ('agents = [0, 1]\nedges = [[0, 1]]', "not a positive integer"),
    ('agents = [1, 2]\nedges = [[1, 2]]\ncolour = "red"', "unknown key"),
    ('agents = [1, 2\n', "not valid TOML"),
    ('agents = 3\nedges = []', "'agents' must be a list"),
])
def test_bad_topology_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(TopologyError, match=message) as info:
        load_topology(str(path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_unreadable_and_unknown(tmp_path: Path) -> None:
    with pytest.raises(TopologyError, match="cannot read"):
        load_topology(str(tmp_path / "missing.toml"))
    with pytest.raises(TopologyError, match="unknown topology"):
        load_topology("hexagon")
    with pytest.raises(TopologyError, match="bad topology generator"):
        load_topology("ring:x")
    with pytest.raises(TopologyError, match="at least 3"):
        load_topology("ring:2")


def test_topology_build_is_validated() -> None:
    t = Topology.build("t", [3, 1, 2], [(3, 2), (1, 2)])
    assert t.agents == (1, 2, 3) and t.edges == ((1, 2), (2, 3))
    assert t.directed_links() == [(1, 2), (2, 1), (2, 3), (3, 2)]


def _agents(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agents", *args], capture_output=True,
                          text=True, timeout=60)


def test_cli_topo_show_and_list(tmp_path: Path) -> None:
    shown = _agents("topo", "show", "line4")
    assert shown.returncode == 0, shown.stderr
    assert "λ₂" in shown.stdout and "0.5858" in shown.stdout
    assert "0.3333" in shown.stdout  # a Metropolis weight
    listed = _agents("topo", "list")
    assert listed.returncode == 0 and "ring4" in listed.stdout and "complete4" in listed.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('agents = [1, 2]\nedges = [[1, 3]]')
    failed = _agents("topo", "show", str(bad))
    assert failed.returncode == 2
    assert "unknown agent 3" in failed.stderr and "Traceback" not in failed.stderr
