"""``./flexobs tune BAG``: choose the filter's noise parameters from a bag of measurements alone.

The bag's three measurement topics (the estimator node's inputs: /flexobs/joint_angles,
/flexobs/curvatures, /flexobs/measured_torques, or /flexobs/applied_torques with
``torque_input: applied``) are read in log-time order and parsed by the node's own CDR parser
(cdr.StampedArrays, the fields the node reads) into measurement parts; no truth topic is read.
flexobs_core.studies.tuning then runs the estimator core (the node's fusion path, as
``./flexobs reestimate``) over them for every parameter set of a bounded Nelder-Mead search
on the innovations' likelihood (docs/tuning.md), or, with ``--criterion als``, fits the noise
parameters to the innovations' autocovariances (tuning_als, no search), and writes, in ``--out``:

* ``estimator.yaml``   the parameter file (ROS 2 params, ``/**: ros__parameters``): the input
  parameters with the tuned q_model, q_model_rigid (and applied_torque_sigma_scale with
  ``torque_input: applied``), ``mechanism:`` the tuned mechanism file, sigma_scale_R 1;
* ``mechanism.yaml``   the mechanism file with every sensor's (and torque channel's) sigma tuned;
* ``tune.json``        the report (criterion, search trace and cost, NIS vs chi-square,
  innovation autocorrelation before/after, the written files re-checked);
* ``tune_criterion.png``, ``tune_nis.png``, ``tune_autocorrelation.png``.

The written files are checked by building the estimator from them (``EstimatorCore`` of the
written parameters, as the node would) and re-running it over the bag: its criterion must equal
the search's best (``verified`` in the report).  Errors: one line ``flexobs tune: error: ...``,
exit 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from dataclasses import fields
from pathlib import Path

from .bag_common import OneLineParser as _Parser
from .bag_common import nonneg_float as _nonneg

PROG = "flexobs tune"
#: the float64[] field each measurement kind is read from (as the estimator node reads them)
_FIELDS = {"angles": "position", "curvatures": "curvature", "torques": "effort"}


class TuneError(Exception):
    pass


def bag_parts(bag: str | Path, params: dict) -> tuple[list, dict]:
    """The bag's measurement parts (kind, stamp_ns, names, values) in log-time order, as the
    estimator node receives them, and counts per kind (undecodable messages are counted and
    skipped, as the node does)."""
    from sensor_msgs.msg import JointState

    from flexobs_msgs.msg import CurvatureArray

    from .bag_common import BagError, BagReader
    from .bag_reestimate import fast_mcap_source, input_topics
    from .cdr import CdrError, stamped_arrays

    topics = input_topics(params)
    kinds = dict(zip(topics, ("angles", "curvatures", "torques"), strict=True))
    parts, counts = [], {"angles": 0, "curvatures": 0, "torques": 0, "undecodable": 0}
    try:
        with BagReader(bag) as reader:
            fast_mcap_source(reader)
            reader.require(topics)
            for topic, typename in topics.items():
                have = reader.topics[topic].msgtype
                if have != typename:
                    raise TuneError(f"bag {bag}: {topic} has type {have}, expected {typename}")
            parsers = {t: stamped_arrays(CurvatureArray if k == "curvatures" else JointState, _FIELDS[k])
                       for t, k in kinds.items()}
            for conn, _ts, raw in reader.messages(topics):
                kind = kinds[conn.topic]
                try:
                    parser, which = parsers[conn.topic]
                    stamp, names, arrays = parser.parse(bytes(raw))
                except CdrError:
                    counts["undecodable"] += 1
                    continue
                parts.append((kind, stamp, list(names), arrays[which].copy()))
                counts[kind] += 1
    except BagError as exc:
        raise TuneError(str(exc)) from None
    return parts, counts


def split_params(params: dict) -> tuple[dict, dict]:
    """(EstimatorConfig fields, the node's other parameters) of a parameter mapping."""
    from flexobs_core.estimation.config import EstimatorConfig
    names = {f.name for f in fields(EstimatorConfig)}
    return ({k: v for k, v in params.items() if k in names},
            {k: v for k, v in params.items() if k not in names})


def tune_bag(bag: str | Path, params: dict, out: str | Path, budget: int = 150,
             tune_params=None, burn_in: float = 0.1, progress=None,
             criterion: str = "likelihood", horizon: int = 5, lags: int = 10,
             iterations: int = 4) -> dict:
    """Tune over ``bag`` starting from ``params`` (the node's parameters), write the files in
    ``out``; returns the report (also ``out/tune.json``).  ``criterion`` "als": autocovariance
    least squares (tuning_als.tune_als: ``lags``, at most ``iterations`` fits) instead of a search."""
    import yaml

    from flexobs_core.estimation.config import ConfigError, EstimatorConfig
    from flexobs_core.estimation.estimator import EstimatorCore
    from flexobs_core.studies import tuning, tuning_report

    t_wall = time.perf_counter()
    core_params, _node = split_params(params)
    try:
        cfg = EstimatorConfig.from_dict(core_params)
        cfg.validate()
    except (ConfigError, TypeError, ValueError) as exc:
        raise TuneError(f"estimator parameters: {exc}") from None
    parts, counts = bag_parts(bag, params)
    try:
        als = criterion == "als"
        tuner = tuning.Tuner(parts, cfg, burn_in=burn_in, criterion="likelihood" if als else criterion,
                             horizon=horizon if criterion.startswith("pem_ahead") else 0)
        if als:
            from flexobs_core.studies.tuning_als import tune_als
            search = tune_als(tuner, tune_params or tuning.PARAMS, iterations=min(iterations, max(1, (budget - 1) // 2)),
                              lags=lags, progress=progress)
        else:
            search = tuning.tune(tuner, tune_params or tuning.PARAMS, budget=budget, progress=progress)
    except tuning.TuningError as exc:
        raise TuneError(f"bag {bag}: {exc}") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    best = search.best.values
    mech_file = None
    if any(p in search.tuned for p in ("sigma_scale_angles", "sigma_scale_curvatures", "torque_sigma_scale")):
        mech_file = (out / "mechanism.yaml").resolve()
        mech_file.write_text("# written by `flexobs tune` (docs/tuning.md): the nominal mechanism with the\n"
                             "# sensors' noise sigma identified from the innovations of the bag "
                             f"{Path(bag).name}\n"
                             + yaml.safe_dump(tuning.tuned_mechanism(cfg, tuner, best), sort_keys=False))
    tuned = tuning.estimator_params(cfg, best, str(mech_file) if mech_file else None)
    # the start file's parameters (node ones included, in its order), the tuned ones replaced
    changed = ["q_model", "q_model_rigid"] + (["mechanism", "sigma_scale_R"] if mech_file else []) \
        + (["applied_torque_sigma_scale"] if cfg.torque_input == "applied" else [])
    written = {**params, **{k: tuned[k] for k in changed}}
    est_file = out / "estimator.yaml"
    head = ("# flexobs estimator parameters tuned by `flexobs tune` (docs/tuning.md) from the bag\n"
            f"# {bag}: criterion {criterion} of the innovations, {len(search.history)} evaluations.\n"
            + "".join(f"#   {k}: {v:.4g} (start {search.start.values[k]:.4g})\n" for k, v in best.items()))
    est_file.write_text(head + yaml.safe_dump({"/**": {"ros__parameters": written}}, sort_keys=False))

    # the written files, read back as the node would, must give the search's best
    from .bag_reestimate import load_params
    back_core, _ = split_params(load_params(str(est_file)))
    core = EstimatorCore(EstimatorConfig.from_dict(back_core))
    check = tuner.evaluate(best, core=core)
    rep = tuning_report.report(search, burn_in)
    rel = abs(check.criterion - search.best.criterion) / max(1.0, abs(search.best.criterion))
    rep.update({
        "bag": str(bag), "parts": counts, "files": {"params": str(est_file),
                                                   "mechanism": str(mech_file) if mech_file else None},
        "written_params": written,
        # same filter, other model build (numba cache, BLAS): equal to ~1e-9; 1e-6 says so
        "verified": {"criterion": check.criterion, "relative_difference": rel, "ok": bool(rel < 1e-6),
                     "nis_mean": check.nis_mean},
    })
    rep["files"]["png"] = [str(p) for p in tuning_report.plot_report(search, out)]
    rep["wall_s"] = time.perf_counter() - t_wall
    (out / "tune.json").write_text(json.dumps(rep, indent=2, default=_jsonable))
    return rep


def _jsonable(v):
    import numpy as np
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def _int_min(lo: int):
    """argparse type: an integer >= lo."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}: {text!r}")
        return v
    return parse


_positive_int, _nonneg_int = _int_min(1), _int_min(0)


def build_parser() -> argparse.ArgumentParser:
    from flexobs_core.studies.tuning import PARAMS
    from flexobs_core.studies.tuning_criteria import CRITERIA
    p = _Parser(prog=PROG, description=(
        "Choose the estimator's noise parameters (q_model, q_model_rigid, the angle and curvature "
        "sigma scales, the torque sigma scale) from a bag of measurements alone (no truth): "
        "maximum likelihood of the innovation sequence, J = mean(log det S + nu' S^-1 nu), "
        "by a bounded Nelder-Mead search in log space over re-estimations of the bag "
        "(docs/tuning.md); or --criterion als: autocovariance least squares. Writes OUT/estimator.yaml (+ OUT/mechanism.yaml with the tuned "
        "sigmas), OUT/tune.json and three PNGs."),
        epilog="Set FLEXOBS_DEBUG=1 to see tracebacks of unexpected errors.")
    p.add_argument("bag", metavar="BAG", help="rosbag2 bag directory with the measurement topics")
    p.add_argument("--params", metavar="FILE", help="starting estimator parameters (YAML, flat or "
                   "ROS 2 params file); default: the shipped config/estimator.yaml")
    p.add_argument("--out", default="out/tune", metavar="DIR", help="output directory (default out/tune)")
    p.add_argument("--budget", type=_positive_int, default=150, metavar="N",
                   help="at most N filter passes over the bag (default 150)")
    p.add_argument("--tune", default=",".join(PARAMS), metavar="P,P,...",
                   help=f"parameters to tune (default all: {','.join(PARAMS)})")
    p.add_argument("--burn-in", type=_nonneg, default=0.1, metavar="S",
                   help="seconds after the filter's start left out of the criterion (default 0.1)")
    p.add_argument("--criterion", choices=CRITERIA + ("als",), default="likelihood",
                   help="the criterion minimised (default likelihood; the others, of the gain alone, "
                        "end with Q and R scaled to NIS = m; als: autocovariance least squares, no "
                        "search; docs/tuning.md)")
    p.add_argument("--lags", type=_nonneg_int, default=10, metavar="N",
                   help="with --criterion als: innovation autocovariance lags 0..N (default 10)")
    p.add_argument("--iterations", type=_positive_int, default=4, metavar="N",
                   help="with --criterion als: at most N fits, each re-running the filter with the "
                        "last estimate (default 4; each costs 2 passes of the --budget)")
    p.add_argument("--horizon", type=_positive_int, default=5, metavar="N",
                   help="samples ahead of the pem_ahead criteria (default 5)")
    p.add_argument("--json", action="store_true", help="print the report (tune.json) on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from flexobs_core.studies.tuning import PARAMS

        from .bag_reestimate import load_params
        names = [s.strip() for s in args.tune.split(",") if s.strip()]
        bad = [n for n in names if n not in PARAMS]
        if bad or not names:
            raise TuneError(f"--tune: unknown parameter(s) {', '.join(bad) or '(none given)'}; "
                            f"choose from {', '.join(PARAMS)}")
        if args.budget < len(names) + 2:
            raise TuneError(f"--budget must be >= {len(names) + 2} for {len(names)} parameters")
        try:
            params = load_params(args.params)
        except Exception as exc:  # noqa: BLE001 - BagError: one line
            raise TuneError(str(exc)) from None

        def progress(i, ev):
            if not args.quiet:
                vals = " ".join(f"{k}={v:.3g}" for k, v in ev.values.items())
                print(f"{PROG}: [{i}/{args.budget}] J={ev.criterion:.5g} NIS={ev.nis_mean:.3g} {vals}"
                      + (f" ({ev.infeasible})" if ev.infeasible else ""), file=sys.stderr)
        rep = tune_bag(args.bag, params, args.out, args.budget, names, args.burn_in, progress,
                       args.criterion, args.horizon, args.lags, args.iterations)
    except TuneError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line, unless debugging
        if os.environ.get("FLEXOBS_DEBUG"):
            traceback.print_exc()
        print(f"{PROG}: error: {type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep, indent=2, default=_jsonable))
    b, s = rep["best"], rep["start"]
    print(f"{PROG}: wrote {rep['files']['params']}: J {s['criterion']:.4f} -> {b['criterion']:.4f}, "
          f"mean NIS {s['nis_mean']:.2f} -> {b['nis_mean']:.2f} (m = {b['meas_dim']:.0f}), "
          f"{rep['evaluations']} evaluations in {rep['search_seconds']:.0f} s"
          + ("" if rep["verified"]["ok"] else " (WARNING: the written files re-estimate to J "
             f"{rep['verified']['criterion']:.6g})"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
