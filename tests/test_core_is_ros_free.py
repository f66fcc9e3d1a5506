"""Layout contract: nothing under src/flexobs_core imports rclpy or ROS message packages.

(rosbags is pure Python, not ROS: the core may use it.)
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "src" / "flexobs_core" / "flexobs_core"
ROS_TOPLEVEL = {
    "rclpy", "rosidl_runtime_py", "builtin_interfaces",
    "std_msgs", "sensor_msgs", "geometry_msgs", "diagnostic_msgs", "std_srvs",
    "flexobs_msgs", "flexobs_plant", "flexobs_estimator",
}


def test_no_ros_imports_in_core_sources():
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                if name.split(".")[0] in ROS_TOPLEVEL:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}: {name}")
    assert not offenders, "flexobs_core must stay ROS-free:\n" + "\n".join(offenders)


def test_core_imports_without_loading_rclpy():
    code = (
        "import importlib, pkgutil, sys, flexobs_core\n"
        "for m in pkgutil.walk_packages(flexobs_core.__path__, 'flexobs_core.'):\n"
        "    if m.name.split('.')[-1] != '__main__':\n"
        "        importlib.import_module(m.name)\n"
        "bad = sorted(k for k in sys.modules if k.split('.')[0] == 'rclpy' or k.endswith('_msgs'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"importing flexobs_core loaded ROS modules or failed:\n{r.stdout}{r.stderr}"
