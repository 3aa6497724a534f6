"""The package's import graph: no cycle, and short chains from the command line to the algebra.

Imports inside functions count; an import of a package's re-exporting `__init__.py` counts as
imports of what it re-exports.
"""

import ast
import functools
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "jaxcal"
MAX_CHAIN = 9


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(name: str, path: Path, modules) -> set[str]:
    """The jaxcal modules `name` imports, anywhere in its body."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # `from pkg import sub` imports the submodule `pkg.sub` where there is one.
            targets = [
                f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in modules else prefix
                for a in node.names
            ]
        else:
            continue
        found |= {t for t in targets if t in modules and t != name}
    return found


def _graph():
    modules = _modules()
    raw = {name: _imports(name, path, modules) for name, path in modules.items()}
    inits = {n for n, p in modules.items() if p.name == "__init__.py"}

    def resolve(target, seen=()):
        # a re-exporting package stands for what it imports
        if target not in inits or target in seen:
            return {target}
        out = set()
        for t in raw[target]:
            out |= resolve(t, seen + (target,))
        return out

    graph = {}
    for name in modules:
        if name in inits:
            continue
        edges = set()
        for t in raw[name]:
            edges |= resolve(t)
        graph[name] = {e for e in edges if e not in inits and e != name}
    return graph


def _longest_chain(graph):
    @functools.cache
    def longest(node, stack=frozenset()):
        if node in stack:
            raise AssertionError(f"import cycle through {node}")
        best = ()
        for t in graph[node]:
            chain = longest(t, stack | {node})
            if len(chain) > len(best):
                best = chain
        return (node, *best)

    return max((longest(n) for n in graph), key=len)


def test_no_cycle_and_short_chains():
    graph = _graph()
    chain = _longest_chain(graph)
    assert len(chain) <= MAX_CHAIN, " -> ".join(chain)


def test_the_layers_hold():
    """Geometry imports nothing above it; the file formats do not import the solver."""
    graph = _graph()
    for name, targets in graph.items():
        if name.startswith("jaxcal.geometry"):
            assert all(t.startswith("jaxcal.geometry") or t == "jaxcal._status" for t in targets)
        if name in ("jaxcal.photos.camera_file", "jaxcal.photos.report"):
            assert not any(t.startswith("jaxcal.refine") for t in targets), (name, targets)


def test_checker_sees_a_cycle(tmp_path):
    """The cycle check can fail."""
    graph = {"a": {"b"}, "b": {"a"}}
    try:
        _longest_chain(graph)
    except AssertionError as error:
        assert "cycle" in str(error)
    else:
        raise AssertionError("a cycle went unnoticed")
