"""Layout contract of the core (issue #15, docs/layout.md): folders are the architecture, no
source file over 600 lines, no import circle, every kernel module known to the precompile step.

The import graph counts every ``import``/``from ... import`` of the package, relative or
absolute, at module level *and* inside functions (a lazy import that closes a circle is still a
circle: the two modules cannot be understood, changed or tested apart).  Only imports under
``if TYPE_CHECKING:`` (annotations, never executed) are left out.  ``from pkg import name`` is
an edge to ``pkg.name`` when that is a module, else to ``pkg`` (its ``__init__``).
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "flexobs_core" / "flexobs_core"
MAX_LINES = 600
FOLDERS = ("model", "reduction", "simulation", "estimation", "control", "kernels", "studies")
TOP_MODULES = {"__init__.py", "cache.py"}


def _modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        mods[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return mods


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (see the module docstring)."""
    mods = _modules()
    graph = {}
    for name, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        skip = _type_checking_nodes(tree)
        here = name.split(".") if is_pkg else name.split(".")[:-1]
        out = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                out.update(a.name for a in node.names if a.name in mods)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[:len(here) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if mod.split(".")[0] != "flexobs_core":
                    continue
                for a in node.names:
                    sub = f"{mod}.{a.name}"
                    out.add(sub if sub in mods else mod)
        out.discard(name)
        graph[name] = {m for m in out if m in mods}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_core_source_file_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in sorted(PKG.rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these along their ideas (max {MAX_LINES} lines): {long}"


def test_core_import_graph_has_no_circle():
    found = cycles(import_graph())
    assert not found, "import circles in flexobs_core:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_cycle_finder_finds_lazy_and_relative_circles():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c"]]
    graph = import_graph()      # a lazy (function-level) import is an edge: cli -> study modules
    assert "flexobs_core.kernels.fast_kernels" in graph["flexobs_core.model.kinematics"]
    assert "flexobs_core.studies.profile_study" in graph["flexobs_core.studies.study"]


def test_the_top_level_is_the_folders():
    top = {p.name for p in PKG.iterdir() if p.suffix == ".py"}
    assert top == TOP_MODULES, f"modules belong in a folder ({', '.join(FOLDERS)}): {sorted(top - TOP_MODULES)}"
    for folder in FOLDERS:
        assert (PKG / folder / "__init__.py").is_file(), folder
    layout = (ROOT / "docs" / "layout.md").read_text()
    for p in sorted(PKG.rglob("*.py")):
        if p.name != "__init__.py":
            assert p.name in layout, f"docs/layout.md does not list {p.relative_to(PKG)}"


def test_every_kernel_module_is_precompiled_and_cache_checked():
    from flexobs_estimator import precompile
    kernels = sorted(p.stem for p in (PKG / "kernels").glob("*.py")
                     if "@njit" in p.read_text() and p.stem != "jit")
    assert sorted(precompile.KERNEL_MODULES) == kernels
