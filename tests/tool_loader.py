"""Tools are scripts, not a package (docs/ARCHITECTURE.md, "Tools"): the tests load one by its
path under a module name of its own."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_tool(relative: str):
    """The tool at ``tools/<relative>`` as a module, registered in ``sys.modules`` (its
    dataclasses look their module up while the file runs)."""
    path = ROOT / "tools" / relative
    name = "tool_" + relative.removesuffix(".py").replace("/", "_")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
