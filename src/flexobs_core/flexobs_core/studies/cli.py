"""Command-line tools of the ROS-free core: ``./flexobs modes|simulate|reduce|study|sensitivity|campaign|synth``.

Each subcommand has ``--help``; those that report have ``--json`` (one JSON object on
stdout, keys documented in docs/cli.md).  Errors in the user's input (a bad mechanism file,
a wrong number of values) print one line ``flexobs <sub>: error: ...`` and exit 2.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


class UserError(Exception):
    """Bad input from the command line: reported in one line, exit code 2."""


def _floats(n):
    def parse(values):
        if len(values) != n:
            raise UserError(f"expected {n} values, got {len(values)}")
        arr = np.asarray(values, float)
        if not np.all(np.isfinite(arr)):
            raise UserError(f"values must be finite, got {values}")
        return arr
    return parse


def load_user_mechanism(args):
    """The ``--mechanism`` file, validated (UserError naming the file and item)."""
    from flexobs_core.model.mechanism import MechanismError, load_mechanism
    try:
        return load_mechanism(args.mechanism)
    except MechanismError as exc:
        raise UserError(str(exc)) from None


def _load(args, **kw):
    from flexobs_core.model.full_model import FullModel
    return FullModel(load_user_mechanism(args), **kw)


def make_reference(args, model):
    """The reference motion of a tool: ``--motion FILE`` (else the mechanism's ``motion:``, else
    the default excursion), ``--duration`` if given; UserError naming the file and item."""
    from flexobs_core.model.mechanism import MechanismError
    from flexobs_core.model.motion import load_motion
    from flexobs_core.simulation.trajectory import MotionError, ReferenceMotion
    try:
        spec = load_motion(args.motion, model.mech) if getattr(args, "motion", None) else None
        return ReferenceMotion(model, duration=getattr(args, "duration", None), motion=spec)
    except (MechanismError, MotionError) as exc:
        raise UserError(str(exc)) from None


def _dump(obj) -> str:
    def conv(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(type(o))
    return json.dumps(obj, default=conv, indent=2)


# ---------------------------------------------------------------- modes
def cmd_modes(args) -> int:
    fm = _load(args)
    q = fm.mech.q_star if args.q is None else _floats(fm.n_q)(args.q)
    f, _ = fm.modes(q)
    fc, _ = fm.modes(q, clamped=True)
    n = args.n
    out = {"mechanism": fm.mech.name, "n_dof": fm.n, "n_rigid": fm.n_q, "n_elastic": fm.n_u,
           "q": q, "frequencies_hz": f[:n], "clamped_frequencies_hz": fc[:n],
           "note": "frequencies_hz: free modes of (K_bar, M_bar) without the rigid ones (Table 2); "
                   "clamped: ERLS coordinates held"}
    if args.json:
        print(_dump(out))
        return 0
    print(f"{fm.mech.name}: {fm.n} dofs = {fm.n_q} ERLS + {fm.n_u} elastic; q = {np.round(q, 4).tolist()}")
    print(" mode   free [Hz]   q clamped [Hz]")
    for k in range(min(n, len(f))):
        print(f" {k + 1:4d} {f[k]:11.2f} {fc[k]:15.2f}")
    return 0


# ---------------------------------------------------------------- simulate
def cmd_simulate(args) -> int:
    from flexobs_core.simulation.simulate import simulate_open_loop
    from flexobs_core.studies.plots import plot_open_loop
    if not (args.payload_factor >= 0):
        raise UserError("--payload-factor must be >= 0")
    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration must be > 0, got {args.duration}")
    fm = _load(args, payload_factor=args.payload_factor)
    nominal = _load(args)
    ref = make_reference(args, nominal)
    run = simulate_open_loop(fm, ref, t_end=ref.duration + args.settle)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "simulation.npz", t=run.t, x=run.x, v=run.v, tau=run.tau, tip=run.tip,
                        tip_ref=run.tip_ref, tip_elastic=run.tip_elastic, q_names=np.array(fm.mech.q_names))
    pngs = plot_open_loop(run, ref, out)
    err = run.tip - run.tip_ref
    el = run.tip_elastic
    summary = {"duration_s": float(run.t[-1]), "samples": len(run.t), "payload_factor": args.payload_factor,
               "tip_error_max_m": float(np.max(np.linalg.norm(err, axis=1))),
               "tip_error_rms_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
               "tip_elastic_rms_m": np.sqrt(np.mean(el**2, axis=0)),
               "tip_elastic_max_m": np.max(np.abs(el), axis=0),
               "torque_max_nm": np.max(np.abs(run.tau), axis=0),
               "files": [str(out / "simulation.npz")] + [str(p) for p in pngs]}
    if args.json:
        print(_dump(summary))
    else:
        for k, v in summary.items():
            print(f"{k}: {v}")
    return 0


# ---------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="flexobs", description="flexobs core tools")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, motion: bool = True):
        p.add_argument("--mechanism", metavar="FILE", default=None,
                       help="mechanism YAML (default: the paper's six-bar, data/six_bar.yaml)")
        if motion:
            p.add_argument("--motion", metavar="FILE", default=None,
                           help="motion YAML (SCHEMA.md 'Motion'; default: the mechanism's motion:, "
                                "else the default excursion)")
        return p

    p = common(sub.add_parser("modes", help="dof counts and natural frequencies at a configuration"),
               motion=False)
    p.add_argument("--q", nargs="+", type=float, metavar="Q", help="configuration (default q*)")
    p.add_argument("--n", type=int, default=10, help="number of modes to print (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_modes)

    p = common(sub.add_parser("simulate", help="open-loop motion of the full model under computed torques"))
    p.add_argument("--payload-factor", type=float, default=1.0, help="plant tip payload x F (default 1)")
    p.add_argument("--duration", type=float, default=None, help="motion time [s] (default: the motion's)")
    p.add_argument("--settle", type=float, default=0.0, help="extra time after the motion [s]")
    p.add_argument("--out", default="out/simulate", help="output directory (npz + PNG)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)

    for name, mod in (("reduce", "reduction.report"), ("study", "studies.study"),
                      ("sensitivity", "studies.sensitivity"), ("campaign", "studies.campaigns.run"),
                      ("synth", "studies.synth")):
        try:
            m = __import__(f"flexobs_core.{mod}", fromlist=["x"])
            getattr(m, f"add_{name}_parser")(sub, common)
        except (ImportError, AttributeError):
            pass
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"flexobs {args.cmd}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # run the package's module, not this __main__ copy: subcommand modules import UserError
    # from flexobs_core.studies.cli, and main() must catch that very class
    from flexobs_core.studies.cli import main as _main
    sys.exit(_main())
