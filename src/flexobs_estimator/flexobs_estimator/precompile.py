"""Compile, once per machine, every kernel the demo's nodes need (``./flexobs setup``, issue #13).

The plant and the estimator use numba kernels (``@njit(cache=True)``: compiled on first use, then
loaded from ``__pycache__``).  On a fresh clone their first compilation took ~57 s (plant) and
~39 s (estimator) inside the first ``./flexobs demo``, in silence.  This module runs the nodes'
own warm-up paths, without ROS and without a clock, so that the compilation (and the plant's
reference-motion cache, :mod:`flexobs_core.cache`) happens in ``./flexobs setup``:

- ``plant``: :func:`flexobs_plant.sim_worker.build_plant` on the shipped ``plant.yaml`` and its
  warm-up, in reference and in external input mode (the closed loop's calls);
- ``estimator``: :class:`flexobs_core.estimation.estimator.EstimatorCore` on the shipped ``estimator.yaml``
  and its :meth:`~flexobs_core.estimation.estimator.EstimatorCore.warm_up` (the node's own).

``python -m flexobs_estimator.precompile`` runs the parts as parallel processes (one per core at
most) and prints one line per part with its time; ``--part NAME`` runs one part in this process;
``--json`` prints ``{"parts": {name: {"seconds", "ok", "error", "cache_hits", "cache_misses"}},
"seconds"}`` (numba cache hits/misses of the kernel modules during the part: a miss is a
compilation).
``--fresh`` first removes the numba cache files of the kernel modules: numba keys a module's
cache on that file alone, so an edit of ``reduction_kernels`` would leave the kernels of
``observer_kernels`` that inline it stale; ``./flexobs setup`` passes it whenever a kernel
module changed.  Exit 0 when every part succeeded, 1 otherwise (the error is printed).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

PARTS = ("plant", "estimator")
KERNEL_MODULES = ("linalg", "closure_kernels", "fast_kernels", "model_kernels", "newmark_kernels",
                  "reduction_kernels", "reduced_matrices", "observer_kernels", "reduced_geometric_kernels")


def _shipped_params(pkg: str, name: str) -> dict:
    """``ros__parameters`` of a shipped parameter file (first node entry)."""
    import yaml

    from .paths import shipped_config
    data = yaml.safe_load(shipped_config(pkg, name).read_text()) or {}
    for v in data.values():
        if isinstance(v, dict) and isinstance(v.get("ros__parameters"), dict):
            return v["ros__parameters"]
    return {}


def warm_plant() -> None:
    from flexobs_plant.plant_node import PARAMS
    from flexobs_plant.sim_worker import _warm_up, build_plant
    cfg = {s.name: s.default for s in PARAMS}
    cfg.update({k: v for k, v in _shipped_params("flexobs_plant", "plant.yaml").items() if k in cfg})
    for mode in ("reference", "external"):
        _warm_up(build_plant(dict(cfg, input_mode=mode)))


def warm_estimator() -> None:
    from flexobs_core.estimation.config import EstimatorConfig
    from flexobs_core.estimation.estimator import EstimatorCore

    from .estimator_node import CORE_PARAMS
    cfg = {s.name: s.default for s in CORE_PARAMS}
    cfg.update({k: v for k, v in _shipped_params("flexobs_estimator", "estimator.yaml").items()
                if k in cfg})
    core = EstimatorCore(EstimatorConfig(**cfg))
    core.warm_up()
    if core.last_error:
        raise RuntimeError(core.last_error)


WARM = {"plant": warm_plant, "estimator": warm_estimator}


def clear_kernel_caches() -> int:
    """Remove the numba cache files (``.nbi``/``.nbc``) of :data:`KERNEL_MODULES`; their count."""
    from flexobs_core import kernels
    pyc = Path(kernels.__file__).resolve().parent / "__pycache__"
    n = 0
    for mod in KERNEL_MODULES:
        for f in pyc.glob(f"{mod}.*.nb[ic]"):
            f.unlink(missing_ok=True)
            n += 1
    return n


def kernel_cache_stats() -> dict:
    """Numba cache hits and misses so far in this process, over the kernel modules' dispatchers
    (a miss is a compilation: after ``./flexobs setup`` the nodes' warm-ups should have none)."""
    import importlib

    import numba
    hits = misses = 0
    for mod in KERNEL_MODULES:
        m = importlib.import_module(f"flexobs_core.kernels.{mod}")
        for v in vars(m).values():
            if isinstance(v, numba.core.registry.CPUDispatcher):
                hits += sum(v.stats.cache_hits.values())
                misses += sum(v.stats.cache_misses.values())
    return {"cache_hits": hits, "cache_misses": misses}


def _run_part(name: str) -> dict:
    t0 = time.perf_counter()
    try:
        WARM[name]()
        res = {"ok": True, "error": ""}
    except Exception as e:  # noqa: BLE001 - reported, the caller decides
        res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
    return {"seconds": time.perf_counter() - t0, **res, **kernel_cache_stats()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m flexobs_estimator.precompile",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=PARTS, help="run one part in this process")
    ap.add_argument("--fresh", action="store_true", help="remove the kernels' numba caches first")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    a = ap.parse_args(argv)
    if a.part:
        res = _run_part(a.part)
        print(json.dumps(res))
        return 0 if res["ok"] else 1
    if a.fresh:
        n = clear_kernel_caches()
        print(f"precompile: removed {n} stale kernel cache file(s)", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    procs = {}
    for name in PARTS:   # as many at once as the machine has cores (2 parts)
        print(f"precompile: {name} kernels ...", file=sys.stderr, flush=True)
        procs[name] = subprocess.Popen([sys.executable, "-m", __spec__.name, "--part", name],
                                       stdout=subprocess.PIPE, env=env)
    parts = {}
    for name, p in procs.items():
        out, _ = p.communicate()
        try:
            parts[name] = json.loads(out.decode().strip().splitlines()[-1])
        except (ValueError, IndexError):
            parts[name] = {"seconds": float("nan"), "ok": False,
                           "error": f"part process exited {p.returncode} without a result"}
        r = parts[name]
        what = (f"done, {r.get('cache_misses', '?')} compiled, {r.get('cache_hits', '?')} cached"
                if r["ok"] else "FAILED: " + r["error"])
        print(f"precompile: {name} kernels {what} ({r['seconds']:.1f} s)", file=sys.stderr, flush=True)
    res = {"parts": parts, "seconds": time.perf_counter() - t0}
    if a.json:
        print(json.dumps(res, indent=2))
    return 0 if all(r["ok"] for r in parts.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
