"""The package layout: imports run one way between packages and never in a circle between
modules. Read from the source, so every import counts: one inside a function and one under
``if TYPE_CHECKING:`` as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("womd_curation", "latent", "features", "models", "sim", "pipelines")
# What each package may import from the project (besides itself).
ALLOWED = {
    "womd_curation": set(),
    "latent": set(),
    "features": {"womd_curation"},
    "models": {"features", "latent", "womd_curation"},
    "sim": {"womd_curation", "latent", "features", "models"},
    "pipelines": {"womd_curation", "latent", "features", "models", "sim"},
}


def _modules() -> dict[str, Path]:
    found = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def _imported(tree: ast.AST, modules: dict[str, Path]) -> set[str]:
    """Project modules imported anywhere in ``tree``."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in modules:
                    out.add(sub)
                elif node.module in modules:
                    out.add(node.module)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imported(ast.parse(path.read_text()), modules) - {name}
            for name, path in modules.items()}


def test_packages_import_only_the_layers_below():
    wrong = sorted(f"{mod} imports {dep}" for mod, deps in _graph().items() for dep in deps
                   if dep.split(".")[0] != mod.split(".")[0]
                   and dep.split(".")[0] not in ALLOWED[mod.split(".")[0]])
    assert not wrong


def test_no_module_imports_itself_through_a_circle():
    graph = _graph()
    # A package's __init__ re-exporting its submodules is the expected direction; a submodule
    # importing its own package's __init__ closes a circle and is reported like any other.
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def walk(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(path[path.index(dep):] + [dep])
            elif dep not in state:
                walk(dep, path + [dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            walk(name, [name])
    assert not cycles, [" -> ".join(c) for c in cycles]


def test_the_graph_sees_the_imports_it_checks():
    graph = _graph()
    assert "pipelines.artifacts.writer" in graph["pipelines.artifacts.store"]
    assert "latent.codec" in graph["latent.torch_codec"]  # an annotation-only import counts
    assert "pipelines.artifacts.store" not in graph["pipelines.artifacts.writer"]
    assert "womd_curation.synthetic.config" in graph["womd_curation.synthetic.writer"]


MAX_MODULE_LINES = 450


def test_every_module_is_small():
    """A module holds one concern: at most MAX_MODULE_LINES lines (split it by concern)."""
    long = sorted(f"{path.relative_to(REPO)}: {n} lines" for path in _modules().values()
                  if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES)
    assert not long
