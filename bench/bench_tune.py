"""Benchmark and acceptance figures of `flexobs tune` (issue #20): noise tuning without truth.

Per case (plant recording of the six-bar's semicircle, 3 s + 0.5 s settle at 500 Hz, noise
seed 1; the estimator's shipped parameters as the start):

* nominal      the plant's sensor noise as the mechanism file's (Table 3), payload x1
* noise_x0.5   every channel's sigma x 0.5 (torques included)
* noise_x2     every channel's sigma x 2
* payload_1.1  nominal noise, the truth's payload x 1.1 (the observer keeps x1)

1. ``tuning.tune`` (maximum likelihood of the innovations, Nelder-Mead in log space, budget
   --budget) from the measurements alone;
2. a truth-based sweep of the same five parameters: coordinate descent on a log grid around the
   current best (q_model*: +-2 decades in 0.5 steps; scales: +-0.6 decade in 0.15 steps), --passes
   passes, minimising tip/tip_start + joint/joint_start; the best tip elastic RMS and the best
   joint RMS over every point it evaluated are the references;
3. acceptance: tuned tip and joint RMS <= 1.1 x those references, mean NIS in [0.8, 1.25] x m,
   and on the nominal recording every tuned value within a factor 3 of the shipped one.

Usage: python bench/bench_tune.py [--cases a,b] [--budget N] [--passes P] [--jobs J]
Writes bench/results/tune.json (the figures quoted in docs/tuning.md).

``--als SEEDS`` (bench/results/tune_als.json): the acceptance on a yardstick averaged over
recordings: per case, one recording per seed; ``tuning_als.tune_als`` on each (its own
recording, as a user would); the truth sweep above minimising the *mean over the recordings*
of the errors (each point run on every recording), or with ``--passes 0`` the best sets of the
earlier per-recording sweeps (tune.json, tune_seed2.json) run on every recording; ratios of
the seed-mean errors.
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flexobs_core.studies import tuning as T  # noqa: E402
from flexobs_core.studies import tuning_criteria as TC  # noqa: E402
from flexobs_core.studies import tuning_report as TR  # noqa: E402

CASES = {"nominal": (1.0, 1.0), "noise_x0.5": (0.5, 1.0), "noise_x2": (2.0, 1.0),
         "payload_1.1": (1.0, 1.1)}
SHIPPED = {"q_model": 1e-6, "q_model_rigid": 1e-6, "sigma_scale_angles": 1.0,
           "sigma_scale_curvatures": 1.0, "torque_sigma_scale": 1.0}
GRID = {"q_model": np.arange(-2.0, 2.01, 0.5), "q_model_rigid": np.arange(-2.0, 2.01, 0.5),
        "sigma_scale_angles": np.arange(-0.6, 0.61, 0.15),
        "sigma_scale_curvatures": np.arange(-0.6, 0.61, 0.15),
        "torque_sigma_scale": np.arange(-0.6, 0.61, 0.15)}
BURN_IN = 0.1


def descend(score, start, passes):
    """Coordinate descent of ``score(values)`` on the log grid GRID around the current best."""
    best, best_s = dict(start), score(start)
    for _ in range(passes):
        for p in T.PARAMS:
            centre = math.log10(best[p])
            for off in GRID[p]:
                v = dict(best)
                lo, hi = T.BOUNDS[p]
                v[p] = float(min(max(10 ** (centre + off), lo), hi))
                sv = score(v)
                if sv < best_s:
                    best_s, best = sv, v
    return best


def truth_sweep(tuner, rec, start, passes):
    """Coordinate descent on the truth errors (see the module docstring)."""
    evals = []
    cache = {}

    def err(values):
        key = tuple(round(math.log10(values[p]), 6) for p in T.PARAMS)
        if key not in cache:
            ev = tuner.evaluate(values, keep=True)
            e = T.truth_errors(ev, rec, skip=BURN_IN) if ev.stamps.size else None
            ok = e is not None and math.isfinite(ev.criterion)
            cache[key] = (e, ev)
            evals.append({"values": dict(values), "errors": e, "nis_mean": ev.nis_mean,
                          "nis_over_m": ev.nis_mean / ev.meas_dim, "criteria": dict(ev.criteria),
                          "feasible": ok})
        return cache[key]

    e0, _ = err(start)
    norm = (e0["tip_elastic_rms"], e0["joint_rms"])

    def score(e):
        return math.inf if e is None else e["tip_elastic_rms"] / norm[0] + e["joint_rms"] / norm[1]

    def score_of(values):
        e, ev = err(values)
        return score(e) if math.isfinite(ev.criterion) else math.inf

    best = descend(score_of, start, passes)
    feas = [x for x in evals if x["feasible"]]
    tip = min(feas, key=lambda x: x["errors"]["tip_elastic_rms"])
    joint = min(feas, key=lambda x: x["errors"]["joint_rms"])
    return {"evaluations": len(evals), "points": evals,
            "best_combined": {"values": best, "errors": err(best)[0]},
            "best_tip": {"values": tip["values"], "errors": tip["errors"]},
            "best_joint": {"values": joint["values"], "errors": joint["errors"]}}


def run_case(name, budget, passes, seed):
    noise, payload = CASES[name]
    t0 = time.perf_counter()
    rec = T.simulate_recording(noise_scale=noise, payload_factor=payload, seed=seed)
    t_rec = time.perf_counter() - t0
    tuner = T.Tuner(rec.parts, {}, burn_in=BURN_IN)
    search = T.tune(tuner, budget=budget)
    tuned_err = T.truth_errors(search.best, rec, skip=BURN_IN)
    start_err = T.truth_errors(search.start, rec, skip=BURN_IN)
    t1 = time.perf_counter()
    sweep = truth_sweep(tuner, rec, SHIPPED, passes)
    t_sweep = time.perf_counter() - t1
    m = search.best.meas_dim
    ratio_tip = tuned_err["tip_elastic_rms"] / sweep["best_tip"]["errors"]["tip_elastic_rms"]
    ratio_joint = tuned_err["joint_rms"] / sweep["best_joint"]["errors"]["joint_rms"]
    nis_ratio = search.best.nis_mean / m
    acc = {"tip_within_10pct": bool(ratio_tip <= 1.10), "joint_within_10pct": bool(ratio_joint <= 1.10),
           "nis_in_band": bool(0.8 <= nis_ratio <= 1.25), "tip_ratio_to_sweep_best": ratio_tip,
           "joint_ratio_to_sweep_best": ratio_joint, "nis_over_m": nis_ratio}
    expect = dict(SHIPPED)
    if noise != 1.0:
        for k in ("sigma_scale_angles", "sigma_scale_curvatures", "torque_sigma_scale"):
            expect[k] = noise
    acc["value_ratio_to_expected"] = {k: search.best.values[k] / expect[k] for k in T.PARAMS}
    if name == "nominal":
        acc["shipped_within_factor_3"] = {k: bool(1 / 3 <= r <= 3)
                                          for k, r in acc["value_ratio_to_expected"].items()}
    rep = TR.report(search, BURN_IN)
    for k in ("history",):
        rep.pop(k)
    for k in ("start", "best"):
        rep[k].pop("autocorrelation")
    sweep.pop("points")
    return name, {"noise_scale": noise, "payload_factor": payload, "seed": seed,
                  "recording_s": float((rec.stamps[-1] - rec.stamps[0]) * 1e-9),
                  "tuned": search.best.values, "tuned_errors": tuned_err, "start_errors": start_err,
                  "search": rep, "sweep": sweep, "acceptance": acc,
                  "seconds": {"recording": t_rec, "setup": search.setup_seconds,
                              "search": search.seconds, "sweep": t_sweep}}


def _spearman(a, b):
    from scipy.stats import spearmanr
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    return float(spearmanr(a[ok], b[ok]).statistic) if ok.sum() > 2 else math.nan


def screen_case(name, res, passes, horizon):
    """Every criterion (tuning_criteria.CRITERIA, the multi-step one ``horizon`` samples ahead) at every
    point of the truth sweep on this case's recording, and at the tuned set: which point each
    criterion would choose among them (its truth errors against the sweep's best), and its rank
    correlation with the truth errors; the sweep's best sets rescaled to NIS = m (same gain)."""
    noise, payload = CASES[name]
    rec = T.simulate_recording(noise_scale=noise, payload_factor=payload, seed=res["seed"])
    tuner = T.Tuner(rec.parts, {}, burn_in=BURN_IN, horizon=horizon)
    sweep = truth_sweep(tuner, rec, SHIPPED, passes)
    pts = [p for p in sweep["points"] if p["feasible"]]
    ev = tuner.evaluate(res["tuned"], keep=True)
    tuned = {"values": res["tuned"], "errors": T.truth_errors(ev, rec, skip=BURN_IN),
             "criteria": dict(ev.criteria), "nis_over_m": ev.nis_mean / ev.meas_dim}
    bt = sweep["best_tip"]["errors"]["tip_elastic_rms"]
    bj = sweep["best_joint"]["errors"]["joint_rms"]
    out = {"horizon": horizon, "points": len(pts), "best_tip": sweep["best_tip"],
           "best_joint": sweep["best_joint"], "tuned": tuned, "criteria": {}}
    cand = pts + [tuned]
    for c in TC.CRITERIA:
        vals = [p["criteria"].get(c, math.nan) for p in cand]
        i = int(np.nanargmin(vals))
        e = cand[i]["errors"]
        out["criteria"][c] = {
            "chosen": "tuned" if i == len(pts) else "sweep point", "values": cand[i]["values"],
            "tip_ratio": e["tip_elastic_rms"] / bt, "joint_ratio": e["joint_rms"] / bj,
            "nis_over_m": cand[i]["nis_over_m"],
            "spearman_tip": _spearman(vals, [p["errors"]["tip_elastic_rms"] for p in cand]),
            "spearman_joint": _spearman(vals, [p["errors"]["joint_rms"] for p in cand]),
            "at_tuned": tuned["criteria"][c],
            "at_best_tip": next(p["criteria"][c] for p in pts if p["values"] == sweep["best_tip"]["values"]),
            "at_best_joint": next(p["criteria"][c] for p in pts if p["values"] == sweep["best_joint"]["values"])}
    # the sweep's best sets at NIS = m: Q and R x (NIS/m), the same gain
    out["rescaled"] = {}
    for k in ("best_tip", "best_joint"):
        p0 = next(p for p in pts if p["values"] == sweep[k]["values"])
        v = T.rescale(sweep[k]["values"], p0["nis_over_m"])
        e2 = tuner.evaluate(v, keep=True)
        out["rescaled"][k] = {"values": v, "errors": T.truth_errors(e2, rec, skip=BURN_IN),
                              "nis_over_m": e2.nis_mean / e2.meas_dim, "nis_over_m_before": p0["nis_over_m"]}
    return name, out


def retune_case(name, res, criterion, budget, horizon):
    """``tuning.tune`` with another criterion on this case's recording, started from the
    likelihood's tuned set (its level and sensor noise; the gain-only criteria keep the angle
    scale and end at NIS = m): the truth errors against the sweep's best (run_case's)."""
    noise, payload = CASES[name]
    rec = T.simulate_recording(noise_scale=noise, payload_factor=payload, seed=res["seed"])
    tuner = T.Tuner(rec.parts, {}, burn_in=BURN_IN, criterion=criterion,
                    horizon=horizon if criterion.startswith("pem_ahead") else 0)
    tuner.start = dict(res["tuned"])
    search = T.tune(tuner, budget=budget)
    e = T.truth_errors(search.best, rec, skip=BURN_IN)
    sw = res["sweep"]
    m = search.best.meas_dim
    return name, {"criterion": criterion, "budget": budget, "tuned": search.best.values, "errors": e,
                  "tip_ratio_to_sweep_best": e["tip_elastic_rms"] / sw["best_tip"]["errors"]["tip_elastic_rms"],
                  "joint_ratio_to_sweep_best": e["joint_rms"] / sw["best_joint"]["errors"]["joint_rms"],
                  "nis_over_m": search.best.nis_mean / m, "criteria": search.best.criteria,
                  "evaluations": len(search.history), "converged": search.converged,
                  "search_seconds": search.seconds,
                  "value_ratio_to_shipped": {k: search.best.values[k] / SHIPPED[k] for k in T.PARAMS}}


def holdout_case(name, res, seeds):
    """The tuned set and the sweep's best sets (chosen on this case's recording) on fresh
    recordings of the same case (other noise seeds): which of them generalises."""
    noise, payload = CASES[name]
    sets = {"start": SHIPPED, "tuned": res["tuned"],
            **{k: res["sweep"][k]["values"] for k in ("best_tip", "best_joint", "best_combined")}}
    out = {k: {"tip_elastic_rms": [], "joint_rms": [], "nis_over_m": []} for k in sets}
    for sd in seeds:
        rec = T.simulate_recording(noise_scale=noise, payload_factor=payload, seed=sd)
        tuner = T.Tuner(rec.parts, {}, burn_in=BURN_IN)
        for k, v in sets.items():
            ev = tuner.evaluate(v, keep=True)
            e = T.truth_errors(ev, rec, skip=BURN_IN)
            out[k]["tip_elastic_rms"].append(e["tip_elastic_rms"])
            out[k]["joint_rms"].append(e["joint_rms"])
            out[k]["nis_over_m"].append(ev.nis_mean / ev.meas_dim)
    for d in out.values():
        for key in list(d):
            d[key + "_mean"] = float(np.mean(d[key]))
    return name, {"seeds": list(seeds), "sets": out}


def _mean_errors(tuner_recs, values):
    """Seed-mean truth errors (and NIS/m) of one parameter set over the case's recordings."""
    tip, joint, nis = [], [], []
    for tuner, rec in tuner_recs:
        ev = tuner.evaluate(values, keep=True)
        if not math.isfinite(ev.criterion):
            return None
        e = T.truth_errors(ev, rec, skip=BURN_IN)
        tip.append(e["tip_elastic_rms"])
        joint.append(e["joint_rms"])
        nis.append(ev.nis_mean / ev.meas_dim)
    return {"tip_elastic_rms": float(np.mean(tip)), "joint_rms": float(np.mean(joint)),
            "nis_over_m": float(np.mean(nis)), "per_seed_tip": tip, "per_seed_joint": joint}


def mean_sweep(tuner_recs, start, passes):
    """truth_sweep's coordinate descent on the seed-mean errors (every point on every recording)."""
    cache, evals = {}, []

    def err(values):
        key = tuple(round(math.log10(values[p]), 6) for p in T.PARAMS)
        if key not in cache:
            cache[key] = _mean_errors(tuner_recs, values)
            evals.append({"values": dict(values), "errors": cache[key]})
        return cache[key]

    e0 = err(start)
    norm = (e0["tip_elastic_rms"], e0["joint_rms"])

    def score(e):
        return math.inf if e is None else e["tip_elastic_rms"] / norm[0] + e["joint_rms"] / norm[1]

    best = descend(lambda v: score(err(v)), start, passes)
    feas = [x for x in evals if x["errors"] is not None]
    return {"evaluations": len(evals), "passes_over_recordings": len(evals) * len(tuner_recs),
            "best_combined": {"values": best, "errors": err(best)},
            "best_tip": min(feas, key=lambda x: x["errors"]["tip_elastic_rms"]),
            "best_joint": min(feas, key=lambda x: x["errors"]["joint_rms"])}


def earlier_sweeps(tuner_recs, name, ml_files):
    """The reference without a new sweep: the best sets of the earlier per-recording truth sweeps
    (``ml_files``: best tip, best joint, best combined of each, chosen in-sample on their own
    recording) run on every recording here; the best seed-mean tip and joint error among them."""
    cands = []
    for sd, path in ml_files.items():
        c = json.loads(Path(path).read_text())["cases"].get(name) if Path(path).exists() else None
        for key in ("best_tip", "best_joint", "best_combined"):
            if c:
                cands.append({"from": f"seed {sd} {key}", "values": c["sweep"][key]["values"]})
    for x in cands:
        x["errors"] = _mean_errors(tuner_recs, x["values"])
    feas = [x for x in cands if x["errors"] is not None]
    return {"evaluations": len(cands), "passes_over_recordings": len(cands) * len(tuner_recs),
            "candidates": cands,
            "best_tip": min(feas, key=lambda x: x["errors"]["tip_elastic_rms"]),
            "best_joint": min(feas, key=lambda x: x["errors"]["joint_rms"])}


def als_case(name, seeds, passes, lags, iterations, ml_files):
    """ALS on each seed's recording, against the seed-mean truth sweep (see the docstring)."""
    from flexobs_core.studies import tuning_als as TA
    noise, payload = CASES[name]
    t0 = time.perf_counter()
    tuner_recs, als = [], []
    for sd in seeds:
        rec = T.simulate_recording(noise_scale=noise, payload_factor=payload, seed=sd)
        tuner = T.Tuner(rec.parts, {}, burn_in=BURN_IN)
        tuner_recs.append((tuner, rec))
        s = TA.tune_als(tuner, lags=lags, iterations=iterations)
        e = T.truth_errors(s.best, rec, skip=BURN_IN)
        e0 = T.truth_errors(s.start, rec, skip=BURN_IN)
        rep = TR.report(s, BURN_IN)
        als.append({"seed": sd, "tuned": s.best.values, "errors": e, "start_errors": e0,
                    "nis_over_m": s.best.nis_mean / s.best.meas_dim,
                    "start_nis_over_m": s.start.nis_mean / s.start.meas_dim,
                    "converged": s.converged, "fits": s.als["fits"], "seconds": s.seconds,
                    "passes": s.als["passes"],
                    "autocorrelation_outside_band": [rep["start"]["autocorrelation_outside_band"],
                                                     rep["best"]["autocorrelation_outside_band"]],
                    "autocorrelation_lag1": [rep["start"]["autocorrelation_lag1"],
                                             rep["best"]["autocorrelation_lag1"]]})
    t_als = time.perf_counter() - t0
    # the likelihood's tuned sets of the earlier runs (same recordings: same seeds), where there are
    ml = {}
    for sd, path in ml_files.items():
        if sd in seeds and Path(path).exists():
            c = json.loads(Path(path).read_text())["cases"].get(name)
            if c:
                tuner, rec = tuner_recs[seeds.index(sd)]
                ev = tuner.evaluate(c["tuned"], keep=True)
                ml[sd] = {"tuned": c["tuned"], "errors": T.truth_errors(ev, rec, skip=BURN_IN)}
    t1 = time.perf_counter()
    sweep = mean_sweep(tuner_recs, SHIPPED, passes) if passes > 0 else \
        earlier_sweeps(tuner_recs, name, ml_files)
    t_sweep = time.perf_counter() - t1
    mean = {k: float(np.mean([a["errors"][k] for a in als])) for k in ("tip_elastic_rms", "joint_rms")}
    start = {k: float(np.mean([a["start_errors"][k] for a in als])) for k in ("tip_elastic_rms", "joint_rms")}
    ref_tip = sweep["best_tip"]["errors"]["tip_elastic_rms"]
    ref_joint = sweep["best_joint"]["errors"]["joint_rms"]
    nis = float(np.mean([a["nis_over_m"] for a in als]))
    acc = {"tip_ratio_to_sweep_best": mean["tip_elastic_rms"] / ref_tip,
           "joint_ratio_to_sweep_best": mean["joint_rms"] / ref_joint,
           "start_tip_ratio": start["tip_elastic_rms"] / ref_tip, "start_joint_ratio": start["joint_rms"] / ref_joint,
           "nis_over_m": nis, "nis_over_m_per_seed": [a["nis_over_m"] for a in als]}
    acc["tip_within_10pct"] = bool(acc["tip_ratio_to_sweep_best"] <= 1.10)
    acc["joint_within_10pct"] = bool(acc["joint_ratio_to_sweep_best"] <= 1.10)
    acc["nis_in_band"] = bool(all(0.8 <= x <= 1.25 for x in acc["nis_over_m_per_seed"]))
    if ml:
        acc["likelihood_seeds"] = sorted(ml)
        for k in ("tip_elastic_rms", "joint_rms"):
            # on the seeds it has, against the sweep's best set's errors on those same seeds
            idx = [seeds.index(sd) for sd in sorted(ml)]
            key = "best_tip" if k == "tip_elastic_rms" else "best_joint"
            per = sweep[key]["errors"]["per_seed_tip" if k == "tip_elastic_rms" else "per_seed_joint"]
            acc[f"likelihood_{k}_ratio"] = float(np.mean([ml[sd]["errors"][k] for sd in sorted(ml)])
                                                 / np.mean([per[i] for i in idx]))
            acc[f"als_{k}_ratio_same_seeds"] = float(np.mean([als[i]["errors"][k] for i in idx])
                                                     / np.mean([per[i] for i in idx]))
    if name == "nominal":
        acc["shipped_within_factor_3"] = {k: [bool(1 / 3 <= a["tuned"][k] / SHIPPED[k] <= 3) for a in als]
                                          for k in T.PARAMS}
    return name, {"noise_scale": noise, "payload_factor": payload, "seeds": list(seeds),
                  "als": als, "likelihood": ml, "als_mean_errors": mean, "start_mean_errors": start,
                  "sweep": sweep, "acceptance": acc,
                  "seconds": {"als": t_als, "sweep": t_sweep}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--budget", type=int, default=150)
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "tune.json")
    ap.add_argument("--holdout", type=int, default=0, metavar="N",
                    help="only add to --out's results: the tuned and the sweep's best sets on N "
                         "fresh recordings of each case (seeds seed+100...)")
    ap.add_argument("--screen", action="store_true",
                    help="only add to --out's results: every criterion over the truth sweep's points "
                         "(screen_case)")
    ap.add_argument("--horizon", type=int, default=5,
                    help="samples ahead of the multi-step prediction error (with --screen)")
    ap.add_argument("--retune", metavar="CRITERION", choices=TC.CRITERIA,
                    help="only add to --out's results: tune again with this criterion from the "
                         "likelihood's tuned set (retune_case)")
    ap.add_argument("--als", metavar="SEEDS", help="comma list of seeds: ALS against the seed-mean "
                    "truth sweep (als_case; --passes 0: the earlier sweeps' best sets instead of a "
                    "new sweep), written to --out (default results/tune_als.json)")
    ap.add_argument("--lags", type=int, default=10, help="ALS lags (with --als)")
    ap.add_argument("--iterations", type=int, default=4, help="ALS fits at most (with --als)")
    a = ap.parse_args()
    if a.als:
        seeds = [int(x) for x in a.als.split(",") if x]
        dest = a.out if a.out.name != "tune.json" else a.out.with_name("tune_als.json")
        res_dir = Path(__file__).resolve().parent / "results"
        ml_files = {1: res_dir / "tune.json", 2: res_dir / "tune_seed2.json"}
        names = [c for c in a.cases.split(",") if c in CASES]
        out = json.loads(dest.read_text())["cases"] if dest.exists() else {}
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            for name, res in pool.map(als_case, names, [seeds] * len(names), [a.passes] * len(names),
                                      [a.lags] * len(names), [a.iterations] * len(names),
                                      [ml_files] * len(names)):
                out[name] = res
                acc = res["acceptance"]
                print(f"{name}: ALS tip x{acc['tip_ratio_to_sweep_best']:.3f} joint "
                      f"x{acc['joint_ratio_to_sweep_best']:.3f} NIS/m {acc['nis_over_m']:.3f} "
                      f"(start x{acc['start_tip_ratio']:.3f} / x{acc['start_joint_ratio']:.3f}); "
                      + "; ".join(" ".join(f"{k}={v:.3g}" for k, v in x["tuned"].items()) for x in res["als"]),
                      flush=True)
                dest.write_text(json.dumps({"what": "ALS (tuning_als) against the truth sweep of the seed-mean "
                                            "errors (bench_tune.als_case)", "seeds": seeds,
                                            "passes": a.passes, "lags": a.lags, "iterations": a.iterations,
                                            "wall_s": time.perf_counter() - t0, "cases": out},
                                           indent=2, default=float))
        return
    if a.retune:
        doc = json.loads(a.out.read_text())
        cases = doc["cases"]
        names = [c for c in a.cases.split(",") if c in cases]
        dest = a.out.with_name(f"{a.out.stem}_{a.retune}.json")     # beside --out, not in it
        out = json.loads(dest.read_text())["cases"] if dest.exists() else {}
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            for name, res in pool.map(retune_case, names, [cases[n] for n in names],
                                      [a.retune] * len(names), [a.budget] * len(names),
                                      [a.horizon] * len(names)):
                out[name] = res
                dest.write_text(json.dumps({"what": f"tune with criterion {a.retune} from the likelihood's "
                                            f"tuned set of {a.out.name}", "seed": doc.get("seed"),
                                            "criterion": a.retune, "budget": a.budget,
                                            "cases": out}, indent=2, default=float))
                print(f"{name} {a.retune}: tip x{res['tip_ratio_to_sweep_best']:.3f} joint "
                      f"x{res['joint_ratio_to_sweep_best']:.3f} NIS/m {res['nis_over_m']:.3f} "
                      + " ".join(f"{k}={v:.3g}" for k, v in res["tuned"].items()), flush=True)
        return
    if a.screen:
        doc = json.loads(a.out.read_text())
        cases = doc["cases"]
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            for name, res in pool.map(screen_case, list(cases), list(cases.values()),
                                      [a.passes] * len(cases), [a.horizon] * len(cases)):
                cases[name]["screen"] = res
                print(name, " ".join(f"{c}: tip x{v['tip_ratio']:.3f} joint x{v['joint_ratio']:.3f} "
                                     f"({v['chosen']})" for c, v in res["criteria"].items()), flush=True)
                a.out.write_text(json.dumps(doc, indent=2, default=float))
        return
    if a.holdout:
        doc = json.loads(a.out.read_text())
        cases = doc["cases"]
        seeds = [doc.get("seed", a.seed) + 100 + i for i in range(a.holdout)]
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            for name, res in pool.map(holdout_case, list(cases), list(cases.values()),
                                      [seeds] * len(cases)):
                cases[name]["holdout"] = res
                print(name, " ".join(f"{k}: tip {v['tip_elastic_rms_mean']:.3e} joint {v['joint_rms_mean']:.3e}"
                                     for k, v in res["sets"].items()), flush=True)
        a.out.write_text(json.dumps(doc, indent=2, default=float))
        return
    names = [c for c in a.cases.split(",") if c]
    bad = [c for c in names if c not in CASES]
    if bad:
        sys.exit(f"bench_tune: unknown case(s) {bad}")
    t0 = time.perf_counter()
    out = {}
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for name, res in pool.map(run_case, names, [a.budget] * len(names), [a.passes] * len(names),
                                  [a.seed] * len(names)):
            out[name] = res
            acc = res["acceptance"]
            print(f"{name}: tuned " + " ".join(f"{k}={v:.3g}" for k, v in res["tuned"].items()), flush=True)
            print(f"  tip RMS {res['tuned_errors']['tip_elastic_rms']:.3e} m (sweep best "
                  f"{res['sweep']['best_tip']['errors']['tip_elastic_rms']:.3e}, x{acc['tip_ratio_to_sweep_best']:.3f}), "
                  f"joint RMS {res['tuned_errors']['joint_rms']:.3e} rad (sweep best "
                  f"{res['sweep']['best_joint']['errors']['joint_rms']:.3e}, x{acc['joint_ratio_to_sweep_best']:.3f}), "
                  f"NIS/m {acc['nis_over_m']:.3f}; search {res['search']['evaluations']} evals "
                  f"{res['seconds']['search']:.0f} s, sweep {res['sweep']['evaluations']} evals", flush=True)
    doc = {"what": __doc__.split("\n\n")[0], "budget": a.budget, "passes": a.passes, "seed": a.seed,
           "wall_s": time.perf_counter() - t0, "cases": out}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=2, default=float))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
