"""Benchmark: the estimator core's asynchronous fusion per sensor profile (issue #17).

For each shipped sensor profile, the plant's event stream over the semicircle (six-bar,
``profile_study.simulate_profile``, seed 0) is fed part by part to a fresh ``EstimatorCore``
(reduced filter, default parameters) and every ``add`` call is timed: per update (calls that
fused an event with a measurement), per call (every message), and the core's CPU share of one
core at the profile's message rate (busy time / stamp time).  Accuracy over --seeds noise draws
(``profile_study.run_profile_study``): RMS joint and tip position errors against the truth.
Single-threaded BLAS.  Usage: python bench/bench_fusion.py [--duration S] [--seeds N]
[--profiles a,b,...].  Writes bench/results/fusion.json.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flexobs_core.estimation.config import EstimatorConfig, make_core_observer  # noqa: E402
from flexobs_core.estimation.estimator import EstimatorCore  # noqa: E402
from flexobs_core.simulation.sensor_profile import shipped_profiles  # noqa: E402
from flexobs_core.studies.profile_study import run_profile_study, simulate_profile  # noqa: E402


def stats(ms):
    ms = np.asarray(ms)
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "mean": float(ms.mean()), "n": int(ms.size)}


def time_profile(base, profile, duration):
    events, truth, names = simulate_profile(profile, duration=duration, settle=0.0)
    core = EstimatorCore(EstimatorConfig(), observer=copy.deepcopy(base))
    upd, calls = [], []
    busy = 0.0
    for stamp, kind, v in events:
        t0 = time.perf_counter()
        outs = core.add(kind, stamp, names[kind], v)
        dt = (time.perf_counter() - t0) * 1e3
        busy += dt
        calls.append(dt)
        if outs:
            upd.append(dt)
    span_s = (events[-1][0] - events[0][0]) * 1e-9
    st = core.status(timing=False)
    return {"messages": len(events), "messages_per_s": len(events) / span_s, "updates": len(upd),
            "per_update_ms": stats(upd), "per_message_ms": stats(calls),
            "core_cpu_percent_of_one_core": 100.0 * busy * 1e-3 / span_s,
            "counters": {k: st[k] for k in ("events_fused", "partial_updates", "torque_events",
                                             "refiltered_parts", "late_parts", "initializations")}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None, help="motion time [s] (default: the motion's, 3 s)")
    ap.add_argument("--seeds", type=int, default=10, help="noise draws for the accuracy figures (default 10)")
    ap.add_argument("--profiles", default=",".join(shipped_profiles()))
    a = ap.parse_args()
    base = make_core_observer(EstimatorConfig())
    out = {"profiles": {}, "load_avg_start": os.getloadavg()}
    for name in a.profiles.split(","):
        r = time_profile(base, name, a.duration)
        acc = {"q": [], "tip_position": []}
        for seed in range(a.seeds):
            res = run_profile_study(copy.deepcopy(base), name, seed=seed, duration=a.duration)
            m = res.metrics["rms_error"]
            acc["q"].append(float(np.sqrt(np.mean([m[k] ** 2 for k in ("q1", "q2", "q3")]))))
            acc["tip_position"].append(float(m["tip_position"]))
        r["rms_over_seeds"] = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in acc.items()}
        r["rms_per_seed"] = acc
        out["profiles"][name] = r
        u, c = r["per_update_ms"], r["per_message_ms"]
        print(f"{name:12s} {r['messages_per_s']:6.0f} msg/s: per update median {u['median']:.3f} ms p99 "
              f"{u['p99']:.3f}; per message median {c['median']:.3f} ms; core {r['core_cpu_percent_of_one_core']:.0f} % "
              f"of a core; RMS over {a.seeds} seeds: joints {r['rms_over_seeds']['q'] * 1e3:.3f} mrad, tip "
              f"{r['rms_over_seeds']['tip_position'] * 1e3:.3f} mm", flush=True)
    if "aligned" in out["profiles"]:
        ref = out["profiles"]["aligned"]["rms_over_seeds"]
        for r in out["profiles"].values():
            r["rms_vs_aligned"] = {k: r["rms_over_seeds"][k] / ref[k] - 1.0 for k in ref}
    out["load_avg_end"] = os.getloadavg()
    path = Path(__file__).resolve().parent / "results" / "fusion.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
