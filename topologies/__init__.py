"""Communication topologies: shipped graphs, generators, validation, Metropolis weights."""

from topologies.graph import Topology, TopologyError
from topologies.loader import load_topology, shipped_names
from topologies.weights import algebraic_connectivity, metropolis_weight, metropolis_weights

__all__ = [
    "Topology",
    "TopologyError",
    "algebraic_connectivity",
    "load_topology",
    "metropolis_weight",
    "metropolis_weights",
    "shipped_names",
]
