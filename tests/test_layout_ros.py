"""The shape of the ROS packages (issue 15): no source file over 600 lines, no import circle
between their modules (directly or around a loop), the topic names spelled only in
flexobs_ros.interface."""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROS_PACKAGES = ("flexobs_estimator", "flexobs_plant", "flexobs_controller", "flexobs_ros", "flexobs_bringup")
MAX_LINES = 600


def ros_sources() -> list[Path]:
    files = []
    for pkg in ROS_PACKAGES:
        files += sorted((ROOT / "src" / pkg).rglob("*.py"))
    return [f for f in files if "build" not in f.parts]


def test_every_ros_package_is_there():
    for pkg in ROS_PACKAGES:
        assert (ROOT / "src" / pkg / pkg / "__init__.py").is_file(), pkg


def test_no_ros_source_file_over_600_lines():
    long = {str(f.relative_to(ROOT)): n for f in ros_sources()
            if (n := len(f.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def _module(f: Path) -> str:
    rel = f.relative_to(ROOT / "src").with_suffix("")
    parts = rel.parts[1:]          # src/<pkg>/<pkg>/mod.py -> <pkg>.mod
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (anywhere in the file, lazy imports too)."""
    mods = {_module(f): f for f in ros_sources() if "test" not in f.relative_to(ROOT / "src").parts[1:-1]}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m.rsplit(".", 1)[0] if f.name != "__init__.py" else m
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            graph[m] |= {n for n in names if n in mods and n != m}
    return graph


def test_no_import_circle_in_the_ros_packages():
    graph = import_graph()
    assert "flexobs_bringup.demo" in graph and graph["flexobs_bringup.demo"]
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(path[path.index(n):] + [n] if n in path else [m, n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_topic_names_only_in_the_interface_module():
    """No '/flexobs/...' string literal in the ROS packages' code outside flexobs_ros.interface
    (docstrings, comments, help and parameter texts name them for the reader)."""
    pat = re.compile(r"^/?flexobs/[a-z_/]+$")
    found = []
    for f in ros_sources():
        if f.name == "interface.py" or "test" in f.relative_to(ROOT / "src").parts[1:-1]:
            continue
        tree = ast.parse(f.read_text())
        docs = {id(n.body[0].value) for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        for n in ast.walk(tree):
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs \
                    and pat.match(n.value):
                found.append(f"{f.relative_to(ROOT)}:{n.lineno}: {n.value}")
    assert found == []


def test_ros_packages_in_layers():
    """Package level: each ROS package imports only the ones below it (docs/layout.md)."""
    order = ["flexobs_ros", "flexobs_plant", "flexobs_estimator", "flexobs_controller", "flexobs_bringup"]
    up = []
    for m, deps in import_graph().items():
        for d in deps:
            a, b = m.split(".")[0], d.split(".")[0]
            if order.index(b) > order.index(a):
                up.append(f"{m} -> {d}")
    assert up == []


def test_demos_and_bag_tools_load_rclpy_only_when_they_start_ros():
    """The demos and the recorder set the Fast DDS profile (flexobs_ros.dds) in the environment
    before their DDS participant exists: importing them must not load rclpy (and its RMW)
    already (seen: a recorder without its deep queue stretched a recording by 25 % under load)."""
    import subprocess
    import sys
    code = ("import sys, flexobs_bringup.demo, flexobs_bringup.closed_loop, flexobs_estimator.bagtools, "
            "flexobs_estimator.bag_record, flexobs_estimator.animate, flexobs_ros.interface; "
            "print('rclpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
