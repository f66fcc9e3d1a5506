"""Payload-mismatch sensitivity study (paper sec. 4.3, eq. 21, Fig. 11).

For each payload factor (plant only; the observer keeps the nominal payload) N seeded runs
of the offline study.  Per run j and quantity tau: mu_j = mean_k |tau_kj - tau^_kj|,
sigma_j = sample std of |error| (eq. 21); the case reports mu = mean_j mu_j and
sigma = mean_j sigma_j.  Run (factor, j) uses noise seed ``seed0 + j`` for every factor
(common random numbers: the factors differ only by the mismatch), so results do not depend
on the number of workers.  Each finished run is saved as one JSON file, so ``--resume``
continues an interrupted study.  The runs execute on an engine (``campaigns.engines``): local
processes (``--engine local``) or a Dask cluster (``--engine dask``, a LocalCluster or the one
at ``--scheduler``), with the same numbers run by run.
"""
from __future__ import annotations

import copy
import json
import time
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
    """One seeded run of the study at one payload factor (worker function).  ``mechanism``:
    None (the six-bar), a file path, or a ``campaigns.mechanism_ref`` (the file as data, for
    workers on other machines)."""
    from flexobs_core.estimation.observer import make_observer
    from flexobs_core.studies.campaigns import resolve_mechanism
    from flexobs_core.studies.study import run_study
    mkey, mechanism = resolve_mechanism(mechanism)
    key = (mkey, filter_kind)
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
                 progress=True, engine=None, on_outcome=None) -> dict:
    """The campaign: ``runs`` seeded runs per payload factor on ``engine`` (default: local
    processes, ``workers`` of them); one JSON file per finished run in OUT/runs (``resume``:
    those found are not run again).  ``on_outcome(outcome, engine)``: called after each run.
    A run that failed (its worker function raised, or its worker was lost more often than
    the engine retries) is counted in ``failed`` and has no file: a resume runs it again."""
    from flexobs_core.studies.campaigns.engines import LocalEngine, Progress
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
    engine = engine or LocalEngine(workers)
    paths = {p.stem: p for _, _, p in todo}
    tasks = [(p.stem, (f, j, seed0, mechanism, duration, settle)) for f, j, p in todo]
    prog = Progress(len(todo), enabled=bool(progress))
    failed = []
    t0 = time.perf_counter()
    with engine:
        info = engine.describe()
        prog.update()
        for oc in engine.run(run_one, tasks):
            if oc.result is None:
                failed.append({"run": oc.key, "error": oc.error, "attempts": oc.attempts})
            else:
                p = paths[oc.key]
                tmp = p.with_suffix(".tmp")
                tmp.write_text(json.dumps(oc.result))
                tmp.replace(p)  # atomic: a run file is complete or absent
                records.append(oc.result)
            prog.update(oc)
            if on_outcome is not None:
                on_outcome(oc, engine)
    prog.close()
    wall = time.perf_counter() - t0
    summary = summarise(records, factors, runs)
    summary["wall_s"] = wall
    summary["runs_computed"] = len(todo) - len(failed)
    summary["runs_per_s"] = summary["runs_computed"] / wall if todo and wall > 0 else None
    summary["failed"] = failed
    summary["retried"] = prog.retried
    summary.update(info)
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
    from flexobs_core.studies.cli import UserError, _dump
    try:
        factors = [float(x) for x in args.payload_factors.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--payload-factors must be comma-separated numbers, got {args.payload_factors!r}") from None
    if not factors or any(not (f >= 0 and np.isfinite(f)) for f in factors):
        raise UserError("--payload-factors must be finite and >= 0")
    if args.runs < 2:
        raise UserError("--runs must be >= 2 (eq. 21 needs a standard deviation)")
    from flexobs_core.model.mechanism import MechanismError
    from flexobs_core.studies.campaigns import mechanism_ref
    from flexobs_core.studies.campaigns.engines import EngineError, make_engine
    try:
        mech = mechanism_ref(args.mechanism)
    except MechanismError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out)
    try:
        engine = make_engine(args.engine, args.workers, args.scheduler, connect_timeout=args.connect_timeout)
        summary = run_campaign(factors, args.runs, out, args.workers, args.resume, args.seed, mech,
                               args.duration, args.settle, progress=not args.json, engine=engine)
    except EngineError as exc:
        raise UserError(str(exc)) from None
    summary["figure"] = str(plot_fig11(summary, out / "fig11_sensitivity.png"))
    (out / "sensitivity.json").write_text(_dump(summary))
    if args.json:
        print(_dump(summary))
    else:
        print(f"{len(factors)} payload factors x {args.runs} runs, {summary['wall_s']:.0f} s "
              f"({summary['runs_computed']} computed, {len(summary['failed'])} failed, "
              f"{summary['retried']} retried; engine {summary['engine']}, {summary['workers']} workers)")
        for f in summary["failed"][:5]:
            print(f"  failed {f['run']}: {f['error']}")
        print("  factor  diverged   mu tip_x    mu tip_y   mu tip_x_dot  mu q1")
        for c in summary["cases"]:
            m = c["mu"]
            if not m:
                print(f"  {c['payload_factor']:6.2f}  {c['diverged']:8d}  (no finished run)")
                continue
            print(f"  {c['payload_factor']:6.2f}  {c['diverged']:8d}  {m['tip_x']:.3e}  {m['tip_y']:.3e}  "
                  f"{m['tip_x_dot']:.3e}  {m['q1']:.3e}")
        print(f"  figure: {summary['figure']}")
    return 0


def add_engine_arguments(p) -> None:
    """--engine, --scheduler, --workers, --connect-timeout (sensitivity and campaign)."""
    p.add_argument("--engine", choices=("local", "dask"), default="local",
                   help="where the runs execute: local processes, or a Dask cluster (default local)")
    p.add_argument("--scheduler", metavar="ADDR", default=None,
                   help="--engine dask: address of a running scheduler (tcp://host:8786); "
                        "default: a LocalCluster on this machine")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (local engine, or the LocalCluster's; default: all cores)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="--scheduler: seconds to wait for the connection (default 10)")


def add_sensitivity_parser(sub, common) -> None:
    p = common(sub.add_parser("sensitivity", help="payload-mismatch sensitivity (eq. 21, Fig. 11)"), motion=False)
    p.add_argument("--runs", type=int, default=100, help="noise realisations per payload factor (default 100)")
    p.add_argument("--payload-factors", default="1,1.25,1.5,1.75,2", help="comma-separated plant payload factors")
    add_engine_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="seed of run 0 (run j uses seed + j)")
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--settle", type=float, default=0.5)
    p.add_argument("--out", default="out/sensitivity", help="output directory (runs/, JSON, PNG)")
    p.add_argument("--resume", action="store_true", help="reuse finished runs found in OUT/runs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sensitivity)
