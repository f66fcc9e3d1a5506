"""Payload-mismatch sensitivity study (paper sec. 4.3, eq. 21, Fig. 11).

For each payload factor (plant only; the observer keeps the nominal payload) N seeded runs
of the offline study.  Per run j and quantity tau: mu_j = mean_k |tau_kj - tau^_kj|,
sigma_j = sample std of |error| (eq. 21); the case reports mu = mean_j mu_j and
sigma = mean_j sigma_j.  Run (factor, j) uses noise seed ``seed0 + j`` for every factor
(common random numbers: the factors differ only by the mismatch), so results do not depend
on the number of workers.  Each finished run is saved as one JSON file, so ``--resume``
continues an interrupted study.
"""
from __future__ import annotations

import copy
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

QUANTITIES = ("tip_x", "tip_y", "tip_x_dot", "tip_y_dot", "q1", "q2", "q3", "q1_dot", "q2_dot", "q3_dot")
_OBS = {}


def _errors(res) -> dict:
    tr, es = res.truth, res.est
    out = {}
    for i, a in enumerate("xy"):
        out[f"tip_{a}"] = es["tip_elastic"][:, i] - tr["tip_elastic"][:, i]
        out[f"tip_{a}_dot"] = es["tip_elastic_velocity"][:, i] - tr["tip_elastic_velocity"][:, i]
    for i in range(tr["q"].shape[1]):
        out[f"q{i + 1}"] = es["q"][:, i] - tr["q"][:, i]
        out[f"q{i + 1}_dot"] = es["q_dot"][:, i] - tr["q_dot"][:, i]
    return out


def eq21_run(errors: dict) -> dict:
    """Per-run mean and sample standard deviation of |error| (the summands of eq. 21)."""
    out = {}
    for k, e in errors.items():
        a = np.abs(e)
        out[k] = {"mu": float(a.mean()), "sigma": float(a.std(ddof=1))}
    return out


def run_one(factor: float, run: int, seed0: int = 0, mechanism=None, duration: float = 3.0,
            settle: float = 0.5, filter_kind: str = "reduced") -> dict:
    """One seeded run of the study at one payload factor (worker function)."""
    from .study import make_observer, run_study
    key = (mechanism, filter_kind)
    if key not in _OBS:
        _OBS[key] = make_observer(filter_kind, mechanism)
    # a pristine copy per run: no warm-start or cache state carries over from earlier runs,
    # so a run's numbers do not depend on which worker ran what before it
    obs = copy.deepcopy(_OBS[key])
    t0 = time.perf_counter()
    try:
        res = run_study(obs, payload_factor=factor, seed=seed0 + run, duration=duration, settle=settle,
                        mechanism=mechanism)
    except Exception as exc:  # a diverged observer is a result of the study, not a crash of it
        return {"payload_factor": factor, "run": run, "seed": seed0 + run, "diverged": True,
                "error": f"{type(exc).__name__}: {exc}", "eq21": {}, "nis_mean": float("nan"),
                "wall_s": time.perf_counter() - t0}
    errs = _errors(res)
    diverged = bool(res.metrics["diverged"]) or not all(np.all(np.isfinite(e)) for e in errs.values())
    return {"payload_factor": factor, "run": run, "seed": seed0 + run, "diverged": diverged,
            "eq21": eq21_run(errs), "nis_mean": res.metrics["nis_mean"],
            "wall_s": time.perf_counter() - t0}


def _worker_init():
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[v] = "1"


def summarise(records: list[dict], factors, runs: int) -> dict:
    records = sorted(records, key=lambda r: (r["payload_factor"], r["run"]))  # order-independent sums
    cases = []
    for f in factors:
        recs = [r for r in records if r["payload_factor"] == f]
        case = {"payload_factor": f, "runs": len(recs), "diverged": sum(r["diverged"] for r in recs),
                "mu": {}, "sigma": {}}
        for q in QUANTITIES:
            vals = [r["eq21"][q] for r in recs if q in r["eq21"]]
            if vals:
                case["mu"][q] = float(np.mean([v["mu"] for v in vals]))
                case["sigma"][q] = float(np.mean([v["sigma"] for v in vals]))
        cases.append(case)
    return {"runs_per_case": runs, "cases": cases}


def run_campaign(factors, runs: int, out: Path, workers: int | None = None, resume: bool = False,
                 seed0: int = 0, mechanism=None, duration: float = 3.0, settle: float = 0.5,
                 progress=True) -> dict:
    out = Path(out)
    rundir = out / "runs"
    rundir.mkdir(parents=True, exist_ok=True)
    todo, records = [], []
    for f in factors:
        for j in range(runs):
            p = rundir / f"f{f:.4f}_r{j:04d}_s{seed0 + j}.json"
            if resume and p.is_file():
                try:
                    records.append(json.loads(p.read_text()))
                    continue
                except json.JSONDecodeError:
                    pass  # a half-written file: redo that run
            todo.append((f, j, p))
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    done = 0

    def report():
        if progress:
            el = time.perf_counter() - t0
            eta = el / done * (len(todo) - done) if done else float("nan")
            sys.stderr.write(f"\r  {done}/{len(todo)} runs  elapsed {el:6.0f} s  ETA {eta:6.0f} s ")
            sys.stderr.flush()

    report()
    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as ex:
        futs = {ex.submit(run_one, f, j, seed0, mechanism, duration, settle): p for f, j, p in todo}
        for fut in as_completed(futs):
            rec = fut.result()
            p = futs[fut]
            tmp = p.with_suffix(".tmp")
            tmp.write_text(json.dumps(rec))
            tmp.replace(p)  # atomic: a run file is complete or absent
            records.append(rec)
            done += 1
            report()
    if progress:
        sys.stderr.write("\n")
    wall = time.perf_counter() - t0
    summary = summarise(records, factors, runs)
    summary["wall_s"] = wall
    summary["runs_computed"] = len(todo)
    summary["runs_per_s"] = len(todo) / wall if todo and wall > 0 else None
    summary["workers"] = workers
    return summary


def plot_fig11(summary: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = summary["cases"]
    f = [c["payload_factor"] for c in cases]
    fig, axs = plt.subplots(2, 2, figsize=(9, 6))
    panels = (("tip_x", "tip_y", "m", "tip elastic displacement"),
              ("tip_x_dot", "tip_y_dot", "m/s", "tip elastic velocity"),
              ("q1", "q2", "rad", "joint angles (q3 too)"), ("q1_dot", "q2_dot", "rad/s", "joint velocities"))
    for ax, (a, b, unit, title) in zip(axs.ravel(), panels, strict=True):
        keys = (a, b) + ((a[:1] + "3" + a[2:],) if a.startswith("q") else ())
        for k, off in zip(keys, (-0.02, 0.0, 0.02), strict=False):
            mu = [c["mu"].get(k, np.nan) for c in cases]
            sg = [c["sigma"].get(k, np.nan) for c in cases]
            x = np.array(f) + off
            ax.errorbar(x, mu, yerr=sg, fmt="o", capsize=3, label=k)
        ax.set(title=title, xlabel="plant payload / nominal", ylabel=f"|error| [{unit}]")
        ax.legend(fontsize=7)
    fig.suptitle(f"Fig. 11: mean (markers) and std (bars) of |error|, {summary['runs_per_case']} runs per case")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cmd_sensitivity(args) -> int:
    from .cli import UserError, _dump
    try:
        factors = [float(x) for x in args.payload_factors.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--payload-factors must be comma-separated numbers, got {args.payload_factors!r}") from None
    if not factors or any(not (f >= 0 and np.isfinite(f)) for f in factors):
        raise UserError("--payload-factors must be finite and >= 0")
    if args.runs < 2:
        raise UserError("--runs must be >= 2 (eq. 21 needs a standard deviation)")
    if args.workers is not None and args.workers < 1:
        raise UserError("--workers must be >= 1")
    out = Path(args.out)
    summary = run_campaign(factors, args.runs, out, args.workers, args.resume, args.seed, args.mechanism,
                           args.duration, args.settle, progress=not args.json)
    summary["figure"] = str(plot_fig11(summary, out / "fig11_sensitivity.png"))
    (out / "sensitivity.json").write_text(_dump(summary))
    if args.json:
        print(_dump(summary))
    else:
        print(f"{len(factors)} payload factors x {args.runs} runs, {summary['wall_s']:.0f} s "
              f"({summary['runs_computed']} computed, {summary['workers']} workers)")
        print("  factor  diverged   mu tip_x    mu tip_y   mu tip_x_dot  mu q1")
        for c in summary["cases"]:
            m = c["mu"]
            print(f"  {c['payload_factor']:6.2f}  {c['diverged']:8d}  {m['tip_x']:.3e}  {m['tip_y']:.3e}  "
                  f"{m['tip_x_dot']:.3e}  {m['q1']:.3e}")
        print(f"  figure: {summary['figure']}")
    return 0


def add_sensitivity_parser(sub, common) -> None:
    p = common(sub.add_parser("sensitivity", help="payload-mismatch sensitivity (eq. 21, Fig. 11)"))
    p.add_argument("--runs", type=int, default=100, help="noise realisations per payload factor (default 100)")
    p.add_argument("--payload-factors", default="1,1.25,1.5,1.75,2", help="comma-separated plant payload factors")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="seed of run 0 (run j uses seed + j)")
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--settle", type=float, default=0.5)
    p.add_argument("--out", default="out/sensitivity", help="output directory (runs/, JSON, PNG)")
    p.add_argument("--resume", action="store_true", help="reuse finished runs found in OUT/runs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sensitivity)
