"""No import cycle inside vipcdata or xmfnet, nor between them.

Every intra-package import counts, at module level and inside functions alike: an import moved
into a function to dodge a cycle leaves the two modules depending on each other all the same.
``from package import name`` is an edge to the submodule ``package.name`` where one exists, else
to the package itself (its ``__init__``).
"""

import ast
from pathlib import Path

PACKAGES = ("vipcdata", "xmfnet")
ROOT = Path(__file__).resolve().parents[1]



def modules(root: Path = ROOT, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``packages`` under ``root``."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, dict[str, int]]:
    """Module -> {imported module: line of its first import}, edges between ``packages`` only."""
    known = modules(root, packages)
    graph = {}
    for name, path in known.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    source = ".".join(base + (node.module.split(".") if node.module else []))
                else:
                    source = node.module or ""
                targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in known else source
                           for a in node.names]
            else:
                continue
            for target in targets:
                if target in known and target != name:
                    edges.setdefault(target, node.lineno)
        graph[name] = edges
    return graph


def import_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return sorted(cycles)


def describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
    """The edges inside one cycle, ``a -> b (a's file:line)``, one per line."""
    members = set(cycle)
    files = modules()
    return "\n".join(f"  {a} -> {b} ({files[a].relative_to(ROOT)}:{line})"
                     for a in cycle for b, line in sorted(graph[a].items()) if b in members)


def test_the_cycle_finder_sees_imports_inside_functions(tmp_path):
    """A package whose cycle only a function-level import closes, plus the import forms that
    name a submodule, a package and a module of another package."""
    files = {
        "p/__init__.py": "from .a import f\n",
        "p/a.py": "from . import b\n\ndef f():\n    return b\n",
        "p/b.py": "import q.c\n",
        "p/sub/__init__.py": "",
        "p/sub/d.py": "from .. import a\nfrom ..sub import e\n",
        "p/sub/e.py": "def g():\n    from p.sub.d import h\n",
        "q/__init__.py": "",
        "q/c.py": "import numpy\n\ndef late():\n    from p.a import f\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = import_graph(tmp_path, ("p", "q"))
    assert graph["p"] == {"p.a": 1} and graph["p.a"] == {"p.b": 1} and graph["p.b"] == {"q.c": 1}
    assert graph["p.sub.d"] == {"p.a": 1, "p.sub.e": 2} and graph["q.c"] == {"p.a": 4}
    assert import_cycles(graph) == [["p.a", "p.b", "q.c"], ["p.sub.d", "p.sub.e"]]
    assert import_cycles({"p.a": {"p.b": 1}, "p.b": {}}) == []


def test_no_import_cycle_in_the_packages():
    graph = import_graph()
    assert set(graph) >= {"vipcdata.geometry", "xmfnet.ops", "xmfnet.train"}
    cycles = import_cycles(graph)
    report = "\n".join(f"cycle {' <-> '.join(c)}:\n{describe(c, graph)}" for c in cycles)
    assert not cycles, report
