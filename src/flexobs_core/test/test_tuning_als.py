"""flexobs_core.studies.tuning_als: autocovariance least squares.

The linear tests simulate a time-varying linear system with *known* process and measurement
noise (the truth the estimate is checked against) and run a textbook Kalman filter on it with a
wrong tuning, written here independently of the module (its record in the module's format is
all the module sees).  The flexobs tests use the plant's recordings (full model + sensors),
whose sensor noise is known."""
import math

import numpy as np
import pytest

from flexobs_core.studies import tuning as T
from flexobs_core.studies import tuning_als as A

DT = 0.01
#: the truth of the linear tests: Q = q_r Q_r + q_e Q_e, R = a R_a + c R_c
TRUE = {"q_model_rigid": 2.0, "q_model": 2.0, "a": 0.01, "c": 0.01}
NAMES = ("q_model", "q_model_rigid", "a", "c")


def _system(k):
    """Two damped oscillators (the first one's damping varying), coupled; the second output
    sees the first state through a time-varying weight."""
    c = 0.5 + 0.3 * math.sin(k / 80)
    F = np.array([[1, DT, 0, 0], [-0.4 * DT, 1 - c * DT, 0, 0], [0, 0, 1, DT],
                  [0.2 * DT, 0, -1.0 * DT, 1 - 0.1 * DT]])
    H = np.array([[1.0, 0, 0, 0], [0.5 * math.sin(k / 50), 0, 1.0, 0]])
    return F, H


Q_PARTS = {"q_model_rigid": np.diag([DT ** 3 / 3, DT, 0, 0]), "q_model": np.diag([0, 0, DT ** 3 / 3, DT])}
R_PARTS = {"a": np.diag([1.0, 0.0]), "c": np.diag([0.0, 1.0])}


def _kf_record(tuning, n, seed):
    """Simulate the truth (TRUE) and filter it with ``tuning``; the record in LoggingObserver's
    format."""
    rng = np.random.default_rng(seed)
    Qt = sum(TRUE[k] * Q_PARTS[k] for k in Q_PARTS)
    Rt = sum(TRUE[k] * R_PARTS[k] for k in R_PARTS)
    Qf = sum(tuning[k] * Q_PARTS[k] for k in Q_PARTS)
    Rf = sum(tuning[k] * R_PARTS[k] for k in R_PARTS)
    x, xh, P = rng.normal(size=4) * 0.1, np.zeros(4), np.eye(4) * 0.01
    w = rng.standard_normal((n, 4)) * np.sqrt(np.diag(Qt))     # both diagonal
    v = rng.standard_normal((n, 2)) * np.sqrt(np.diag(Rt))
    log = [("reset", 0.0, P.copy())]
    for k in range(1, n + 1):
        F, H = _system(k)
        x = F @ x + w[k - 1]
        y = H @ x + v[k - 1]
        xh, P = F @ xh, F @ P @ F.T + Qf
        log.append(("p", (k - 1) * DT, k * DT, F, Q_PARTS))
        S = H @ P @ H.T + Rf
        K = np.linalg.solve(S, H @ P).T
        nu = y - H @ xh
        log.append(("u", k * DT, np.arange(2), H, K, nu, S, True))
        xh = xh + K @ nu
        IK = np.eye(4) - K @ H
        P = IK @ P @ IK.T + K @ Rf @ K.T
    return log


def _als(tuning, seed, n=2000, lags=10):
    log = _kf_record(tuning, n, seed)
    ne = A.normal_equations(log, NAMES, {}, R_PARTS, lags=lags, t_min=1.0)
    theta, _ = A.solve(ne["G"], ne["h"], [1e-8] * 4, [1e3] * 4)
    return dict(zip(NAMES, theta, strict=True))


def test_als_recovers_known_noise_of_a_linear_model():
    """From a tuning 10x off (Q_r too large, Q_e too small, R_a 5x too large, R_c 5x too
    small), three ALS fits (each re-running the filter with the last estimate) on 2000
    samples: the measurement variances within 12 % of the truth, the process ones within a
    factor 2.  (Measured over seeds 0-5: a 0.96-1.05, c 0.98-1.07, q_e 0.88-1.29, q_r
    0.53-1.24 of the truth: the spread of the estimate on 2000 samples, not a bias, see the
    next test; q_r is the weakest, its oscillator measured directly, so most of its
    innovation is R's.)"""
    tuning = {"q_model_rigid": 20.0, "q_model": 0.2, "a": 0.05, "c": 0.002}
    for _ in range(3):
        tuning = _als(tuning, seed=3)
    for k in ("a", "c"):
        assert tuning[k] / TRUE[k] == pytest.approx(1.0, abs=0.12), (k, tuning)
    for k in ("q_model", "q_model_rigid"):
        assert 0.5 <= tuning[k] / TRUE[k] <= 2.0, (k, tuning)


@pytest.mark.slow
def test_als_at_the_true_tuning_is_unbiased_over_seeds():
    """With the filter at the truth, the mean of the estimates over 6 recordings is within
    a few standard errors of the truth (the least squares is linear in the data: unbiased
    when the autocovariance model is exact; a wrong Pi recursion or lag product shows here)."""
    tuning = dict(TRUE)
    est = np.array([[_als(tuning, seed=10 + s, n=2000)[k] / TRUE[k] for k in NAMES] for s in range(6)])
    mean, se = est.mean(axis=0), est.std(axis=0, ddof=1) / math.sqrt(len(est))
    assert np.all(np.abs(mean - 1.0) <= 3.5 * se + 0.02), (mean, se)
    # R is well determined on every single recording
    assert np.all(np.abs(est[:, 2:] - 1.0) < 0.15), est


def test_lags_separate_q_from_r():
    """At lag 0 alone, a time-invariant scalar filter's innovation variance is one number: Q
    and R are not separable (the normal equations are singular up to rounding); with lags they
    are (Odelson et al. 2006: the reason for the autocovariances)."""
    rng = np.random.default_rng(0)
    a, q, r, qf, rf = 0.95, 0.3, 1.0, 3.0, 0.2
    x, xh, P = 0.0, 0.0, 1.0
    log = [("reset", 0.0, np.array([[1.0]]))]
    for k in range(1, 3001):
        x = a * x + rng.normal() * math.sqrt(q)
        y = x + rng.normal() * math.sqrt(r)
        xh, P = a * xh, a * a * P + qf
        log.append(("p", k - 1.0, float(k), np.array([[a]]), {"q": np.array([[1.0]])}))
        S = P + rf
        K = P / S
        log.append(("u", float(k), np.arange(1), np.array([[1.0]]), np.array([[K]]), np.array([y - xh]),
                    np.array([[S]]), True))
        xh, P = xh + K * (y - xh), (1 - K) ** 2 * P + K * K * rf
    g0 = A.normal_equations(log, ["q", "r"], {}, {"r": np.array([[1.0]])}, lags=0, t_min=100)["G"]
    d = np.sqrt(np.diag(g0))
    assert np.linalg.cond(g0 / np.outer(d, d)) > 1e6
    ne = A.normal_equations(log, ["q", "r"], {}, {"r": np.array([[1.0]])}, lags=5, t_min=100)
    th, _ = A.solve(ne["G"], ne["h"], [0, 0], [100, 100])
    assert th[0] / q == pytest.approx(1.0, abs=0.35) and th[1] / r == pytest.approx(1.0, abs=0.15)


def test_model_error_parts_are_the_observers():
    """Q_e, Q_r as observer.py adds q_model / q_model_rigid (diag dt^3/3 on p, dt on p_dot)."""
    Qe, Qr = A.model_error_parts(r=5, n_q=2, dt=2e-3)
    assert np.allclose(np.diag(Qe), [0, 0, 8e-9 / 3, 8e-9 / 3, 8e-9 / 3, 0, 0, 2e-3, 2e-3, 2e-3])
    assert np.allclose(np.diag(Qr), [8e-9 / 3] * 2 + [0] * 3 + [2e-3] * 2 + [0] * 3)
    assert np.count_nonzero(Qe - np.diag(np.diag(Qe))) == 0


@pytest.fixture(scope="module")
def tuner_x2():
    """1.2 s of the semicircle, every channel's noise x 2 (seed 3), as test_tuning's."""
    rec = T.simulate_recording(noise_scale=2.0, seed=3, settle=0.0)
    return T.Tuner(rec.parts[:3 * 600], {}, burn_in=0.1)


def test_als_recovers_the_sensor_noise_of_a_flexobs_recording(tuner_x2):
    """The plant's noise x 2 (truth: every sigma scale 2), the shipped tuning as the start
    (NIS/m ~ 4): ALS gives the angle and curvature sigma scales within 10 % of 2 (measured
    2.06 / 1.92 on 1 s) and a consistent filter (NIS/m within 10 % of 1; measured 1.000)."""
    s = A.tune_als(tuner_x2, iterations=2)
    b = s.best.values
    assert s.start.nis_mean / s.start.meas_dim > 2.5
    for k in ("sigma_scale_angles", "sigma_scale_curvatures"):
        assert b[k] == pytest.approx(2.0, rel=0.10), b
    assert s.best.nis_mean / s.best.meas_dim == pytest.approx(1.0, abs=0.10)
    assert s.criterion == "als" and len(s.als["fits"]) == 2 and s.als["passes"] == 5
    f = s.als["fits"][-1]
    assert f["updates"] > 500 and f["scalars"] > 10 * 36 * 500
    # the fit explains the products better than theta = 0 does
    assert f["residual_per_scalar"] < f["residual_at_zero"]


def test_logged_run_is_the_filters_own(tuner_x2):
    """The record is of the run the tuner evaluates: as many accepted updates as the core
    reports after its initialisation, each with its innovation and S (same filter, numpy
    backend: NIS equal to the compiled backend's within 1e-6 relative)."""
    v = tuner_x2.start
    log = A.logged_run(tuner_x2, v)
    ups = [e for e in log if e[0] == "u" and e[7]]
    ev = tuner_x2.evaluate(v, keep=True)
    nis = ev.nis[np.isfinite(ev.nis)]
    assert len(ups) == nis.size
    mine = np.array([float(u[5] @ np.linalg.solve(u[6], u[5])) for u in ups])
    assert np.allclose(mine, nis, rtol=1e-6, atol=1e-9)
    assert log[0][0] == "reset" and all(e[0] in ("p", "u") for e in log[1:])


def test_errors_are_named(tuner_x2):
    with pytest.raises(T.TuningError, match="distinct names"):
        A.tune_als(tuner_x2, params=("q_model", "bogus"))
    with pytest.raises(T.TuningError, match="iterations"):
        A.tune_als(tuner_x2, iterations=0)
    with pytest.raises(A.ALSError, match="no reset"):
        A.normal_equations([("p", 0, 1, np.eye(2), {})], ["q_model"], {}, {})


def test_logged_q_parts_are_the_observers(tuner_x2):
    """One prediction of the logging observer: its Q_d = q_model Q_e + q_model_rigid Q_r +
    torque_scale^2 Q_T (the record's unit parts) to rounding, with Q_T the observer's own
    torque_noise(dt, M~^-1 F~) at the interval's start state divided by the scale^2 (computed
    here from the observer's methods, not from the record)."""
    v = {**tuner_x2.start, "q_model": 3e-6, "q_model_rigid": 5e-5, "torque_sigma_scale": 0.7}
    o = tuner_x2.observer(v, cls=A.LoggingObserver, backend="python")
    o.als_tau2 = 0.49
    o.reset(0.0, tuner_x2.parts[0][3])
    tau = np.asarray(next(p[3] for p in tuner_x2.parts if p[0] == "torques"), float)
    MF = o._linear(o.ekf.x, tau)[1]
    QT = o.torque_noise(2e-3, MF)
    o.predict(2e-3, tau)
    kind, t0, t1, Phi, parts = o.als_log[-1]
    assert (kind, t0, t1) == ("p", 0.0, 2e-3) and Phi.shape == (o.nz, o.nz)
    assert np.allclose(parts["torque_sigma_scale"] * 0.49, QT, rtol=1e-9, atol=1e-12 * np.abs(QT).max())
    Q = 3e-6 * parts["q_model"] + 5e-5 * parts["q_model_rigid"] + 0.49 * parts["torque_sigma_scale"]
    assert np.allclose(Q, o.ekf.Q, rtol=1e-12, atol=1e-15 * np.abs(o.ekf.Q).max())
