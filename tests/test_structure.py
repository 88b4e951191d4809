"""The package's shape: no import cycle anywhere in `src/latentbench` (imports inside functions
included), and no module imports another module's private name."""

from __future__ import annotations

import ast
from pathlib import Path

import latentbench

ROOT = Path(latentbench.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[tuple[str, str]]]:
    """module -> {(imported module, imported name or "")} for every latentbench import."""
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    out: dict[str, set[tuple[str, str]]] = {m: set() for m in modules}
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("latentbench"):
                        out[mod].add((a.name, ""))
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("latentbench"):
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    out[mod].add((sub, "") if sub in modules else (str(node.module), a.name))
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_in_the_package() -> None:
    imports = _imports()
    graph = {m: {t for t, _ in deps if t != m} for m, deps in imports.items()}
    assert _cycles(graph) == []


def test_the_cycle_check_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_imports_a_private_name_of_another() -> None:
    private = [
        f"{mod} imports {target}.{name}"
        for mod, deps in _imports().items()
        for target, name in deps
        if name.startswith("_") and name != "__version__" and target != mod
    ]
    assert private == []
