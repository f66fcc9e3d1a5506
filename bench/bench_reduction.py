"""Benchmark: reduced (modified Craig-Bampton) vs full right-hand side, and mesh refinement (issue 4).

For each mesh refinement (elements per link x1, x2, x4) and each backend (numpy; numba when
installed) the full model (eq. 2) and the reduced model (eq. 9, 8 masters + 5 interior modes,
r = 13) are timed *in the same run, interleaved*, on the same sequence of states: the
semicircle's configurations at 0.1 ms spacing (what an integrator feeds them; the loop
closures warm-start as in use).  Reported per call, best of several repeats (the machine is
shared):  ``rhs`` (state derivative),  ``matrices`` (M, C, K, F),  ``curvature`` (reduced
C_kappa(q)), and the EKF's model work per 2 ms interval: 13 matrix evaluations (7 at distinct
q, 6 at the same q with different q_dot: finite differences of the Jacobian) + 7 curvature
evaluations.  Single-threaded BLAS; times are the thread's CPU time (time.thread_time), which
is robust to the other processes of a shared machine (wall time is also written).
Usage: python bench/bench_reduction.py [--refine 1 2 4] [--n 400] [--repeats 7]
Writes bench/results/reduction.json.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flexobs_core.kernels import reduction_kernels as rk  # noqa: E402
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.model.mechanism import load_mechanism  # noqa: E402
from flexobs_core.reduction.reduced_model import ReducedModel  # noqa: E402
from flexobs_core.simulation.trajectory import ReferenceMotion  # noqa: E402


def _full(mech, backend):
    try:
        return FullModel(mech, backend=backend)
    except TypeError:          # a FullModel without backends: numpy only
        if backend != "numpy":
            raise
        return FullModel(mech)


def _best(fun, n, repeats, clock=time.thread_time):
    """Best (min over repeats) time per call [us] of fun(i) for i in range(n)."""
    best = np.inf
    for _ in range(repeats):
        t0 = clock()
        for i in range(n):
            fun(i)
        best = min(best, (clock() - t0) / n)
    return 1e6 * best


def bench_one(refine, backend, n, repeats, Qs, Qds):
    mech = load_mechanism(refine=refine)
    full = _full(mech, backend)
    t0 = time.perf_counter()
    red = ReducedModel(full, n_interior=5, backend=backend)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    nf, nr = full.n, red.r
    yf = np.zeros((n, 2 * nf))
    yr = np.zeros((n, 2 * nr))
    yf[:, : full.n_q], yf[:, nf: nf + full.n_q] = Qs[:n], Qds[:n]
    yr[:, : red.n_q], yr[:, nr: nr + red.n_q] = Qs[:n], Qds[:n]
    yf[:, full.n_q: nf] = 1e-5 * rng.standard_normal((n, full.n_u))
    yr[:, red.n_q: nr] = 1e-5 * rng.standard_normal((n, nr - red.n_q))
    tau = np.array([0.5, -0.3, 0.05])
    # warm up (compilation, caches)
    for i in range(3):
        full.rhs(0.0, yf[i], tau)
        red.rhs(0.0, yr[i], tau)
        red.curvature_matrix(Qs[i])
    res = {"refine": refine, "backend": backend, "n_full": nf, "r": nr,
           "n_elements": int(mech.summary()["n_elements"]), "build_reduced_s": build_s}
    # interleave: full, reduced, full, reduced ... (min over repeats of each)
    f_rhs, r_rhs, f_mat, r_mat, r_curv = [], [], [], [], []
    for _ in range(repeats):
        f_rhs.append(_best(lambda i: full.rhs(0.0, yf[i], tau), n, 1))
        r_rhs.append(_best(lambda i: red.rhs(0.0, yr[i], tau), n, 1))
        f_mat.append(_best(lambda i: full.matrices(Qs[i], Qds[i]), n, 1))
        r_mat.append(_best(lambda i: red.matrices(Qs[i], Qds[i]), n, 1))
        r_curv.append(_best(lambda i: red.curvature_matrix(Qs[i]), n, 1))
    res.update({"full_rhs_us": min(f_rhs), "reduced_rhs_us": min(r_rhs),
                "full_matrices_us": min(f_mat), "reduced_matrices_us": min(r_mat),
                "reduced_curvature_us": min(r_curv)})
    res["wall_full_rhs_us"] = _best(lambda i: full.rhs(0.0, yf[i], tau), n, 3, time.perf_counter)
    res["wall_reduced_rhs_us"] = _best(lambda i: red.rhs(0.0, yr[i], tau), n, 3, time.perf_counter)
    res["rhs_speedup"] = res["full_rhs_us"] / res["reduced_rhs_us"]
    res["matrices_speedup"] = res["full_matrices_us"] / res["reduced_matrices_us"]

    # the EKF's model work per 2 ms interval (observer.py: _linear + FD Jacobian + g_jac)
    def ekf_like(i):
        q, qd = Qs[i], Qds[i]
        red.matrices(q, qd)
        for c in range(3):
            for s in (1e-6, -1e-6):
                dq = np.zeros(3)
                dq[c] = s
                red.matrices(q + dq, qd)
                red.matrices(q, qd + dq)
        red.curvature_matrix(q)
        for c in range(3):
            for s in (1e-6, -1e-6):
                dq = np.zeros(3)
                dq[c] = s
                red.curvature_matrix(q + dq)
    res["ekf_model_work_per_interval_us"] = _best(ekf_like, max(n // 10, 20), repeats)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refine", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--n", type=int, default=400, help="states per timing loop")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backends", nargs="+", default=None)
    a = ap.parse_args()
    backends = a.backends or (["numpy"] + (["numba"] if rk.HAVE_NUMBA else []))
    ref = ReferenceMotion(FullModel(load_mechanism()))
    # semicircle states at 0.1 ms spacing, from its fastest part (mid-motion)
    t = 1.2 + 1e-4 * np.arange(a.n)
    Qs = np.array([ref.q(x) for x in t])
    Qds = np.array([ref.qd(x) for x in t])
    rows = []
    print(f"{'backend':>7} {'refine':>6} {'n':>4} {'r':>3} | {'full rhs':>9} {'red rhs':>8} {'x':>6} | "
          f"{'full mat':>9} {'red mat':>8} {'x':>6} | {'red curv':>8} | {'EKF/2ms':>8}   [us]")
    for backend in backends:
        for refine in a.refine:
            r = bench_one(refine, backend, a.n, a.repeats, Qs, Qds)
            rows.append(r)
            print(f"{backend:>7} {refine:6d} {r['n_full']:4d} {r['r']:3d} | {r['full_rhs_us']:9.1f} "
                  f"{r['reduced_rhs_us']:8.1f} {r['rhs_speedup']:6.1f} | {r['full_matrices_us']:9.1f} "
                  f"{r['reduced_matrices_us']:8.1f} {r['matrices_speedup']:6.1f} | "
                  f"{r['reduced_curvature_us']:8.1f} | {r['ekf_model_work_per_interval_us']:8.1f}")
    out = {"rows": rows, "note": __doc__.split("\n\n")[0],
           "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                       "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}}
    for backend in backends:
        bk = [r for r in rows if r["backend"] == backend]
        base = next((r for r in bk if r["refine"] == 1), None)
        if base:
            out[f"{backend}_scaling"] = {
                str(r["refine"]): {"full_rhs_vs_refine1": r["full_rhs_us"] / base["full_rhs_us"],
                                   "reduced_rhs_vs_refine1": r["reduced_rhs_us"] / base["reduced_rhs_us"]}
                for r in bk}
            for r in bk:
                print(f"{backend}: refine x{r['refine']}: full rhs x{r['full_rhs_us'] / base['full_rhs_us']:.2f}, "
                      f"reduced rhs x{r['reduced_rhs_us'] / base['reduced_rhs_us']:.2f} (vs refine 1)")
    p = Path(__file__).resolve().parent / "results" / "reduction.json"
    p.parent.mkdir(exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print("wrote", p)


if __name__ == "__main__":
    main()
