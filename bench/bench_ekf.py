"""Benchmark: reduced vs full-order EKF cost per 2 ms measurement interval (issue 5).

One interval = prediction over 2 ms (20 RK4 substeps of 0.1 ms for the reduced model; local
linearisation for the full one) + correction with 6 measurements.  The reduced EKF runs with
its default numba kernels ("reduced") and with the numpy reference path ("reduced_python").  Runs the 3 s semicircle
study (truth + sensors + observer) and times each observer step.  Single-threaded BLAS.
Usage: python bench/bench_ekf.py [--duration S] [--skip-full] [--mechanism FILE]
Writes bench/results/ekf.json (the six-bar), or ekf_<file stem>.json with --mechanism (issue #16:
one figure per shipped example; the duration then defaults to the file's motion).
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flexobs_core.estimation.observer import ObserverConfig, make_observer  # noqa: E402
from flexobs_core.studies.study import run_study  # noqa: E402


def stats(ms):
    ms = np.asarray(ms)
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "mean": float(ms.mean()),
            "n": int(ms.size)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None, help="default: the motion's (3 s)")
    ap.add_argument("--skip-full", action="store_true")
    ap.add_argument("--mechanism", type=Path, help="mechanism YAML (default: the six-bar)")
    a = ap.parse_args()
    mech = str(a.mechanism) if a.mechanism else None
    out = {}
    for kind in ("reduced", "reduced_python") + (() if a.skip_full else ("full",)):
        if kind == "reduced_python":
            obs = make_observer("reduced", mechanism=mech, config=ObserverConfig(backend="python"))
        else:
            obs = make_observer(kind, mechanism=mech)
        t0 = time.perf_counter()
        res = run_study(obs, duration=a.duration, settle=0.0, mechanism=mech)
        out[kind] = {"state_dim": obs.nz, "predictor": obs.predictor, "backend": obs.backend,
                     "step_ms": stats(res.step_ms),
                     "study_wall_s": time.perf_counter() - t0,
                     "tip_rms_error_m": [res.metrics["rms_error"]["tip_x"], res.metrics["rms_error"]["tip_y"]]}
        s = out[kind]["step_ms"]
        print(f"{kind:14s} EKF ({obs.nz} states, {obs.predictor}, {obs.backend}): per 2 ms interval median {s['median']:.3f} ms, "
              f"p99 {s['p99']:.3f} ms, mean {s['mean']:.3f} ms")
    out["numba_over_python_speedup"] = (out["reduced_python"]["step_ms"]["median"]
                                        / out["reduced"]["step_ms"]["median"])
    print(f"numba kernels: {out['numba_over_python_speedup']:.1f}x faster than the numpy path (median step)")
    out["load_avg"] = os.getloadavg()
    if "full" in out:
        ratio = out["full"]["step_ms"]["median"] / out["reduced"]["step_ms"]["median"]
        out["full_over_reduced_cost"] = ratio
        print(f"reduced EKF is {ratio:.1f}x cheaper than the full-order EKF (median step)")
    out["real_time_budget_ms"] = 2.0
    out["mechanism"] = mech or "six_bar"
    name = f"ekf_{a.mechanism.stem}.json" if a.mechanism else "ekf.json"
    p = Path(__file__).resolve().parent / "results" / name
    p.parent.mkdir(exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print("wrote", p)


if __name__ == "__main__":
    main()
