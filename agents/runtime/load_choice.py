"""The simulated load a run names (``--load`` of `agents sim`, `replay --generate` and `sweep`):
one parser for the command line and the sweep's worker processes."""

from __future__ import annotations

from hardware.sim.load import LoadParams


def load_params(spec: str, n: int) -> LoadParams:
    """'rospo' (the thesis's platform, 4 contacts) or 'random:SEED' (a random reasonable load)."""
    if spec == "rospo":
        if n != 4:
            raise ValueError(f"--load rospo has 4 contact points but the topology has {n} agents; "
                             "use --load random:SEED")
        return LoadParams.rospo()
    kind, _, seed = spec.partition(":")
    if kind == "random":
        try:
            return LoadParams.random(int(seed or 0), n)
        except ValueError:
            pass
    raise ValueError(f"--load must be 'rospo' or 'random:SEED', got {spec!r}")
