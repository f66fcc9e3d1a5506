"""The reduction's accuracy report (paper Table 2 at q*, the interior mode ranking, sizes and
the accuracy along the reference motion of each method) and its command, ``./flexobs reduce``
(``python -m flexobs_core.reduction.report reduce ...`` stand-alone)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.reduction import imr
from flexobs_core.reduction.reduced_model import (
    METHODS,
    RK4_LIMIT,
    ReducedModel,
    ReductionError,
    describe_plan,
    rk4_plan,
)


# --------------------------------------------------------------------------- accuracy report
def path_configurations(full: FullModel, n: int = 25, ref=None) -> tuple[np.ndarray, np.ndarray]:
    """(t, Q): n configurations of the reference motion (ReferenceMotion.Q: the mechanism's), evenly in time."""
    from flexobs_core.simulation.trajectory import ReferenceMotion
    ref = ReferenceMotion(full) if ref is None else ref
    idx = np.unique(np.linspace(0, len(ref.t) - 1, n).round().astype(int))
    return ref.t[idx], ref.Q[idx]


def accuracy_report(full: FullModel, reduced: ReducedModel | None = None, band_hz: float | None = None,
                    n_path: int = 25, ref=None, methods=METHODS, png: str | Path | None = None,
                    dt: float = 2e-3, **kwargs) -> dict:
    """Table 2 at q*, the IMR ranking, sizes and the path indices of each method.

    ``reduced``: the modified model (built with ``kwargs`` if None).  The other methods use
    the same masters, q* and interior modes (Guyan: none).  Path: ``n_path`` configurations of
    the reference motion; at each, every full mode below band_hz is paired with its best reduced mode
    (all indices from H^T M_bar H, H^T K_bar H at that q).
    """
    if reduced is None:
        reduced = ReducedModel(full, band_hz=band_hz, **kwargs)
    band_hz = reduced.band_hz if band_hz is None else band_hz
    models = {}
    for meth in methods:
        if meth == reduced.method:
            models[meth] = reduced
        else:
            models[meth] = ReducedModel(full, q_star=reduced.q_star, masters=_masters_of(reduced),
                                        n_interior=0 if meth == "guyan" else reduced.n_eta,
                                        band_hz=band_hz, nco_min=reduced.nco_min,
                                        eps_max=reduced.eps_max, method=meth)
            if meth != "guyan":
                assert np.array_equal(models[meth].selected_modes, reduced.selected_modes)
    t, Q = path_configurations(full, n_path, ref)
    path, detail = {}, {m: {"min_nco": [], "max_eps_f_percent": [], "n_band": []} for m in methods}
    for q in Q:
        M, _, K, _ = full.matrices(q, np.zeros(full.n_q))
        fm = imr.free_modes(K, M, full.n_q)
        for meth, mdl in models.items():
            rows = imr.modal_accuracy(M, K, mdl.H(q), band_hz, full.n_q, fm)
            s = imr.summarize(rows)
            detail[meth]["min_nco"].append(s["min_nco"])
            detail[meth]["max_eps_f_percent"].append(s["max_eps_f_percent"])
            detail[meth]["n_band"].append(len(rows))
    for meth in methods:
        path[meth] = {"min_nco": float(np.min(detail[meth]["min_nco"])),
                      "max_eps_f_percent": float(np.max(detail[meth]["max_eps_f_percent"]))}
    table = [{k: r[k] for k in ("f_full_hz", "f_reduced_hz", "nco", "eps_f_percent")}
             for r in reduced.table_star]
    star = {meth: imr.summarize(models[meth].table_star if meth != "constant"
                                else reduced.table_star) for meth in methods}
    fmax = reduced.max_frequency_hz()
    fmax_path = max(reduced.max_frequency_hz(q) for q in Q)
    rep = {
        "mechanism": full.mech.name,
        "q_star": reduced.q_star.tolist(),
        "band_hz": band_hz,
        "band_source": reduced.band_source,
        "n_full": int(full.n),
        "n_reduced": int(reduced.r),
        "n_masters": int(reduced.m),
        "n_interior": int(reduced.n_eta),
        "p_names": reduced.p_names,
        "selected_modes": reduced.selected_modes.tolist(),
        "selection_met": bool(reduced.selection_met),
        "thresholds": {"nco_min": reduced.nco_min, "eps_max_percent": reduced.eps_max},
        "max_frequency_hz": fmax,
        "max_frequency_path_hz": fmax_path,
        "rk4": {"h": 1e-4, "omega_h": 2 * np.pi * max(fmax, fmax_path) * 1e-4, "limit": RK4_LIMIT,
                "stable": bool(2 * np.pi * max(fmax, fmax_path) * 1e-4 <= RK4_LIMIT),
                "h_max": RK4_LIMIT / (2 * np.pi * max(fmax, fmax_path))},
        # the EKF's predictor for this model at a measurement interval dt (observer.Observer)
        "predictor": rk4_plan(max(fmax, fmax_path), dt),
        "table": table,
        "ranking": [{"mode": int(k), "f_hz": float(reduced.interior_hz[k]),
                     "score": float(reduced.scores[k])} for k in reduced.ranking],
        "at_q_star": star,
        "path": path,
        "path_detail": {"t": t.tolist(), "Q": Q.tolist(),
                        **{m: {k: [float(x) for x in v] for k, v in d.items()} for m, d in detail.items()}},
        "sizes": {m: int(mdl.r) for m, mdl in models.items()},
    }
    if png is not None:
        plot_path(rep, png)
        rep["png"] = str(png)
    return rep


def _masters_of(reduced: ReducedModel) -> list[dict]:
    """Master list equivalent to the model's (from its names x_P@link)."""
    out = []
    for name in reduced.part.master_names:
        comp, rest = name.split("_", 1)
        point, link = rest.rsplit("@", 1)
        if out and out[-1]["link"] == link and out[-1]["point"] == point:
            out[-1]["dofs"].append(comp)
        else:
            out.append({"link": link, "point": point, "dofs": [comp]})
    return out


def plot_path(rep: dict, png: str | Path) -> None:
    """PNG of min NCO and max eps_f along the path for each method (matplotlib Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = rep["path_detail"]
    t = np.array(d["t"])
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    style = {"modified": ("C0", "o-"), "constant": ("C3", "s--"), "guyan": ("C2", "^:")}
    for meth in rep["path"]:
        col, ls = style.get(meth, ("k", "x-"))
        lab = f"{meth} (r={rep['sizes'][meth]})"
        ax[0].plot(t, d[meth]["min_nco"], ls, color=col, ms=3, label=lab)
        ax[1].semilogy(t, np.maximum(d[meth]["max_eps_f_percent"], 1e-4), ls, color=col, ms=3,
                       label=lab)
    ax[0].axhline(0.98, color="gray", lw=0.8, ls="--")
    ax[1].axhline(5.0, color="gray", lw=0.8, ls="--")
    ax[0].set_ylabel("min NCO over band")
    ax[0].set_ylim(-0.05, 1.05)
    ax[1].set_ylabel("max eps_f over band [%]")
    ax[1].set_xlabel("time along the motion [s]")
    ax[0].legend(loc="lower left", fontsize=8)
    ax[0].set_title(f"{rep['mechanism']}: modes below {rep['band_hz']:g} Hz, q* = "
                    + ", ".join(f"{x:.4f}" for x in rep["q_star"]), fontsize=9)
    ax[0].grid(alpha=0.3)
    ax[1].grid(alpha=0.3, which="both")
    # zoom inset for the modified method
    ins = ax[0].inset_axes([0.55, 0.12, 0.42, 0.4])
    ins.plot(t, d["modified"]["min_nco"], "o-", color="C0", ms=2)
    ins.set_title("modified (zoom)", fontsize=7)
    ins.tick_params(labelsize=6)
    fig.tight_layout()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- CLI
def add_reduce_parser(subparsers, common=None) -> argparse.ArgumentParser:
    """Register ``reduce`` on an argparse subparsers object (``common(p)`` adds --mechanism)."""
    p = subparsers.add_parser("reduce", help="modified Craig-Bampton reduced model and its accuracy",
                              description="Build the reduced model (paper sec. 2.2, 4.1) and print "
                                          "Table 2 at q*, the interior mode ranking, the sizes and "
                                          "the accuracy along the reference motion for the modified CB, "
                                          "the constant CB and Guyan.")
    if common is not None:
        common(p)
    else:
        p.add_argument("--mechanism", metavar="FILE", default=None,
                       help="mechanism YAML (default: the paper's six-bar)")
    p.add_argument("--q-star", nargs="+", type=float, default=None, metavar="Q",
                   help="reduction configuration q* [rad] (default: the file's q_star)")
    p.add_argument("--band", type=float, default=None, metavar="HZ",
                   help="band [Hz] (default: the file's reduction.band_hz, else the SCHEMA.md rule)")
    p.add_argument("--n-interior", type=int, default=None,
                   help="interior modes to keep (default: automatic IMR selection)")
    p.add_argument("--nco-min", type=float, default=None, help="NCO threshold (default: file, else 0.99)")
    p.add_argument("--eps-max", type=float, default=None, help="eps_f threshold [%%] (default: file, else 2)")
    p.add_argument("--path-points", type=int, default=25,
                   help="configurations along the motion (default 25)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write DIR/reduction.json and DIR/reduction_path.png")
    p.set_defaults(func=cmd_reduce)
    return p


def cmd_reduce(args) -> int:
    """``./flexobs reduce``: Table 2 at q*, ranking, sizes, path summary (human or --json).

    Bad input: one line ``flexobs reduce: error: ...`` on stderr, exit code 2 (printed here
    rather than raised as cli.UserError: under ``python -m flexobs_core.studies.cli`` the cli module
    runs as __main__ and a UserError imported from flexobs_core.studies.cli is another class)."""
    import sys

    from flexobs_core.model.indices import PartitionError
    from flexobs_core.model.mechanism import MechanismError, load_mechanism
    from flexobs_core.model.motion import load_motion
    from flexobs_core.simulation.trajectory import MotionError, ReferenceMotion
    png = Path(args.out) / "reduction_path.png" if args.out else None
    try:
        mech = load_mechanism(args.mechanism)
        full = FullModel(mech)
        if args.q_star is not None:
            if len(args.q_star) != full.n_q or not np.all(np.isfinite(args.q_star)):
                raise ReductionError(f"--q-star needs {full.n_q} finite values, got {args.q_star}")
        if args.path_points < 2:
            raise ReductionError("--path-points must be >= 2")
        red = ReducedModel(full, q_star=args.q_star, n_interior=args.n_interior,
                           band_hz=args.band, nco_min=args.nco_min, eps_max=args.eps_max)
        ref = ReferenceMotion(full, motion=load_motion(args.motion, mech) if getattr(args, "motion", None)
                              else None)
        rep = accuracy_report(full, red, n_path=args.path_points, png=png, ref=ref)
    except (MechanismError, ReductionError, PartitionError, MotionError) as exc:
        print(f"flexobs reduce: error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "reduction.json").write_text(json.dumps(rep, indent=1))
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(format_report(rep))
        if args.out:
            print(f"\nwrote {Path(args.out) / 'reduction.json'} and {png}")
    return 0


def format_report(rep: dict) -> str:
    L = [f"modified Craig-Bampton reduction of {rep['mechanism']} at q* = "
         + " ".join(f"{x:.4f}" for x in rep["q_star"]),
         f"sizes: full n = {rep['n_full']}, reduced r = {rep['n_reduced']} "
         f"= {rep['n_masters']} masters + {rep['n_interior']} interior modes "
         f"(selected {rep['selected_modes']}, thresholds NCO >= {rep['thresholds']['nco_min']}, "
         f"eps_f <= {rep['thresholds']['eps_max_percent']} %: "
         f"{'met' if rep['selection_met'] else 'NOT met'})",
         "reduced coordinates p: " + ", ".join(rep["p_names"]),
         "",
         f"Table 2 equivalent (full modes below {rep['band_hz']:g} Hz at q*; band: {rep['band_source']}):",
         f"  {'f full [Hz]':>12} {'f reduced [Hz]':>15} {'NCO':>8} {'eps_f [%]':>10}"]
    for r in rep["table"]:
        L.append(f"  {r['f_full_hz']:12.2f} {r['f_reduced_hz']:15.2f} {r['nco']:8.4f} "
                 f"{r['eps_f_percent']:10.4f}")
    L += ["", "interior mode ranking (IMR score = max energy share over the band's modes):"]
    for k, r in enumerate(rep["ranking"][:10]):
        mark = "*" if r["mode"] in rep["selected_modes"] else " "
        L.append(f"  {k + 1:2d}{mark} interior mode {r['mode']:2d} {r['f_hz']:9.2f} Hz  "
                 f"score {r['score']:.3e}")
    rk = rep["rk4"]
    L += ["", f"highest reduced natural frequency: {rep['max_frequency_hz']:.1f} Hz at q*, "
          f"{rep['max_frequency_path_hz']:.1f} Hz along the path "
          f"(RK4 at h = 0.1 ms: omega h = {rk['omega_h']:.3f}, limit {rk['limit']:.3f}: "
          f"{'stable' if rk['stable'] else 'UNSTABLE'}; max stable h = {1e3 * rk['h_max']:.3f} ms)",
          f"EKF predictor: {describe_plan(rep['predictor'])}",
          "", f"along the motion ({len(rep['path_detail']['t'])} configurations):",
          f"  {'method':>9} {'r':>3} {'min NCO':>9} {'max eps_f [%]':>14}"]
    for meth, s in rep["path"].items():
        L.append(f"  {meth:>9} {rep['sizes'][meth]:3d} {s['min_nco']:9.4f} "
                 f"{s['max_eps_f_percent']:14.3f}")
    return "\n".join(L)


def main(argv=None) -> int:
    """Stand-alone entry (``python -m flexobs_core.reduction.report reduce ...``); ./flexobs uses cli.py."""
    ap = argparse.ArgumentParser(prog="flexobs")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_reduce_parser(sub)
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
