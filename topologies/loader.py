"""Resolve a `--topology` argument: a shipped name, a generator spec, or a TOML file path."""

from __future__ import annotations

import sys
from pathlib import Path

from topologies.generators import from_generator
from topologies.graph import Topology, TopologyError

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

SHIPPED_DIR = Path(__file__).resolve().parent
GENERATOR_KINDS = ("line", "ring", "star", "complete", "grid", "random")


def shipped_names() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def load_file(path: Path) -> Topology:
    """Read a topology TOML file (`name`, `agents`, `edges`) and validate it."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TopologyError(f"cannot read topology file {path}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TopologyError(f"topology file {path} is not valid TOML: {exc}") from None
    unknown = set(data) - {"name", "agents", "edges"}
    if unknown:
        raise TopologyError(f"topology file {path}: unknown key(s) {sorted(unknown)}")
    for key in ("agents", "edges"):
        if not isinstance(data.get(key), list):
            raise TopologyError(f"topology file {path}: '{key}' must be a list")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise TopologyError(f"topology file {path}: 'name' must be a string")
    try:
        return Topology.build(name, data["agents"], data["edges"])
    except TopologyError as exc:
        raise TopologyError(f"topology file {path}: {exc}") from None


def load_topology(spec: str) -> Topology:
    """`line4` (shipped), `ring:5` (generator) or `path/to/file.toml`."""
    if spec in shipped_names():
        return load_file(SHIPPED_DIR / f"{spec}.toml")
    if spec.split(":", 1)[0] in GENERATOR_KINDS and ":" in spec:
        return from_generator(spec)
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        return load_file(path)
    raise TopologyError(
        f"unknown topology {spec!r}: use one of {', '.join(shipped_names())}, a generator "
        "(line:N, ring:N, star:N, complete:N, grid:RxC, random:N:P:SEED) or a .toml file")
