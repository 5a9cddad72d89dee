"""tools/ are scripts that import the library only: no ``sys.path`` changes, no import of another
tool or of the tests' helpers (docs/ARCHITECTURE.md, "Tools")."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def foreign_imports(path: Path, local: set[str]) -> list[str]:
    """``path``'s imports of a module named in ``local`` (or relative ones), and its uses of
    ``sys.path``, as "file:line: what"."""
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = ["." * node.level + (node.module or "")]
        else:
            if (isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name)
                    and node.value.id == "sys"):
                found.append((node.lineno, "sys.path"))
            continue
        found += [(node.lineno, f"imports {n}") for n in names if n.startswith(".") or n.split(".")[0] in local]
    return [f"{rel}:{line}: {what}" for line, what in sorted(found)]


def test_tools_import_the_library_only():
    tools = sorted((ROOT / "tools").rglob("*.py"))
    assert len(tools) > 10
    local = {"tools", "tests"} | {p.stem for p in tools} | {p.stem for p in (ROOT / "tests").rglob("*.py")}
    assert [f for path in tools for f in foreign_imports(path, local)] == []


def test_the_check_sees_a_path_change_and_a_tool_import(tmp_path):
    tool = tmp_path / "probe.py"
    tool.write_text("import sys\nsys.path.insert(0, 'x')\nfrom reproduce import main\nimport xmf_helpers\n"
                    "from . import other\nfrom xmfnet.run import build\nimport numpy\n")
    found = foreign_imports(tool, {"reproduce", "xmf_helpers"})
    assert [f.split(": ", 1)[1] for f in found] == ["sys.path", "imports reproduce", "imports xmf_helpers",
                                                    "imports ."]
