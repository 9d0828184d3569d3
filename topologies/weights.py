"""Metropolis weights and the algebraic connectivity of a communication graph."""

from __future__ import annotations

import numpy as np

from topologies.graph import Topology


def metropolis_weight(deg_i: int, deg_j: int) -> float:
    """Edge weight `W_ij = 1 / (1 + max(deg_i, deg_j))` (thesis §4, centroid stage; Xiao & Boyd).

    Symmetric in i and j and computable by each end from the two degrees alone, which is what makes
    the centroid and consensus stages decentralized.
    """
    return 1.0 / (1.0 + max(deg_i, deg_j))


def metropolis_weights(topo: Topology) -> np.ndarray:
    """The n×n Metropolis matrix W, rows/columns in `topo.agents` order: `W_ij` on edges,
    `W_ii = 1 - Σ_j W_ij`, zero elsewhere. Symmetric and doubly stochastic."""
    index = {a: k for k, a in enumerate(topo.agents)}
    W = np.zeros((topo.n, topo.n))
    for a, b in topo.edges:
        w = metropolis_weight(topo.degree(a), topo.degree(b))
        W[index[a], index[b]] = W[index[b], index[a]] = w
    W[np.diag_indices(topo.n)] = 1.0 - W.sum(axis=1)
    return W


def laplacian(topo: Topology) -> np.ndarray:
    """Unweighted graph Laplacian `L = D - A` (thesis appendix, eq. 7.4)."""
    index = {a: k for k, a in enumerate(topo.agents)}
    L = np.zeros((topo.n, topo.n))
    for a, b in topo.edges:
        i, j = index[a], index[b]
        L[i, j] = L[j, i] = -1.0
        L[i, i] += 1.0
        L[j, j] += 1.0
    return L


def algebraic_connectivity(topo: Topology) -> float:
    """λ₂, the second-smallest eigenvalue of the Laplacian (thesis appendix, eq. 7.7): the rate at
    which continuous-time consensus forgets its initial disagreement; > 0 iff connected."""
    return float(np.linalg.eigvalsh(laplacian(topo))[1])


def mixing_rate(topo: Topology) -> float:
    """Second-largest |eigenvalue| of the Metropolis matrix: per-tick contraction of the discrete
    centroid/consensus iterations (smaller mixes faster)."""
    ev = np.sort(np.abs(np.linalg.eigvalsh(metropolis_weights(topo))))
    return float(ev[-2])
