"""The floors of the code (README, "Map of the code"): every import, at module level or inside a
function, goes to the importer's own floor or one below it, and no modules import each other in a
cycle. Parsed from the source, so a lazy import cannot hide an upward arrow."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("topologies", "transport", "hardware", "agents")

# Lowest first; a module may import its own floor and the ones before it.
FLOORS = (
    "topologies",
    "transport",
    "hardware",
    "agents.estimator",
    "agents.control",
    "agents.runtime",
    "agents.formats",
    "agents.apps",
    "agents.__main__",
)


def floor_of(module: str) -> int:
    best = -1
    for index, prefix in enumerate(FLOORS):
        if module == prefix or module.startswith(prefix + "."):
            best = index
    return best


def project_modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """Project modules that `module` imports (names resolved to the module that defines them)."""
    found: set[str] = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module and not module.startswith(name + "."):
                found.add(name)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = project_modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def test_every_module_has_a_floor() -> None:
    unplaced = sorted(m for m in project_modules() if floor_of(m) < 0 and m != "agents")
    assert not unplaced, unplaced


def test_no_upward_import() -> None:
    upward = []
    for module, targets in import_graph().items():
        if module == "agents":
            continue
        for target in targets:
            if target != "agents" and floor_of(target) > floor_of(module):
                upward.append(f"{module} -> {target}")
    assert not upward, "imports that go up a floor:\n" + "\n".join(sorted(upward))


def test_no_import_cycle() -> None:
    graph = import_graph()
    # A package's __init__ re-exporting its modules is not a cycle with them.
    edges = {m: {t for t in ts if not (m.startswith(t + ".") or t.startswith(m + "."))}
             for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    """The parser resolves a lazy, relative import to the module it names."""
    source = tmp_path / "x.py"
    source.write_text("def f():\n    from ..apps import cli\n")
    known = {"agents.apps.cli", "agents.runtime.x"}
    assert imports_of("agents.runtime.x", source, known) == {"agents.apps.cli"}
    assert floor_of("agents.apps.cli") > floor_of("agents.runtime.x")
