"""Start-up without silence (issue #13): `./flexobs setup` compiles the nodes' kernels ahead
(flexobs_estimator.precompile), and the bringup says what it waits for."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from flexobs_bringup import processes as bringup
from flexobs_estimator import precompile


def test_setup_compiled_every_kernel_the_nodes_warm_up():
    """The suite runs after `./flexobs setup` (the test command does it first), so the nodes'
    warm-up paths must find every kernel in numba's cache: 0 compiled.  A kernel that cannot be
    cached (cache=False, an uncacheable signature) or that the setup step does not reach shows
    up here as a miss."""
    r = subprocess.run([sys.executable, "-m", "flexobs_estimator.precompile", "--json"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert set(res["parts"]) == set(precompile.PARTS)
    for name, part in res["parts"].items():
        assert part["ok"], (name, part["error"])
        assert part["cache_misses"] == 0, (name, part)
        assert part["cache_hits"] > 0, (name, part)   # the kernels are really used
    assert "0 compiled" in r.stderr


def test_a_failing_part_is_reported_and_fails(monkeypatch):
    def boom():
        raise RuntimeError("no mechanism")
    monkeypatch.setitem(precompile.WARM, "plant", boom)
    res = precompile._run_part("plant")
    assert not res["ok"] and res["error"] == "RuntimeError: no mechanism"


def test_kernels_stale_sees_a_source_newer_than_its_cache(monkeypatch, tmp_path):
    pkg = tmp_path / "flexobs_core" / "kernels"
    (pkg / "__pycache__").mkdir(parents=True)
    for mod in precompile.KERNEL_MODULES:
        (pkg / f"{mod}.py").write_text("# kernel\n")
        (pkg / "__pycache__" / f"{mod}.f-1.py311.nbi").write_bytes(b"")
    (pkg / "__init__.py").write_text("")

    class Spec:
        origin = str(pkg / "__init__.py")
    monkeypatch.setattr(bringup.importlib.util, "find_spec", lambda name: Spec)
    assert bringup.kernels_stale() == []
    src = pkg / "observer_kernels.py"
    later = time.time() + 10
    os.utime(src, (later, later))
    assert bringup.kernels_stale() == ["observer_kernels"]
    for f in (pkg / "__pycache__").glob("fast_kernels.*"):
        f.unlink()
    assert bringup.kernels_stale() == ["fast_kernels", "observer_kernels"]


def test_waiting_line_names_the_nodes_not_ready(tmp_path):
    class P:
        def __init__(self, text):
            self._t = text

        def text(self):
            return self._t
    procs = {"plant": P("[INFO] plant ready: six-bar"), "estimator": P("importing"),
             "recorder": P("")}
    assert bringup.waiting_line(procs, 12.3) == "waiting for estimator (12 s)"
    procs["estimator"] = P("[INFO] estimator ready: filter reduced")
    assert bringup.waiting_line(procs, 20.0) is None


def test_setup_step_is_in_the_door():
    text = (Path(__file__).resolve().parents[1] / "flexobs").read_text()
    assert "run_step \"compile kernels\" step_compile_kernels" in text
    assert "flexobs_estimator.precompile --fresh" in text
