"""Benchmark: the plant (full model, eq. 2, Newmark at 0.1 ms) in real time (issue 3, Performance).

Requirement: real-time factor >= 2 on one core (goal 5) for the plant at 0.1 ms steps.
For both backends of FullModel (numpy reference, numba) it measures, on the semicircle:

- us per call of ``matrices(q, qd)`` and ``accel(x, xd, tau)`` at a new configuration every
  call (the states of a 0.1 ms trajectory: the closure warm-starts as in use), best of repeats;
- us per ``Newmark.step`` and the real-time factor of the plant loop: 1 s of the semicircle
  (10 000 steps of 0.1 ms, torques held over each 2 ms sample as the 500 Hz plant node does),
  with per-step and per-sample (20 steps) latency percentiles (jitter), once with 20
  ``Newmark.step`` calls per sample and once with ``Newmark.advance(tau, 20)``;
  "rtf" is simulated time / wall time; "rtf_cpu" uses the process CPU time instead (the
  same run without the time other jobs on a shared machine took the core away);
- the RTF of ``simulate_open_loop`` (which also evaluates the torque spline every step);
- numba's first-call latency: in a fresh process with an empty cache (compile) and with the
  cache filled (what the ROS node pays at start-up after the first run on a machine).

Single thread: OMP/OPENBLAS/MKL/NUMBA threads are set to 1 before numpy is imported.
OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE (set on some machines here, see the environment notes)
are left as they are and recorded: the numba hot loop calls no BLAS.  The machine may be
shared with other jobs: the load average is recorded, and every timing is a best (min) over
repeats; the RTF runs report best and median.
Usage: python bench/bench_plant.py [--repeats 5] [--numpy-seconds 0.2] [--no-compile]
Writes bench/results/plant.json.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
try:
    import flexobs_core  # noqa: F401
except ImportError:  # run from a checkout without the package installed
    sys.path.insert(0, str(ROOT / "src" / "flexobs_core"))

import numpy as np  # noqa: E402

from flexobs_core.kernels import fast_kernels as fk  # noqa: E402
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.simulation.integrators import Newmark  # noqa: E402
from flexobs_core.simulation.simulate import simulate_open_loop  # noqa: E402
from flexobs_core.simulation.trajectory import ReferenceMotion  # noqa: E402

H = 1e-4          # plant step [s]
SAMPLE = 2e-3     # plant node period (500 Hz) [s]


def _best(fun, n, repeats, chunk=50):
    """Time per call [us] of fun(i), i in range(n), repeated: (best, median) over chunks of
    `chunk` calls (short chunks: a shared machine's preemptions spoil few of them)."""
    times = []
    for _ in range(repeats):
        for i0 in range(0, n, chunk):
            i1 = min(n, i0 + chunk)
            t0 = time.perf_counter()
            for i in range(i0, i1):
                fun(i)
            times.append((time.perf_counter() - t0) / (i1 - i0))
    return 1e6 * float(np.min(times)), 1e6 * float(np.median(times))


def _states(ref, model, t0, n):
    """A 0.1 ms trajectory (q, qd, x, xd, tau) of the semicircle from t0, small elastic part."""
    rng = np.random.default_rng(0)
    t = t0 + H * np.arange(n)
    Q, Qd = ref.q(t), np.array([ref.qd(ti) for ti in t])
    U = 1e-4 * np.cumsum(rng.standard_normal((n, model.n_u)), axis=0) / np.sqrt(n)
    Ud = 1e-2 * rng.standard_normal((n, model.n_u))
    X, Xd = np.hstack([Q, U]), np.hstack([Qd, Ud])
    T = np.array([ref.torque(ti) for ti in t])
    return Q, Qd, X, Xd, T


def per_call(backend, ref, n, repeats):
    model = FullModel(backend=backend)
    Q, Qd, X, Xd, T = _states(ref, model, 1.0, n)
    model.matrices(Q[0], Qd[0])
    model.accel(X[0], Xd[0], T[0])
    out = {}
    for key, fun in (("matrices", lambda i: model.matrices(Q[i], Qd[i])),
                     ("accel", lambda i: model.accel(X[i], Xd[i], T[i])),
                     ("matrices_same_q", lambda i: model.matrices(Q[0], Qd[i]))):
        out[key + "_us"], out[key + "_us_median"] = _best(fun, n, repeats)
    integ = Newmark(model, H, x0=X[0], v0=Xd[0], tau0=T[0])
    state = (integ.x, integ.v, integ.a, integ.t)
    best = []
    for _ in range(repeats):
        integ.x, integ.v, integ.a, integ.t = state
        best.append(_best(lambda i: integ.step(T[0]), n, 1))
    out["newmark_step_us"] = min(b[0] for b in best)
    out["newmark_step_us_median"] = float(np.median([b[1] for b in best]))
    return out


def plant_run(backend, ref, seconds, advance=False):
    """The plant loop: Newmark at 0.1 ms, torque held over each 2 ms sample (as the node does):
    20 calls of Newmark.step, or one Newmark.advance(tau, 20) (same numbers) per sample."""
    model = FullModel(backend=backend)
    x0 = np.zeros(model.n)
    x0[: model.n_q] = ref.q(0.0)
    integ = Newmark(model, H, x0=x0, tau0=ref.torque(0.0))
    ratio = int(round(SAMPLE / H))
    n_samples = int(round(seconds / SAMPLE))
    steps = np.empty(n_samples * ratio)
    samples = np.empty(n_samples)
    pc = time.perf_counter
    c_start = time.process_time()
    t_start = pc()
    k = 0
    for s in range(n_samples):
        ts = pc()
        tau = ref.torque(s * SAMPLE)
        if advance:
            integ.advance(tau, ratio)
        else:
            for _ in range(ratio):
                t0 = pc()
                integ.step(tau)
                steps[k] = pc() - t0
                k += 1
        samples[s] = pc() - ts
    wall = pc() - t_start
    cpu = time.process_time() - c_start
    tip_err = float(np.linalg.norm(model.tip_position(integ.x) - ref.tip(integ.t)))
    return {"sim_seconds": seconds, "wall_s": wall, "cpu_s": cpu, "rtf": seconds / wall,
            "rtf_cpu": seconds / cpu, "loop": "advance" if advance else "step",
            "step_us": None if advance else _pcts(1e6 * steps), "sample_us": _pcts(1e6 * samples),
            "final_tip_error_m": tip_err}


def _pcts(a):
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "p99.9": float(np.percentile(a, 99.9)),
            "max": float(np.max(a)), "mean": float(np.mean(a))}


def simulate_rtf(backend, ref, seconds):
    model = FullModel(backend=backend)
    simulate_open_loop(model, ref, t_end=0.01)      # warm up
    t0 = time.perf_counter()
    simulate_open_loop(model, ref, t_end=seconds)
    return seconds / (time.perf_counter() - t0)


_FIRST_CALL = r"""
import time, json
t0 = time.perf_counter()
import numpy as np
from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.integrators import Newmark
t1 = time.perf_counter()
fm = FullModel(backend="numba")
t2 = time.perf_counter()
q = fm.mech.q_star; qd = np.array([0.1, -0.2, 0.3])
fm.matrices(q, qd)
t3 = time.perf_counter()
x = np.r_[q, np.zeros(fm.n_u)]
integ = Newmark(fm, 1e-4, x0=x, tau0=np.zeros(3))
integ.step(np.zeros(3))
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "construct_s": t2 - t1, "first_matrices_s": t3 - t2,
                  "first_newmark_s": t4 - t3, "first_call_total_s": t4 - t1}))
"""


def first_call_latency():
    """Fresh processes with an empty numba cache (compile), then with that cache filled."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src" / "flexobs_core"),
                                         env.get("PYTHONPATH", "")])
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env["NUMBA_CACHE_DIR"] = cache
        for label in ("cold_compile", "cached"):
            r = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True,
                               text=True, timeout=900)
            if r.returncode != 0:
                raise RuntimeError(r.stderr)
            out[label] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n", type=int, default=2000, help="calls per timing (numba)")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated plant time (numba)")
    ap.add_argument("--numpy-seconds", type=float, default=0.2, help="simulated time (numpy)")
    ap.add_argument("--no-compile", action="store_true", help="skip the first-call subprocesses")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "plant.json"))
    args = ap.parse_args()
    backends = ["numpy"] + (["numba"] if fk.HAVE_NUMBA else [])
    load0 = os.getloadavg()
    ref = ReferenceMotion(FullModel(backend=backends[-1]))
    res = {"backends": {}, "requirement": {"rtf_min": 2.0, "rtf_goal": 5.0, "h_s": H}}
    for be in backends:
        fast = be == "numba"
        n = args.n if fast else max(50, args.n // 10)
        print(f"[{be}] per call ...", flush=True)
        r = per_call(be, ref, n, args.repeats)
        secs = args.seconds if fast else args.numpy_seconds
        runs = [plant_run(be, ref, secs) for _ in range(3 if fast else 1)]
        best = max(runs, key=lambda x: x["rtf"])
        r["plant"] = best
        r["plant_rtf_runs"] = [x["rtf"] for x in runs]
        r["plant_rtf_median"] = float(np.median(r["plant_rtf_runs"]))
        r["simulate_open_loop_rtf"] = simulate_rtf(be, ref, secs)
        if fast:
            runs = [plant_run(be, ref, secs, advance=True) for _ in range(3)]
            r["plant_advance"] = max(runs, key=lambda x: x["rtf"])
            r["plant_advance_rtf_runs"] = [x["rtf"] for x in runs]
        res["backends"][be] = r
        print(f"[{be}] best (median) us per call: matrices {r['matrices_us']:.1f} "
              f"({r['matrices_us_median']:.1f})  accel {r['accel_us']:.1f} ({r['accel_us_median']:.1f})  "
              f"Newmark step {r['newmark_step_us']:.1f} ({r['newmark_step_us_median']:.1f});  plant RTF {best['rtf']:.2f} "
              f"(median {r['plant_rtf_median']:.2f}, cpu {best['rtf_cpu']:.2f})  step p50/p99/max "
              f"{best['step_us']['p50']:.1f}/{best['step_us']['p99']:.1f}/"
              f"{best['step_us']['max']:.0f} us  2 ms sample p99/max "
              f"{best['sample_us']['p99']:.0f}/{best['sample_us']['max']:.0f} us  "
              f"simulate_open_loop RTF {r['simulate_open_loop_rtf']:.2f}", flush=True)
        if fast:
            pa = r["plant_advance"]
            print(f"[{be}] plant with Newmark.advance(tau, 20): RTF {pa['rtf']:.2f} "
                  f"(cpu {pa['rtf_cpu']:.2f})  2 ms sample p50/p99/max "
                  f"{pa['sample_us']['p50']:.0f}/{pa['sample_us']['p99']:.0f}/"
                  f"{pa['sample_us']['max']:.0f} us", flush=True)
    if fk.HAVE_NUMBA and not args.no_compile:
        print("[numba] first-call latency (fresh processes) ...", flush=True)
        res["numba_first_call"] = fc = first_call_latency()
        print(f"[numba] first call: cold (compile) {fc['cold_compile']['first_call_total_s']:.1f} s, "
              f"cached {fc['cached']['first_call_total_s']:.2f} s", flush=True)
    if "numba" in res["backends"]:
        a, b = res["backends"]["numpy"], res["backends"]["numba"]
        res["speedup"] = {k: a[k] / b[k] for k in ("matrices_us", "accel_us", "newmark_step_us")}
        req = res["requirement"]
        req["rtf_wall"] = {"step": b["plant"]["rtf"], "advance": b["plant_advance"]["rtf"]}
        req["rtf_cpu"] = {"step": b["plant"]["rtf_cpu"], "advance": b["plant_advance"]["rtf_cpu"]}
        req["note"] = ("rtf_wall counts the time other jobs of a shared machine held the core; "
                       "rtf_cpu is the same run on the CPU time the process got (one core)")
        req["met"] = max(req["rtf_wall"].values()) >= 2.0
        req["goal_met"] = max(req["rtf_wall"].values()) >= 5.0
        req["goal_met_cpu"] = max(req["rtf_cpu"].values()) >= 5.0
    res["env"] = {
        "python": platform.python_version(), "numpy": np.__version__,
        "numba": getattr(sys.modules.get("numba"), "__version__", None),
        "machine": platform.machine(), "processor": _cpu_model(), "cpus": os.cpu_count(),
        "loadavg_before": load0, "loadavg_after": os.getloadavg(),
        "calibration_ns_per_dependent_fma": _calibration(),
        "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                    "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")},
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE"),
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")


def _calibration():
    """ns per dependent multiply-add in a numba loop (~0.57 on this machine kind when idle):
    how much of the core the run got, for reading the numbers of a shared machine."""
    if not fk.HAVE_NUMBA:
        return None
    import numba

    @numba.njit
    def chain(a, b, n):
        s = 0.0
        for _ in range(n):
            for i in range(a.shape[0]):
                s += a[i] * b[i]
        return s

    a = np.random.default_rng(0).random(1000)
    chain(a, a, 1)
    best = np.inf
    for _ in range(20):
        t0 = time.perf_counter()
        chain(a, a, 200)
        best = min(best, (time.perf_counter() - t0) / 2e5 * 1e9)
    return best


def _cpu_model():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    main()
