"""Offline estimation study (paper sec. 4.2, Figs. 3-10): truth + sensors + observer.

``run_study`` simulates the reference motion (the mechanism file's ``motion:``; the six-bar's
semicircle) with the full model as the real mechanism
(payload x ``payload_factor`` in the plant only), feeds the noisy quantised measurements and
the measured torques to the observer (nominal model), and returns the time histories and
the error metrics: RMS errors per estimated quantity, the signal RMS of the true tip elastic
displacement, mean NIS, the FFT peak of the tip elastic displacement (truth vs estimate), and
the observer's step timing.
"""
from __future__ import annotations

import time

import numpy as np

from flexobs_core.estimation.observer import Observer, make_observer
from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.plant import Plant
from flexobs_core.simulation.trajectory import ReferenceMotion
from flexobs_core.studies.results import StudyResult, metrics


def run_study(observer: Observer, payload_factor: float = 1.0, seed: int = 0, duration: float | None = None,
              settle: float = 0.5, mechanism=None, ref: ReferenceMotion | None = None,
              noise: bool = True, sigma: dict | None = None, torque_input: str = "measured") -> StudyResult:
    """Simulate truth + sensors and run the observer over the motion (+ settle time).
    ``duration``: the motion's (default: its own, the six-bar's 3 s); ignored with ``ref``.
    ``sigma``: the plant's sensor noise std per channel (default: the nominal mechanism's, as
    the observer's R); ``torque_input``: the observer's input, ``"measured"`` (the torque
    sensors, the paper) or ``"applied"`` (the torques the plant applied, exact)."""
    if torque_input not in ("measured", "applied"):
        raise ValueError(f"torque_input must be 'measured' or 'applied', got {torque_input!r}")
    truth_model = FullModel(mechanism, payload_factor=payload_factor)
    ref = ref or ReferenceMotion(FullModel(mechanism), duration=duration)
    plant = Plant(truth_model, ref, sample_dt=observer.cfg.dt, seed=seed, noise=noise, sigma=sigma)
    n = int(round((ref.duration + settle) / plant.sample_dt)) + 1
    s0 = plant.measure()
    observer.reset(s0.t, s0.angles)  # start from the measured angles, at rest
    keys = ("q", "q_dot", "tip_elastic", "tip_elastic_velocity", "tip", "curvatures")
    T, TR, ES, ME = [], {k: [] for k in keys}, {k: [] for k in keys}, {"angles": [], "curvatures": [],
                                                                           "torques": []}
    nis, step_ms = [], []
    nq = truth_model.n_q
    applied = torque_input == "applied"
    held = s0.true_torques if applied else s0.torques
    s = s0
    for k in range(n):
        if k > 0:
            plant.advance()
            s = plant.measure()
            t0 = time.perf_counter()
            res = observer.step(s.t, s.angles, s.curvatures, held)
            step_ms.append(1e3 * (time.perf_counter() - t0))
            nis.append(res["nis"])
            held = s.true_torques if applied else s.torques
        e = observer.estimate()
        T.append(s.t)
        for dct, vals in ((TR, (s.x[:nq], s.v[:nq], s.tip_elastic, s.tip_elastic_velocity, s.tip,
                                s.true_curvatures)),
                          (ES, (e["q"], e["q_dot"], e["tip_elastic"], e["tip_elastic_velocity"],
                                e["tip_position"], observer.g(observer.ekf.x)[len(observer.angle_idx):]))):
            for key, v in zip(keys, vals, strict=True):
                dct[key].append(np.array(v, float))
        ME["angles"].append(s.angles)
        ME["curvatures"].append(s.curvatures)
        ME["torques"].append(s.torques)
    res = StudyResult(np.array(T), {k: np.array(v) for k, v in TR.items()},
                      {k: np.array(v) for k, v in ES.items()}, {k: np.array(v) for k, v in ME.items()},
                      np.array(nis), np.array(step_ms))
    res.metrics = metrics(res, observer)
    res.metrics["payload_factor"] = payload_factor
    res.metrics["seed"] = seed
    return res


def observability_rank(observer: Observer, configurations, tol: float = 1e-9) -> list[int]:
    """Rank of the linearised system at rest at each configuration (PBH eigenvector test).

    At z = [q, 0] the pair (A, D) is observable iff no eigenvector v of A has D v = 0; the
    rank reported is 2r minus the number of eigenvectors with |D v| < tol |D| |v|
    (more robust than the Kalman matrix [D; DA; ...], whose powers of A span kHz modes)."""
    ranks = []
    tau0 = np.zeros(len(observer.torque_names))
    for q in configurations:
        z = np.zeros(observer.nz)
        z[: observer.n_q] = q
        A = observer.jacobian(z, tau0)
        D = observer.g_jac(z)
        w, V = np.linalg.eig(A)
        Dn = np.linalg.norm(D, 2)
        bad = sum(np.linalg.norm(D @ V[:, i]) < tol * Dn * np.linalg.norm(V[:, i]) for i in range(len(w)))
        ranks.append(int(observer.nz - bad))
    return ranks


def workspace_configurations(ref: ReferenceMotion, n: int = 24, seed: int = 1):
    """n configurations over the workspace: along the path and scattered around it."""
    rng = np.random.default_rng(seed)
    idx = np.linspace(0, len(ref.t) - 1, n // 2).astype(int)
    qs = [ref.Q[i] for i in idx]
    kin = ref.model.kin
    while len(qs) < n:
        q = ref.Q[rng.integers(len(ref.t))] + rng.normal(0, 0.15, ref.model.n_q)
        try:
            kin.solve(q)
            qs.append(q)
        except Exception:  # unreachable configuration: draw again
            continue
    return qs


def cmd_study(args) -> int:
    import json
    from pathlib import Path

    from flexobs_core.model.indices import PartitionError
    from flexobs_core.reduction.reduced_model import ReductionError
    from flexobs_core.studies.cli import UserError, _dump, load_user_mechanism, make_reference
    from flexobs_core.studies.plots import plot_study
    if not args.payload_factor >= 0:
        raise UserError("--payload-factor must be >= 0")
    mech = load_user_mechanism(args)
    ref = make_reference(args, FullModel(mech))
    try:
        obs = make_observer(args.filter, mech)
    except (ReductionError, PartitionError) as exc:
        raise UserError(f"{mech.source}: {exc}") from None
    if args.sensor_profile:
        from flexobs_core.simulation.sensor_profile import SensorProfileError, load_sensor_profile
        from flexobs_core.studies.profile_study import run_profile_study
        try:
            profile = load_sensor_profile(args.sensor_profile)
            res = run_profile_study(obs, profile, payload_factor=args.payload_factor, seed=args.seed,
                                    settle=args.settle, mechanism=mech, ref=ref)
        except SensorProfileError as exc:
            raise UserError(str(exc)) from None
    else:
        res = run_study(obs, payload_factor=args.payload_factor, seed=args.seed, settle=args.settle,
                        mechanism=mech, ref=ref)
    ranks = observability_rank(obs, workspace_configurations(ref))
    m = res.metrics
    m["observability_rank_min"] = int(min(ranks))
    m["observability_configurations"] = len(ranks)
    m["state_dim"] = obs.nz
    from flexobs_core.model.validity import (  # issue #21: link rate vs first clamped mode
        format_rate_check,
        rate_check,
    )
    m["rate_check"] = rate_check(FullModel(mech), ref)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    m["files"] = [str(p) for p in plot_study(res, out, obs.full.mech.q_names)]
    (out / "study.json").write_text(json.dumps(json.loads(_dump(m)), indent=2))
    if args.json:
        print(_dump(m))
    else:
        r = m["rms_error"]
        print(f"{m['filter']} EKF ({m['state_dim']} states, predictor {m['predictor_detail']}), seed {args.seed}, "
              f"payload x{args.payload_factor}")
        for k in obs.full.mech.q_names:
            print(f"  {k}: RMS error {r[k]:.2e} rad (sigma {m['sigma'][k]:.1e}), {k}_dot {r[k + '_dot']:.2e} rad/s")
        for a in "xy":
            print(f"  tip {a}: RMS error {r['tip_' + a]:.2e} m of signal RMS {m['rms_true_tip_elastic']['tip_' + a]:.2e} m; "
                  f"velocity {r['tip_' + a + '_dot']:.2e} m/s")
        print(f"  NIS mean {m['nis_mean']:.2f} (dim {m['measurement_dim']}), observability rank min "
              f"{m['observability_rank_min']}/{obs.nz}, step {m['ekf_step_ms']['median']:.3f} ms median, "
              f"{m['ekf_step_ms']['p99']:.3f} ms p99")
        if args.sensor_profile:
            rates = ", ".join(f"{k} {v:g} Hz" for k, v in m["rates_hz"].items())
            print(f"  sensor profile {m['sensor_profile']} ({rates}): {m['estimates']} estimates "
                  f"({m['estimate_rate_hz']:.0f} /s), {m['core'].get('partial_updates', 0)} partial updates")
        print("  " + format_rate_check(m["rate_check"]))
        print(f"  figures and study.json in {out}")
    return 0


def add_study_parser(sub, common) -> None:
    p = common(sub.add_parser("study", help="offline estimation study (paper Figs. 3-10)"))
    p.add_argument("--payload-factor", type=float, default=1.0, help="plant payload x F; the observer keeps 1")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--filter", choices=("reduced", "full"), default="reduced", help="observer model")
    p.add_argument("--duration", type=float, default=None, help="motion time [s] (default: the motion's)")
    p.add_argument("--settle", type=float, default=0.5, help="time after the motion [s]")
    p.add_argument("--sensor-profile", default=None, metavar="NAME|FILE",
                   help="sample each stream as this sensor profile says (aligned, drivers, jitter, dropouts, "
                        "slow_strain, or a YAML file: docs/sensor_profiles.md) and fuse the event stream "
                        "through the estimator core (default: the paper's aligned 500 Hz loop)")
    p.add_argument("--out", default="out/study", help="output directory (PNG + study.json)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study)
