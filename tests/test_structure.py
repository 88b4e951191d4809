"""The package's shape: no import cycle anywhere in `src/latentbench` (imports inside functions
included); no module imports or uses another module's private name; a method package imports
another method's building blocks (settings, model, state-space model, autoencoder stage), never
its trainer or estimator; and the harness imports no method at all."""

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


#: a method package may import these modules of another method (its building blocks)
SHAREABLE = {"config", "model", "ssm", "autoencoder", "rao_blackwell"}
#: the harness: it runs any estimator through the registry and never imports a method or a
#: study (the command line, `cli`, offers the studies as commands and may import them)
HARNESS = {
    "runner", "compare", "scoring", "metrics", "results", "backends", "control", "online",
    "data", "collect", "registry", "plots", "physics", "train_cli", "training",
}  # fmt: skip


def _method_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[1] == "methods" else None


def test_methods_import_each_others_building_blocks_not_trainers() -> None:
    bad = []
    for mod, deps in _imports().items():
        own = _method_of(mod)
        if own is None:
            continue
        for target, _ in deps:
            other = _method_of(target)
            if other is not None and other != own and target.split(".")[3] not in SHAREABLE:
                bad.append(f"{mod} imports {target}")
    assert bad == []


def test_the_harness_imports_no_method() -> None:
    bad = [
        f"{mod} imports {target}"
        for mod, deps in _imports().items()
        if mod.split(".")[-1] in HARNESS and mod.count(".") == 1
        for target, _ in deps
        if _method_of(target) is not None or target.startswith("latentbench.studies")
    ]
    assert bad == []


#: private attributes of other libraries' objects that the package reads
_FOREIGN_PRIVATE = {"_version"}  # torch.Tensor._version: the in-place version counter


def _private_uses(source: str) -> list[str]:
    """`obj._name` attribute reads where `_name` is defined nowhere in the module itself (a
    private name of another module's object)."""
    tree = ast.parse(source)
    defined: set[str] = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            defined.add(n.name)
        elif isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store):
            defined.add(n.attr)
        elif isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            defined.add(n.id)
        elif isinstance(n, ast.arg):
            defined.add(n.arg)
    return [
        f"line {n.lineno}: {ast.unparse(n)}"
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute)
        and n.attr.startswith("_")
        and not n.attr.startswith("__")
        and n.attr not in defined | _FOREIGN_PRIVATE
    ]


def test_no_module_uses_a_private_attribute_of_another() -> None:
    bad = {
        _module_name(p): uses for p in ROOT.rglob("*.py") if (uses := _private_uses(p.read_text()))
    }
    assert bad == {}


def test_the_private_use_check_finds_one() -> None:
    assert _private_uses("def f(model):\n    return model._laplace(1)\n") == [
        "line 2: model._laplace"
    ]
    assert _private_uses("class A:\n    def _g(self):\n        return self._g()\n") == []
