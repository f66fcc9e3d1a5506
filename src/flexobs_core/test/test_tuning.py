"""flexobs_core.studies.tuning: the innovation-likelihood criterion, the search, the recordings.

Recordings are the plant's (full model + Newmark + sensors): the truth of the noise is known
(the plant draws sigma x noise_scale), so the tuned sigma scales are checked against it."""
import math

import numpy as np
import pytest

from flexobs_core.estimation.config import EstimatorConfig
from flexobs_core.estimation.estimator import EstimatorCore
from flexobs_core.studies import tuning as T
from flexobs_core.studies import tuning_report as TR


@pytest.fixture(scope="module")
def rec_x2():
    """1.2 s of the semicircle, every channel's noise x 2 (seed 3)."""
    rec = T.simulate_recording(noise_scale=2.0, seed=3, settle=0.0)
    n = 3 * 600
    return T.Recording(rec.parts[:n], rec.stamps[:600], rec.q[:600], rec.tip_elastic[:600])


@pytest.fixture(scope="module")
def tuner_x2(rec_x2):
    return T.Tuner(rec_x2.parts, {}, burn_in=0.1)


def test_criterion_is_the_innovation_likelihood(rec_x2, tuner_x2):
    """J of the start values = mean(-2 log N(nu; 0, S) - m log 2 pi) over the updates after the
    burn-in, computed here from an estimator core built by itself (not the tuner's injected
    observer) and the EKF's own log-likelihood (its Cholesky factor)."""
    ev = tuner_x2.evaluate({}, keep=True)
    core = EstimatorCore(EstimatorConfig())
    t0, terms, nis = None, [], []
    for kind, st, names, v in rec_x2.parts:
        for out in core.add(kind, st, names, v):
            if out["initialized"]:
                t0 = out["stamp_ns"]
            elif out["accepted"] and out["stamp_ns"] - t0 >= 0.1e9:
                ll = core.obs.ekf.log_likelihood
                terms.append(-2.0 * ll - 6 * math.log(2 * math.pi))
                nis.append(out["nis"])
    assert ev.n_updates == len(terms) > 500
    # same filter, same numbers: equal up to the last bits of a 6x6 Cholesky
    assert ev.criterion == pytest.approx(np.mean(terms), rel=1e-9, abs=1e-9)
    assert ev.nis_mean == pytest.approx(np.mean(nis), rel=1e-9)
    assert ev.meas_dim == 6
    # the start (Table 3 sigma) under-states the x2 noise: NIS far above m
    assert ev.nis_mean > 2.5 * 6


def test_criterion_independent_of_arrival_order(rec_x2, tuner_x2):
    """Torques of two samples swapped (A_k C_k A_k+1 C_k+1 T_k+1 T_k): the core fuses k+1, then
    re-fuses it after the late k (lag_window), outputting k+1 twice and two outputs from one add.
    J is over the final fusion order (the last output per stamp, each with its own S): the
    same as for the stream in order (equal up to rounding: 1e-8 leaves a wide margin)."""
    parts, sw, k, n = rec_x2.parts, [], 0, len(rec_x2.parts) // 3
    while k < n:
        if k >= 30 and k % 7 == 2 and k + 1 < n:
            a0, c0, t0 = parts[3 * k:3 * k + 3]
            a1, c1, t1 = parts[3 * k + 3:3 * k + 6]
            sw += [a0, c0, a1, c1, t1, t0]
            k += 2
        else:
            sw += parts[3 * k:3 * k + 3]
            k += 1
    ev0 = tuner_x2.evaluate({})
    ev = T.Tuner(sw, {}, burn_in=0.1).evaluate({})
    assert ev.n_updates == ev0.n_updates
    assert ev.n_samples > ev0.n_samples           # the re-fused events were output again
    assert ev.criterion == pytest.approx(ev0.criterion, rel=1e-8)


def test_scales_applied_to_R_and_Q(tuner_x2):
    """The tuner's observer has R and Sigma_T scaled per kind, q_model in its config."""
    base = tuner_x2.observer(tuner_x2.start)
    o = tuner_x2.observer({**tuner_x2.start, "sigma_scale_angles": 2.0, "sigma_scale_curvatures": 0.5,
                           "torque_sigma_scale": 3.0, "q_model": 1e-4})
    na = tuner_x2.n_angles
    r0, r1 = np.diag(base.R), np.diag(o.R)
    np.testing.assert_allclose(r1[:na], 4.0 * r0[:na], rtol=1e-12)
    np.testing.assert_allclose(r1[na:], 0.25 * r0[na:], rtol=1e-12)
    np.testing.assert_allclose(np.diag(o.ekf.R), r1, rtol=0)
    np.testing.assert_allclose(np.diag(o.Sigma_T), 9.0 * np.diag(base.Sigma_T), rtol=1e-12)
    assert o.cfg.q_model == 1e-4 and o.cfg.q_model_rigid == tuner_x2.start["q_model_rigid"]
    for n in tuner_x2.torque_names:
        assert o.sigma[n] == pytest.approx(3.0 * base.sigma[n])


def test_tune_recovers_the_noise_scale(rec_x2, tuner_x2):
    """Physics: the plant drew every channel's noise at 2 x its sigma; the likelihood's optimum
    of the two R scales is 2 (within 15 %: 600 samples x 3 channels give a scale to ~2 %; the
    rest is what Q absorbs at q_model fixed), the torque scale (Q, seen only through the
    accelerations it causes: weaker) within [1, 3], and the tuned filter is consistent."""
    s = T.tune(tuner_x2, ("sigma_scale_angles", "sigma_scale_curvatures", "torque_sigma_scale"),
               budget=40)
    v = s.best.values
    assert 1.7 <= v["sigma_scale_angles"] <= 2.3, v
    assert 1.7 <= v["sigma_scale_curvatures"] <= 2.3, v
    assert 1.0 <= v["torque_sigma_scale"] <= 3.0, v
    assert s.best.criterion < s.start.criterion - 1.0
    assert 0.8 <= s.best.nis_mean / s.best.meas_dim <= 1.25
    assert len(s.history) <= 40
    assert s.history[0] is s.start or s.history[0].values == s.start.values
    # untouched parameters stay at their start
    assert v["q_model"] == s.start.values["q_model"]
    rep = TR.report(s, 0.1)
    assert rep["evaluations"] == len(s.history) and rep["best"]["criterion"] == s.best.criterion
    assert len(rep["best"]["autocorrelation"]) == 51 and rep["best"]["autocorrelation"][0] == pytest.approx(1.0)


def test_tuning_reduces_truth_error_and_writes_pngs(rec_x2, tuner_x2, tmp_path):
    s = T.tune(tuner_x2, ("sigma_scale_angles", "sigma_scale_curvatures"), budget=12)
    e0 = T.truth_errors(s.start, rec_x2, skip=0.1)
    e1 = T.truth_errors(s.best, rec_x2, skip=0.1)
    # R too small by 4x makes the filter chase the noise: the tuned one is closer to the truth
    assert e1["joint_rms"] < e0["joint_rms"]
    files = TR.plot_report(s, tmp_path)
    assert [f.name for f in files] == ["tune_criterion.png", "tune_nis.png", "tune_autocorrelation.png"]
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000


def test_autocorrelation():
    rng = np.random.default_rng(0)
    n = 4000
    w = rng.standard_normal((n, 3))
    rho = TR.autocorrelation(w, 10)
    assert rho[0] == pytest.approx(1.0)
    assert np.all(np.abs(rho[1:]) < 4 / math.sqrt(n))       # white: |rho| ~ 1/sqrt(n)
    a = np.zeros((n, 3))                                     # AR(1), phi = 0.6
    for k in range(1, n):
        a[k] = 0.6 * a[k - 1] + w[k]
    rho = TR.autocorrelation(a, 3)
    np.testing.assert_allclose(rho[1:], [0.6, 0.36, 0.216], atol=0.05)
    w[5] = np.nan                                            # rows with NaN are dropped
    assert np.isfinite(TR.autocorrelation(w, 3)).all()


def test_bad_input_is_named(tuner_x2):
    with pytest.raises(T.TuningError, match="no torques"):
        T.check_parts([("angles", 0, (), [0.0] * 3), ("curvatures", 0, (), [0.0] * 3)])
    with pytest.raises(T.TuningError, match="part 1: unknown kind 'pressure'"):
        T.check_parts([("angles", 0, (), [0.0]), ("pressure", 0, (), [0.0])])
    with pytest.raises(T.TuningError, match="part 0: expected"):
        T.check_parts([("angles", 0)])
    with pytest.raises(T.TuningError, match="distinct names"):
        T.tune(tuner_x2, ("q_model", "R"), budget=20)
    with pytest.raises(T.TuningError, match="budget must be >= 4"):
        T.tune(tuner_x2, ("q_model", "q_model_rigid"), budget=3)
    with pytest.raises(T.TuningError, match="q_model must be a finite number > 0"):
        tuner_x2.evaluate({"q_model": -1.0})
    with pytest.raises(T.TuningError, match="burn_in"):
        T.Tuner([], {}, burn_in=-1)


def test_infeasible_is_reported(tuner_x2):
    """An R a thousand times too small gates every update (NIS >> gate 1000): J = inf, said why."""
    ev = tuner_x2.evaluate({"sigma_scale_angles": 0.02, "sigma_scale_curvatures": 0.02})
    assert ev.criterion == math.inf and ev.infeasible


def test_estimator_params_and_mechanism(tuner_x2):
    cfg = EstimatorConfig(sigma_scale_R=1.0)
    vals = {**tuner_x2.start, "q_model": 3e-6, "sigma_scale_curvatures": 2.0, "torque_sigma_scale": 0.5}
    d = T.estimator_params(cfg, vals, "/x/mech.yaml")
    assert d["q_model"] == 3e-6 and d["mechanism"] == "/x/mech.yaml" and d["sigma_scale_R"] == 1.0
    EstimatorConfig.from_dict(d).validate()
    m = T.tuned_mechanism(cfg, tuner_x2, vals)
    sig = {s["name"]: s["sigma"] for s in m["sensors"]}
    assert sig["gamma1"] == pytest.approx(2 * 5e-5) and sig["q1"] == pytest.approx(0.0031)
    assert {a["name"]: a["sigma"] for a in m["actuators"]}["T2"] == pytest.approx(0.2)
    from flexobs_core.model.mechanism import mechanism_from_dict
    mechanism_from_dict(m)   # still a valid mechanism


@pytest.mark.slow
def test_tune_all_five_x_half():
    """Full search on the 3.5 s recording with the noise x 0.5: every sigma scale near 0.5,
    the tuned filter consistent (the bench's figures, bench/bench_tune.py, on another seed)."""
    rec = T.simulate_recording(noise_scale=0.5, seed=4)
    s = T.tune(T.Tuner(rec.parts, {}), budget=150)
    v = s.best.values
    assert 0.4 <= v["sigma_scale_angles"] <= 0.6 and 0.4 <= v["sigma_scale_curvatures"] <= 0.6, v
    assert 0.2 <= v["torque_sigma_scale"] <= 1.0, v
    assert 0.8 <= s.best.nis_mean / s.best.meas_dim <= 1.25
    assert s.start.nis_mean / s.start.meas_dim < 0.4      # R 4 x too large at the start
    # at x 0.5 the reduced model's own error dominates the noise: the consistent filter is not
    # more accurate than the shipped one (docs/tuning.md, "What it cannot identify"), but not
    # much less either (measured 3.02e-6 vs 2.99e-6 m here; 15 % margin for other BLAS/CPUs)
    e0, e1 = T.truth_errors(s.start, rec, 0.1), T.truth_errors(s.best, rec, 0.1)
    assert e1["tip_elastic_rms"] < 1.15 * e0["tip_elastic_rms"] and e1["joint_rms"] < 1.15 * e0["joint_rms"]


@pytest.mark.parametrize("name", ["single_link", pytest.param("four_bar", marks=pytest.mark.slow)])
def test_other_mechanisms(name):
    """Any mechanism file: its own channels (single link: 1 angle + 1 curvature, m = 2; four-bar:
    1 + 2), noise x 2 drawn by the plant, the R scales found at 2 (within 15 %: 600 samples)."""
    from flexobs_core.model.mechanism import DATA_DIR
    m = str(DATA_DIR / f"{name}.yaml")
    rec = T.simulate_recording(mechanism=m, noise_scale=2.0, seed=5, settle=0.0)
    tu = T.Tuner(rec.parts[:3 * 600], {"mechanism": m})
    s = T.tune(tu, ("sigma_scale_angles", "sigma_scale_curvatures", "torque_sigma_scale"), budget=40)
    v = s.best.values
    assert s.best.meas_dim == len(tu.angle_names) + len(tu.curvature_names)
    assert 1.7 <= v["sigma_scale_angles"] <= 2.3 and 1.7 <= v["sigma_scale_curvatures"] <= 2.3, v
    assert 0.8 <= s.best.nis_mean / s.best.meas_dim <= 1.25
