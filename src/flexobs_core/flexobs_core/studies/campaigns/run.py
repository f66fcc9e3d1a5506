"""``./flexobs campaign SPEC.yaml``: a sweep of seeded offline studies (issue 19).

Every (point, seed) of the campaign file (``spec``) is one run of ``study.run_study``: the
plant (full model, payload x ``payload_factor``, sensor noise x the ``noise_scale*``) against
the observer on the nominal model (``filter``, ``q_model``, ``sigma_scale_R``, torque input).
Per run the statistics of eq. 21 (mean and sample std of |error| of the tip elastic
displacement and velocity, the joint angles and rates: paper sec. 4.3), the RMS errors and
the mean NIS are saved as OUT/runs/<point id>_s<seed>.json.  The summary (OUT/summary.json
and summary.csv, one row per point) averages them over the point's seeds as eq. 21 does
(mu = mean_j mu_j, sigma = mean_j sigma_j), over the runs that did not diverge (counted
apart); OUT/plot_<parameter>.png shows them against each parameter that varies.
"""
from __future__ import annotations

import copy
import csv
import json
import math
import time
from pathlib import Path

import numpy as np

from . import resolve_mechanism
from .spec import PARAMETERS, CampaignSpecError, point_id

_OBS = {}
_SIGMA = {}

#: the quantities of eq. 21 shown first (then the joints q1.., q1_dot..)
TIP = ("tip_x", "tip_y", "tip_x_dot", "tip_y_dot")


def _plant_sigma(obs, mkey, p: dict):
    """The plant's noise std per channel: the nominal mechanism's (sensors.noise_sigma) x the
    point's scales; None when every scale is 1 (the plant's own default, bit for bit)."""
    scale = {"torque": p["noise_scale"] * p["noise_scale_torque"],
             "angle": p["noise_scale"] * p["noise_scale_angle"],
             "curvature": p["noise_scale"] * p["noise_scale_curvature"]}
    if all(v == 1.0 for v in scale.values()):
        return None
    mech = obs.full.mech
    if mkey not in _SIGMA:
        from flexobs_core.simulation.sensors import noise_sigma
        _SIGMA[mkey] = noise_sigma(mech)
    base = _SIGMA[mkey]
    kind = {a.name: "torque" for a in mech.actuators}
    kind.update({s.name: s.type for s in mech.sensors})
    return {n: s * scale[kind[n]] for n, s in base.items()}


def run_point(params: dict, mech_ref, seed: int) -> dict:
    """One run of a campaign (worker function): the study at ``params`` (all parameters,
    defaults filled: ``CampaignSpec.resolved``) with noise seed ``seed``.  A pure function
    of its arguments: the observer is built once per process and deep-copied for each run."""
    from flexobs_core.estimation.observer import ObserverConfig, make_observer
    from flexobs_core.studies.sensitivity import _errors, eq21_run
    from flexobs_core.studies.study import run_study
    mkey, mech = resolve_mechanism(mech_ref)
    cfg = {k: params[k] for k in ("q_model", "q_model_rigid", "sigma_scale_R") if params[k] is not None}
    if params["torque_input"] == "applied":
        cfg["torque_sigma_scale"] = params["applied_torque_sigma_scale"]
    okey = (mkey, params["filter"], tuple(sorted(cfg.items())))
    if okey not in _OBS:
        _OBS[okey] = make_observer(params["filter"], mech, ObserverConfig(**cfg) if cfg else None)
    obs = copy.deepcopy(_OBS[okey])
    sigma = _plant_sigma(obs, mkey, params)
    t0 = time.perf_counter()
    base = {"seed": seed}
    try:
        res = run_study(obs, payload_factor=params["payload_factor"], seed=seed, duration=params["duration"],
                        settle=params["settle"], mechanism=mech, sigma=sigma,
                        torque_input=params["torque_input"])
    except Exception as exc:  # noqa: BLE001 - a diverged observer is a result of the study, not a crash
        return {**base, "diverged": True, "error": f"{type(exc).__name__}: {exc}", "eq21": {},
                "rms_error": {}, "nis_mean": float("nan"), "wall_s": time.perf_counter() - t0}
    errs = _errors(res)
    m = res.metrics
    diverged = bool(m["diverged"]) or not all(np.all(np.isfinite(e)) for e in errs.values())
    return {**base, "diverged": diverged, "eq21": eq21_run(errs), "rms_error": m["rms_error"],
            "nis_mean": m["nis_mean"], "measurement_dim": m["measurement_dim"], "rejected": m["rejected"],
            "samples": len(res.t), "wall_s": time.perf_counter() - t0}


def _mean(vals):
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def summarise(spec, records: dict, failed: dict) -> list[dict]:
    """One row per point: eq. 21 averages over its finished, non-diverged runs (``records``:
    point id -> list of run records; ``failed``: point id -> runs that failed to run)."""
    rows = []
    for i, p in enumerate(spec.points):
        pid = point_id(p)
        recs = sorted(records.get(pid, []), key=lambda r: r["seed"])   # order-independent sums
        ok = [r for r in recs if not r["diverged"]]
        keys = []
        for r in ok:
            keys += [k for k in r["eq21"] if k not in keys]
        rkeys = []
        for r in ok:
            rkeys += [k for k in r["rms_error"] if k not in rkeys]
        rows.append({
            "index": i, "point": pid, "params": p,
            "runs": len(recs), "diverged": len(recs) - len(ok), "failed": failed.get(pid, 0),
            "nis_mean": _mean([r["nis_mean"] for r in ok]),
            "measurement_dim": ok[0].get("measurement_dim") if ok else None,
            "mu": {k: _mean([r["eq21"][k]["mu"] for r in ok if k in r["eq21"]]) for k in keys},
            "sigma": {k: _mean([r["eq21"][k]["sigma"] for r in ok if k in r["eq21"]]) for k in keys},
            "rms_error": {k: _mean([r["rms_error"][k] for r in ok if k in r["rms_error"]]) for k in rkeys},
        })
    return rows


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_csv(spec, rows: list[dict], path: Path) -> Path:
    """summary.csv: point, the varied parameters, counts, mean NIS, eq. 21 mu and sigma."""
    qs = []
    for r in rows:
        qs += [k for k in r["mu"] if k not in qs]
    qs = [k for k in TIP if k in qs] + [k for k in qs if k not in TIP]
    head = (["index", "point"] + list(spec.varied) + ["runs", "diverged", "failed", "nis_mean"]
            + [f"mu_{q}" for q in qs] + [f"sigma_{q}" for q in qs] + ["rms_tip_position"])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for r in rows:
            p = spec.resolved(r["params"])
            w.writerow([r["index"], r["point"]] + [_cell(p[k]) for k in spec.varied]
                       + [r["runs"], r["diverged"], r["failed"], _cell(r["nis_mean"])]
                       + [_cell(r["mu"].get(q)) for q in qs] + [_cell(r["sigma"].get(q)) for q in qs]
                       + [_cell(r["rms_error"].get("tip_position"))])
    return path


def _label(v) -> str:
    if v is None:
        return "default"
    if isinstance(v, str):
        return Path(v).stem if v.endswith((".yaml", ".yml")) else v
    return f"{v:g}"


def plot_parameter(spec, rows: list[dict], param: str, path: Path, max_lines: int = 8) -> Path:
    """Eq. 21 statistics against one varied parameter: markers = mean |error| (mu), bars = the
    mean per-run std (sigma), one line per combination of the other varied parameters."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    others = [k for k in spec.varied if k != param]
    xs_all = []
    for r in rows:
        v = spec.resolved(r["params"])[param]
        if v not in xs_all:
            xs_all.append(v)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs_all)
    if numeric:
        xs_all.sort()
    pos = {json.dumps(v): (v if numeric else i) for i, v in enumerate(xs_all)}
    groups = {}
    for r in rows:
        p = spec.resolved(r["params"])
        groups.setdefault(tuple(json.dumps(p[k]) for k in others), []).append((p, r))
    shown = list(groups.items())[:max_lines]
    joint = sorted({k for r in rows for k in r["mu"] if k.startswith("q") and not k.endswith("_dot")})
    panels = (("tip_x", "m", "tip elastic displacement x"), ("tip_y", "m", "tip elastic displacement y"),
              ("joints", "rad", "joint angles (mean over " + ", ".join(joint) + ")"),
              ("nis", "", "mean NIS / measurement dim (consistent filter: 1)"))
    fig, axs = plt.subplots(2, 2, figsize=(10, 6.5))
    span = max(xs_all) / min(xs_all) if numeric and min(xs_all) > 0 else 1.0
    width = (0.01 * (math.log10(span) if span >= 20 else (max(xs_all) - min(xs_all)))) if numeric else 0.04
    fmt = "o-" if numeric else "o"   # categories (files, choices): no line between them
    for gi, (gkey, members) in enumerate(shown):
        members.sort(key=lambda pr: xs_all.index(pr[0][param]))
        lab = ", ".join(f"{k}={_label(json.loads(g))}" for k, g in zip(others, gkey, strict=True)) or None
        off = (gi - (len(shown) - 1) / 2) * width
        x = np.array([pos[json.dumps(p[param])] for p, _ in members], float)
        x = x * 10 ** off if numeric and span >= 20 else x + off
        for ax, (q, unit, title) in zip(axs.ravel(), panels, strict=True):
            if q == "nis":
                y = [r["nis_mean"] / r["measurement_dim"] if r["nis_mean"] is not None and r["measurement_dim"]
                     else np.nan for _, r in members]
                ax.plot(x, y, fmt, ms=4, label=lab)
                if gi == 0:
                    ax.axhline(1.0, color="0.6", ls=":", lw=1)
                ax.set(title=title)
            else:
                ks = joint if q == "joints" else [q]
                mu = [np.mean([r["mu"][k] for k in ks]) if all(r["mu"].get(k) is not None for k in ks)
                      and ks else np.nan for _, r in members]
                sg = [np.mean([r["sigma"][k] for k in ks]) if all(r["sigma"].get(k) is not None for k in ks)
                      and ks else np.nan for _, r in members]
                ax.errorbar(x, mu, yerr=sg, fmt=fmt, ms=4, capsize=3, label=lab)
                ax.set(title=title, ylabel=f"|error| [{unit}]")
            if numeric and span >= 20:
                ax.set_xscale("log")
            if not numeric:
                ax.set_xticks(range(len(xs_all)), [_label(v) for v in xs_all])
            ax.set_xlabel(param)
    for ax in axs.ravel():
        if ax.get_legend_handles_labels()[0] and (others or ax is axs[1, 1]):
            ax.legend(fontsize=7)
    n = len(spec.seeds)
    extra = f" (first {max_lines} of {len(groups)} combinations)" if len(groups) > max_lines else ""
    fig.suptitle(f"{spec.name}: eq. 21 |error| vs {param}, {n} seeds per point; markers mean, bars "
                 f"mean per-run std{extra}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_spec(spec, out: Path, engine=None, resume: bool = False, progress=True, on_outcome=None,
             plots: bool = True) -> dict:
    """Run a campaign (``spec.load_spec``) on ``engine`` (default: local processes); write
    OUT/runs/*.json, summary.json, summary.csv and the plots; return the summary."""
    from . import mechanism_ref
    from .engines import LocalEngine, Progress
    out = Path(out)
    rundir = out / "runs"
    rundir.mkdir(parents=True, exist_ok=True)
    refs = {name: mechanism_ref(path) for name, path in spec.mechanisms.items()}
    records, todo, paths = {}, [], {}
    by_id = {point_id(p): p for p in spec.points}
    for p in spec.points:
        pid = point_id(p)
        full = spec.resolved(p)
        ref = refs.get(full["mechanism"])
        for s in spec.seeds:
            key = f"{pid}_s{s}"
            path = rundir / f"{key}.json"
            if resume and path.is_file():
                try:
                    records.setdefault(pid, []).append(json.loads(path.read_text()))
                    continue
                except json.JSONDecodeError:
                    pass  # a half-written file: run it again
            paths[key] = (pid, path)
            todo.append((key, (full, ref, s)))
    engine = engine or LocalEngine()
    prog = Progress(len(todo), enabled=bool(progress))
    failed, failures = {}, []
    t0 = time.perf_counter()
    with engine:
        info = engine.describe()
        prog.update()
        for oc in engine.run(run_point, todo):
            pid, path = paths[oc.key]
            if oc.result is None:
                failed[pid] = failed.get(pid, 0) + 1
                failures.append({"run": oc.key, "error": oc.error, "attempts": oc.attempts})
            else:
                rec = {"point": pid, "params": by_id[pid], **oc.result}
                tmp = path.with_suffix(".tmp")
                tmp.write_text(json.dumps(rec))
                tmp.replace(path)  # atomic: a run file is complete or absent
                records.setdefault(pid, []).append(rec)
            prog.update(oc)
            if on_outcome is not None:
                on_outcome(oc, engine)
    prog.close()
    wall = time.perf_counter() - t0
    rows = summarise(spec, records, failed)
    summary = {"name": spec.name, "source": spec.source, "description": spec.description,
               "seeds": spec.seeds, "varied": spec.varied, "points": rows,
               "runs_total": len(spec.points) * len(spec.seeds), "runs_computed": len(todo) - len(failures),
               "failed": failures, "retried": prog.retried, "wall_s": wall,
               "runs_per_s": (len(todo) - len(failures)) / wall if todo and wall > 0 else None, **info}
    files = [write_csv(spec, rows, out / "summary.csv")]
    if plots:
        files += [plot_parameter(spec, rows, k, out / f"plot_{k}.png") for k in spec.varied]
    summary["files"] = [str(f) for f in files] + [str(out / "summary.json")]
    from flexobs_core.studies.cli import _dump
    (out / "summary.json").write_text(_dump(summary))
    return summary


def cmd_campaign(args) -> int:
    from flexobs_core.model.mechanism import MechanismError
    from flexobs_core.studies.cli import UserError, _dump

    from .engines import EngineError, make_engine
    from .spec import load_spec
    try:
        spec = load_spec(args.spec)
    except CampaignSpecError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.out) if args.out else Path("out/campaign") / spec.name
    if args.dry_run:
        info = {"name": spec.name, "points": len(spec.points), "seeds": spec.seeds,
                "runs": len(spec.points) * len(spec.seeds), "varied": spec.varied,
                "list": [{"point": point_id(p), **p} for p in spec.points], "out": str(out)}
        if args.json:
            print(_dump(info))
        else:
            print(f"{spec.name}: {info['points']} points x {len(spec.seeds)} seeds = {info['runs']} runs; "
                  f"varied: {', '.join(spec.varied) or '-'}; out {out}")
            for p in info["list"]:
                print("  " + "  ".join(f"{k}={_label(v)}" for k, v in p.items()))
        return 0
    try:
        engine = make_engine(args.engine, args.workers, args.scheduler, connect_timeout=args.connect_timeout)
        summary = run_spec(spec, out, engine, resume=args.resume, progress=not args.json)
    except (EngineError, MechanismError) as exc:
        raise UserError(str(exc)) from None
    if args.json:
        print(_dump(summary))
        return 0
    print(f"{spec.name}: {len(spec.points)} points x {len(spec.seeds)} seeds, {summary['wall_s']:.0f} s "
          f"({summary['runs_computed']} computed, {len(summary['failed'])} failed, {summary['retried']} retried; "
          f"engine {summary['engine']}, {summary['workers']} workers)")
    for f in summary["failed"][:5]:
        print(f"  failed {f['run']}: {f['error']}")
    cols = [*TIP[:2], "q1"]
    print("  " + "  ".join(f"{k:>12s}" for k in spec.varied) + "  runs  div  fail   NIS    "
          + "  ".join(f"mu {k:>8s}" for k in cols))
    for r in summary["points"]:
        p = spec.resolved(r["params"])
        nis = f"{r['nis_mean']:5.2f}" if r["nis_mean"] is not None else "    -"
        mus = "  ".join(f"{r['mu'][k]:11.3e}" if r["mu"].get(k) is not None else f"{'-':>11s}" for k in cols)
        print("  " + "  ".join(f"{_label(p[k]):>12s}" for k in spec.varied)
              + f"  {r['runs']:4d}  {r['diverged']:3d}  {r['failed']:4d}  {nis}  {mus}")
    print(f"  files: {out}/summary.csv, summary.json" + (", plot_*.png" if spec.varied else ""))
    return 0


def add_campaign_parser(sub, common) -> None:
    from flexobs_core.studies.sensitivity import add_engine_arguments
    names = ", ".join(PARAMETERS)
    p = sub.add_parser("campaign", help="a sweep of seeded studies over study parameters (grid or list)",
                       description="Run a campaign file (docs/campaigns.md): a grid or list of points over "
                                   f"the study parameters ({names}) x a seed range; per-run JSON, "
                                   "summary.csv/.json, one plot per varied parameter.")
    p.add_argument("spec", metavar="SPEC.yaml", help="campaign file (example: "
                   "src/flexobs_core/flexobs_core/data/campaigns/noise_payload.yaml)")
    add_engine_arguments(p)
    p.add_argument("--out", default=None, help="output directory (default out/campaign/<name>)")
    p.add_argument("--resume", action="store_true", help="reuse finished runs found in OUT/runs")
    p.add_argument("--dry-run", action="store_true", help="list the points and runs, run nothing")
    p.add_argument("--json", action="store_true", help="print one JSON object (the summary)")
    p.set_defaults(func=cmd_campaign)
