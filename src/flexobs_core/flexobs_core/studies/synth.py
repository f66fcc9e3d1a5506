"""Observer synthesis in one command (issue #16): ``./flexobs synth MECH.yaml [--out DIR] [--json]``.

For a mechanism file (its ``motion:``, noise and ``reduction:`` sections, or their documented
defaults) it chains the existing tools and reports one verdict:

1. the full model's free modes at q* (``FullModel.modes``, what ``modes`` prints);
2. the modified Craig-Bampton reduction and its accuracy along the motion
   (``reduction.report.accuracy_report``, the ``reduce`` report: r, Table 2, min NCO / max eps_f);
3. the EKF predictor for the reduced model's highest mode along the path
   (``reduction.rk4_plan``, in the report), written into the estimator settings;
4. the observability rank at rest at the report's path configurations
   (``study.observability_rank``);
5. a consistency run: truth + sensors + the EKF with exactly the written estimator settings
   (``EstimatorConfig.observer_config``) over the motion (``study.run_study``): mean NIS,
   joint-angle and tip elastic errors, divergence, the measured EKF step cost.

``ok`` holds the issue's criteria (``CRITERIA``); exit 0 when ok, 1 when one fails (the report
names it), 2 on a user error (one line ``flexobs synth: error: ...`` naming the file and item).
``--out DIR`` writes ``plant.yaml`` and ``estimator.yaml`` (the shipped parameter files with the
mechanism's absolute path and the chosen settings; comments kept) and ``synth.json``.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from flexobs_core.model.validity import format_rate_check, rate_check

#: the consistency run: the motion at its own speed (the case the live plant runs: a shorter
#: ``duration`` would be a faster, other motion), then SETTLE_S of ring-down (study's default),
#: cut at ``--duration``; default the whole of it, at most DURATION_CAP_S [s] (a CLI answer in
#: well under a minute on 2 cores; the six-bar's 3 s semicircle + settle, the longest shipped
#: motion, fits: every shipped mechanism runs its whole motion)
SETTLE_S = 0.5
DURATION_CAP_S = 3.5

#: the issue's acceptance criteria, and why each leaves a margin on a healthy filter:
#: - joint RMS error < the angle sensor's sigma: the EKF fuses the angle with the dynamics and
#:   the strain gauges, the shipped mechanisms' seed-0 studies sit at 0.2-0.3 sigma (3x margin);
#:   an estimate no better than the raw sensor is a filter that adds nothing;
#: - tip elastic RMS error <= 30 % of the true tip elastic RMS (on the displacement vector: one
#:   axis of a link is axial, stiff, its RMS ~ 0 and its ratio meaningless): the studies give
#:   2-9 %, 3x margin;
#: - mean NIS in [0.5, 2] x dim(y): a consistent filter's mean is dim(y) with a standard error
#:   of sqrt(2 dim / N) < 0.1 dim for N >= 250 samples; the factor 2 band (the estimator's own
#:   ``converged_nis_factor``) admits the model error of the reduction and the frozen-coefficient
#:   predictor (the studies: 0.9-1.5 x dim), a factor 0.5 flags a Q or R far too large;
#: - no divergence (non-finite state or the EKF's own divergence flag).
CRITERIA = {"joint_rms_below_sigma": "joint-angle RMS error < the angle sensor's sigma",
            "tip_elastic_error_ratio": "tip elastic RMS error <= 30 % of the true tip elastic RMS",
            "nis_consistent": "mean NIS in [0.5, 2] x measurement dim",
            "not_diverged": "no divergence"}
TIP_RATIO_MAX = 0.30
NIS_BAND = (0.5, 2.0)


def _shipped_config(pkg: str, name: str) -> Path:
    """A shipped parameter file: the source tree next to this package (the editable core), else
    an installed ``share/<pkg>/config`` on AMENT_PREFIX_PATH (read as a path list: the core
    imports nothing of ROS)."""
    cands = [Path(__file__).resolve().parents[3] / pkg / "config" / name]
    cands += [Path(p) / "share" / pkg / "config" / name
              for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for c in cands:
        if c.is_file():
            return c
    raise FileNotFoundError(f"shipped {pkg}/config/{name} not found (looked in {cands[0].parent})")


def _set_params(text: str, values: dict, where: str) -> str:
    """``text`` (a ROS parameter YAML) with each ``name: value`` line set to ``values[name]``,
    comments and order kept; the result is parsed back and checked to hold exactly those values."""
    import yaml
    for name, v in values.items():
        pat = re.compile(rf"^(\s+{re.escape(name)}:)[ \t]*\S.*$", re.M)
        if len(pat.findall(text)) != 1:
            raise ValueError(f"{where}: no single '{name}:' line to set")
        text = pat.sub(lambda m, v=v: f"{m.group(1)} {json.dumps(v)}", text)
    got = yaml.safe_load(text)["/**"]["ros__parameters"]
    bad = [n for n, v in values.items() if got[n] != v]
    if bad:
        raise ValueError(f"{where}: {bad[0]} did not round-trip ({got[bad[0]]!r})")
    return text


def plant_params(mech) -> dict:
    """The plant parameters the synthesis sets: the mechanism's absolute path; for a semicircle
    ``motion:`` the file's radius and duration (the plant node takes these two from its
    parameters for a semicircle, defaults the six-bar's 0.15 m, 3 s: flexobs_plant.sim_worker;
    any other motion is the file's own there)."""
    out = {"mechanism": str(Path(mech.source).resolve())}
    spec = mech.motion
    if spec is not None and spec["type"] == "task" and spec["path"] == "semicircle":
        out["motion_radius"] = float(spec["radius"])
        out["motion_duration"] = float(spec["duration"])
    return out


def synthesize(mech, ref, run_s: float | None = None, seed: int = 0, path_points: int = 25) -> dict:
    """The synthesis report of ``mech`` along ``ref`` (module docstring); keys as ``--json``.
    ``run_s``: length of the consistency run [s] (default: the motion + SETTLE_S, capped)."""
    from flexobs_core.estimation.config import EstimatorConfig
    from flexobs_core.estimation.observer import Observer
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.reduction.reduced_model import ReducedModel
    from flexobs_core.reduction.report import accuracy_report
    from flexobs_core.studies.study import observability_rank, run_study

    full = FullModel(mech)
    modes_hz = full.modes(mech.q_star)[0]
    red = ReducedModel(full)    # the file's reduction: settings, as the live estimator's model
    rep = accuracy_report(full, red, n_path=path_points, ref=ref, methods=("modified",))
    plan = rep["predictor"]
    est = EstimatorConfig(mechanism=str(Path(mech.source).resolve()), n_substeps=int(plan["substeps"]),
                          predictor="rk4")
    est.validate()
    obs = Observer(red, est.observer_config())
    if run_s is None:
        run_s = min(ref.duration + SETTLE_S, DURATION_CAP_S)
    # run_study runs ref.duration + settle: a negative settle cuts the motion short (same speed)
    res = run_study(obs, seed=seed, settle=run_s - ref.duration, mechanism=mech, ref=ref)
    ranks = observability_rank(obs, np.asarray(rep["path_detail"]["Q"]))
    rates = rate_check(full, ref)
    m = res.metrics
    dim = int(m["measurement_dim"])
    joints = {}
    for k, i in enumerate(obs.angle_idx):
        sensor, coord = obs.y_names[k], mech.q_names[int(i)]
        e, s = m["rms_error"][coord], float(obs.sigma[sensor])
        joints[sensor] = {"coordinate": coord, "rms_error_rad": e, "sigma_rad": s, "ratio": e / s}
    err_tip = res.est["tip_elastic"] - res.truth["tip_elastic"]
    tip_err = float(np.sqrt(np.mean(np.sum(err_tip**2, axis=1))))
    tip_true = float(np.sqrt(np.mean(np.sum(res.truth["tip_elastic"] ** 2, axis=1))))
    tip_ratio = tip_err / tip_true if tip_true > 0 else float("inf")
    nis_ratio = m["nis_mean"] / dim
    checks = {"joint_rms_below_sigma": all(j["ratio"] < 1.0 for j in joints.values()),
              "tip_elastic_error_ratio": bool(tip_ratio <= TIP_RATIO_MAX),
              "nis_consistent": bool(NIS_BAND[0] <= nis_ratio <= NIS_BAND[1]),
              "not_diverged": not m["diverged"]}
    failed = [k for k, v in checks.items() if not v]
    return {
        "mechanism": mech.name, "file": str(Path(mech.source).resolve()),
        "n_dof": int(full.n), "n_rigid": int(full.n_q), "n_elastic": int(full.n_u),
        "modes_hz": modes_hz[:10],
        "rate_check": rates,
        "reduction": {"r": rep["n_reduced"], "n_masters": rep["n_masters"], "n_interior": rep["n_interior"],
                      "band_hz": rep["band_hz"], "band_source": rep["band_source"],
                      "selection_met": rep["selection_met"], "table": rep["table"],
                      "nco_min_path": rep["path"]["modified"]["min_nco"],
                      "eps_f_max_path_percent": rep["path"]["modified"]["max_eps_f_percent"],
                      "max_frequency_hz": rep["max_frequency_hz"],
                      "max_frequency_path_hz": rep["max_frequency_path_hz"]},
        "observability_rank": int(min(ranks)), "observability_ranks": ranks,
        "observability_configurations": len(ranks), "state_dim": int(obs.nz),
        "predictor": {"method": plan["method"], "substeps": int(plan["substeps"]), "h_s": plan["h_s"],
                      "omega_max_h": plan["omega_h"], "limit": plan["limit"], "dt_s": plan["dt_s"],
                      "detail": obs.predictor_detail, "backend": obs.backend},
        # the first step carries the kernels' load (numba cache or compile): not the predictor's cost
        "predictor_cost_ms": float(np.mean(res.step_ms[1:])),
        "consistency": {"duration_s": float(res.t[-1] - res.t[0]), "motion_duration_s": float(ref.duration),
                        "seed": int(seed),
                        "samples": len(res.nis), "nis_mean": m["nis_mean"], "measurement_dim": dim,
                        "nis_per_dim": nis_ratio, "joints": joints,
                        "tip_elastic_rms_error_m": tip_err, "tip_elastic_rms_true_m": tip_true,
                        "tip_elastic_ratio": tip_ratio, "diverged": bool(m["diverged"]),
                        "ekf_step_ms": m["ekf_step_ms"]},
        "criteria": checks, "failed": failed, "ok": not failed,
        "estimator_settings": {"mechanism": est.mechanism, "n_substeps": est.n_substeps,
                               "predictor": est.predictor},
        "plant_settings": plant_params(mech),
    }


def write_outputs(rep: dict, out: Path) -> list[str]:
    """DIR/plant.yaml, DIR/estimator.yaml (the shipped files, settings of ``rep`` set), DIR/synth.json."""
    from flexobs_core.studies.cli import _dump
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for pkg, name, values in (("flexobs_plant", "plant.yaml", rep["plant_settings"]),
                              ("flexobs_estimator", "estimator.yaml", rep["estimator_settings"])):
        src = _shipped_config(pkg, name)
        text = _set_params(src.read_text(), values, str(src))
        head = (f"# written by `./flexobs synth {rep['file']}` from {src.name} (shipped): "
                f"set {', '.join(values)}\n")
        (out / name).write_text(head + text)
        files.append(str(out / name))
    files.append(str(out / "synth.json"))
    rep["files"] = files
    (out / "synth.json").write_text(_dump(rep) + "\n")
    return files


def format_report(rep: dict) -> str:
    r, p, c = rep["reduction"], rep["predictor"], rep["consistency"]
    yes = {True: "ok", False: "FAILED"}
    L = [f"{rep['mechanism']} ({rep['file']}): {rep['n_dof']} dofs = {rep['n_rigid']} ERLS + "
         f"{rep['n_elastic']} elastic",
         "free modes at q* [Hz]: " + ", ".join(f"{f:.2f}" for f in rep["modes_hz"]),
         format_rate_check(rep["rate_check"]),
         f"reduction: r = {r['r']} ({r['n_masters']} masters + {r['n_interior']} interior modes), band "
         f"{r['band_hz']:g} Hz ({r['band_source']}), selection {'met' if r['selection_met'] else 'NOT met'}",
         f"  {'f full [Hz]':>12} {'f reduced [Hz]':>15} {'NCO':>8} {'eps_f [%]':>10}"]
    L += [f"  {t['f_full_hz']:12.2f} {t['f_reduced_hz']:15.2f} {t['nco']:8.4f} {t['eps_f_percent']:10.4f}"
          for t in r["table"]]
    L += [f"  along the motion: min NCO {r['nco_min_path']:.4f}, max eps_f {r['eps_f_max_path_percent']:.3f} %",
          f"observability rank at rest along the motion: min {rep['observability_rank']}/{rep['state_dim']} "
          f"({rep['observability_configurations']} configurations)"
          + ("" if rep["observability_rank"] == rep["state_dim"] else "  WARNING: not fully observable"),
          f"predictor: {p['detail']} (path max omega h {p['omega_max_h']:.2f}); {p['backend']} backend, "
          f"EKF step {rep['predictor_cost_ms']:.3f} ms mean (median {c['ekf_step_ms']['median']:.3f}, "
          f"p99 {c['ekf_step_ms']['p99']:.3f}; measured on this machine, its load included)",
          f"consistency run ({c['duration_s']:g} s of the {c['motion_duration_s']:g} s motion + "
          f"{SETTLE_S:g} s settle, seed {c['seed']}, {c['samples']} samples):"]
    for name, j in c["joints"].items():
        L.append(f"  {name}: RMS error {j['rms_error_rad']:.2e} rad = {j['ratio']:.2f} sigma ({j['sigma_rad']:.2e})")
    L += [f"  tip elastic: RMS error {c['tip_elastic_rms_error_m']:.2e} m = {100 * c['tip_elastic_ratio']:.1f} % "
          f"of its RMS {c['tip_elastic_rms_true_m']:.2e} m",
          f"  NIS mean {c['nis_mean']:.2f} = {c['nis_per_dim']:.2f} x dim {c['measurement_dim']}; "
          f"diverged: {'yes' if c['diverged'] else 'no'}"]
    L += [f"  [{yes[rep['criteria'][k]]}] {desc}" for k, desc in CRITERIA.items()]
    L.append("ok" if rep["ok"] else "NOT ok: " + ", ".join(CRITERIA[k] for k in rep["failed"]) + " failed")
    if rep.get("files"):
        d = Path(rep["files"][0]).parent
        L += ["wrote " + ", ".join(rep["files"]),
              f"live: ./flexobs demo --plant-params {d / 'plant.yaml'} --estimator-params {d / 'estimator.yaml'}"]
    return "\n".join(L)


def cmd_synth(args) -> int:
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.model.indices import PartitionError
    from flexobs_core.reduction.reduced_model import ReductionError
    from flexobs_core.studies.cli import UserError, _dump, load_user_mechanism, make_reference
    run_s = args.duration
    if run_s is not None and not (np.isfinite(run_s) and run_s >= 0.1):
        # 50 samples at least: a mean NIS over fewer says nothing about consistency
        raise UserError(f"--duration must be >= 0.1 s, got {run_s}")
    mech = load_user_mechanism(args)
    args.duration = None          # make_reference: the motion at its own duration (speed)
    ref = make_reference(args, FullModel(mech))
    try:
        rep = synthesize(mech, ref, run_s=run_s, seed=args.seed)
    except (ReductionError, PartitionError) as exc:
        raise UserError(f"{mech.source}: {exc}") from None
    if args.out:
        try:
            write_outputs(rep, Path(args.out))
        except OSError as exc:
            raise UserError(f"--out {args.out}: {exc}") from None
    print(_dump(rep) if args.json else format_report(rep))
    return 0 if rep["ok"] else 1


def add_synth_parser(sub, common) -> None:
    p = sub.add_parser("synth", help="observer synthesis: modes, reduction, predictor, observability, "
                       "a consistency run, parameter files for the live system",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("mechanism", metavar="MECH.yaml", help="mechanism YAML (SCHEMA.md)")
    p.add_argument("--motion", metavar="FILE", default=None,
                   help="motion YAML (default: the mechanism's motion:, else the default excursion)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help=f"length of the consistency run [s]: the motion at its own speed, then "
                        f"{SETTLE_S:g} s settle, cut at S (default: all of it, at most {DURATION_CAP_S:g} s)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the consistency run (default 0)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write DIR/plant.yaml, DIR/estimator.yaml, DIR/synth.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_synth)
