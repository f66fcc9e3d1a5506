"""Tests of flexobs_core.estimation.kalman (EKF core, paper eqs. 10-15, multirate sec. 4.2)."""

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from flexobs_core.estimation.discretisation import (
    numerical_jacobian,
    rk4_affine,
    rk4_step_transition,
    rk4_transition_matrix,
)
from flexobs_core.estimation.kalman import (
    REJECTED_GATED,
    REJECTED_NONFINITE,
    ExtendedKalmanFilter,
    FilterDivergedError,
    chi2_gate,
)
from flexobs_core.estimation.linear_kalman import LinearKalmanFilter

# ---------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------


def two_mass_oscillator():
    """Damped 2-mass chain: ground -k1,c1- m1 -k2,c2- m2; forces u on m1, m2.

    State (x1, x2, v1, v2); returns continuous-time (A, B).
    """
    m1, m2 = 1.3, 0.7
    k1, k2 = 400.0, 250.0
    c1, c2 = 0.8, 0.5
    M = np.diag([m1, m2])
    K = np.array([[k1 + k2, -k2], [-k2, k2]])
    C = np.array([[c1 + c2, -c2], [-c2, c2]])
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Minv @ K, -Minv @ C]])
    B = np.vstack([np.zeros((2, 2)), Minv])
    return A, B


def random_spd(rng, n, scale=1.0, floor=1e-3):
    L = rng.standard_normal((n, n))
    return scale * (L @ L.T / n + floor * np.eye(n))


def rk4_reference(f, x, u, h, n):
    """Independent textbook RK4 (kept separate from discretisation.rk4_integrate)."""
    x = np.array(x, dtype=float)
    for _ in range(n):
        a = f(x, u)
        b = f(x + h / 2 * a, u)
        c = f(x + h / 2 * b, u)
        d = f(x + h * c, u)
        x = x + h / 6 * (a + 2 * b + 2 * c + d)
    return x


G_OVER_L = 9.81 / 0.5
DAMP = 0.3


def pendulum(x, u):
    th, om = x
    return np.array([om, -G_OVER_L * math.sin(th) - DAMP * om + (0.0 if u is None else u)])


def pendulum_jac(x, u):
    th, _ = x
    return np.array([[0.0, 1.0], [-G_OVER_L * math.cos(th), -DAMP]])


def h_angle(x):
    return x[:1].copy()


def H_angle(x):
    return np.array([[1.0, 0.0]])


# ---------------------------------------------------------------------------
# RK4 transition (eq. 12 discretised as the integrator does)
# ---------------------------------------------------------------------------


def test_rk4_affine_equals_rk4_of_the_affine_system():
    """rk4_affine (the Observer's frozen eq. 9 with its input term) against the textbook RK4
    of x' = A x + b: the same steps, round-off apart (|x| ~ 1: bound 1e-13)."""
    A, _ = two_mass_oscillator()
    b = np.array([0.0, 0.0, 3.0, -1.5])
    x0 = np.array([0.1, -0.2, 0.3, 0.05])
    f = lambda x, u: A @ x + b  # noqa: E731
    want = rk4_reference(f, x0, None, 1e-4, 20)
    got = rk4_affine(A, b, x0, 1e-4, 20)
    assert np.max(np.abs(got - want)) < 1e-13
    assert np.max(np.abs(got - x0)) > 1e-4          # it moved


def test_rk4_transition_equals_rk4_on_identity_columns():
    A, _ = two_mass_oscillator()
    h, n = 1e-4, 20
    f = lambda x, u: A @ x  # noqa: E731
    cols = [rk4_reference(f, e, None, h, n) for e in np.eye(4)]
    Phi_ref = np.column_stack(cols)
    Phi = rk4_transition_matrix(A, h, n)
    assert np.max(np.abs(Phi - Phi_ref)) < 1e-13
    # and it is not the exact exponential: RK4 has an O(h^5) local error
    big = rk4_step_transition(A, 0.02)
    from scipy.linalg import expm

    assert np.max(np.abs(big - expm(0.02 * A))) > 1e-8


# ---------------------------------------------------------------------------
# EKF == independent linear KF on a linear model
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("lkf_form", ["standard", "joseph"])
def test_ekf_matches_linear_kf_step_for_step(lkf_form):
    rng = np.random.default_rng(1)
    A, B = two_mass_oscillator()
    dt, n = 2e-3, 20
    h = dt / n
    Qc = random_spd(rng, 4, scale=0.5)
    R = random_spd(rng, 2, scale=1e-4)
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.3]])
    f = lambda x, u: A @ x + B @ u  # noqa: E731

    # discrete model built independently: RK4 on identity columns (u = 0) and on
    # unit inputs from x = 0 (linearity of RK4 on a linear ODE)
    f0 = lambda x, u: A @ x  # noqa: E731
    F = np.column_stack([rk4_reference(f0, e, None, h, n) for e in np.eye(4)])
    Bd = np.column_stack(
        [rk4_reference(f, np.zeros(4), e, h, n) for e in np.eye(2)]
    )

    x0 = np.array([0.01, -0.02, 0.1, 0.0])
    P0 = random_spd(rng, 4, scale=1e-3)
    ekf = ExtendedKalmanFilter(4, 2, x0=x0, P0=P0, Q=Qc, R=R)
    lkf = LinearKalmanFilter(4, 2, 2)
    lkf.x, lkf.P, lkf.R, lkf.H = x0.copy(), P0.copy(), R.copy(), H.copy()

    x_true = np.array([0.0, 0.0, 0.0, 0.0])
    worst_x = worst_p = 0.0
    for _ in range(400):
        u = rng.standard_normal(2)
        x_true = rk4_reference(f, x_true, u, h, n)
        z = H @ x_true + rng.multivariate_normal(np.zeros(2), R)
        ekf.predict(f, u, dt, n, jac=lambda x, u: A)
        lkf.predict(u=u, F=F, Q=Qc * dt, B=Bd)
        worst_x = max(worst_x, np.max(np.abs(ekf.x - lkf.x)))
        worst_p = max(worst_p, np.max(np.abs(ekf.P - lkf.P)) / np.max(np.abs(lkf.P)))
        res = ekf.update(z, lambda x: H @ x, lambda x: H)
        lkf.update(z, form=lkf_form)
        assert res.accepted
        assert np.allclose(ekf.y, lkf.y, rtol=0, atol=1e-12)
        worst_x = max(worst_x, np.max(np.abs(ekf.x - lkf.x)))
        worst_p = max(worst_p, np.max(np.abs(ekf.P - lkf.P)) / np.max(np.abs(lkf.P)))
    assert worst_x < 1e-10
    assert worst_p < 1e-10
    assert ekf.n_predict == 400 and ekf.n_update == 400
    # the run is not trivial: the corrections shrink P substantially
    assert np.trace(H @ ekf.P @ H.T) < 0.5 * np.trace(H @ ekf.P_prior @ H.T)


def test_ekf_numerical_jacobian_matches_linear_kf_loosely():
    """Same comparison with A from central differences instead of jac."""
    rng = np.random.default_rng(2)
    A, B = two_mass_oscillator()
    dt, n = 2e-3, 20
    Qc = random_spd(rng, 4, scale=0.5)
    R = random_spd(rng, 2, scale=1e-4)
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    f = lambda x, u: A @ x + B @ u  # noqa: E731
    a = ExtendedKalmanFilter(4, 2, Q=Qc, R=R)
    b = ExtendedKalmanFilter(4, 2, Q=Qc, R=R)
    for _ in range(100):
        u = rng.standard_normal(2)
        z = rng.standard_normal(2) * 0.01
        a.predict(f, u, dt, n, jac=lambda x, u: A)
        b.predict(f, u, dt, n)
        a.update(z, lambda x: H @ x, lambda x: H)
        b.update(z, lambda x: H @ x, lambda x: H)
    assert np.max(np.abs(a.A - b.A)) < 1e-6 * np.max(np.abs(A))
    assert np.max(np.abs(a.x - b.x)) < 1e-8
    assert np.max(np.abs(a.P - b.P)) < 1e-8 * np.max(np.abs(a.P))


def test_predict_linear_matches_linear_kf():
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    Bm = rng.standard_normal((3, 1))
    Qd = random_spd(rng, 3, 1e-3)
    H = rng.standard_normal((2, 3))
    R = random_spd(rng, 2, 1e-2)
    ekf = ExtendedKalmanFilter(3, 2, q_mode="discrete", Q=Qd, R=R)
    lkf = LinearKalmanFilter(3, 2, 1)
    lkf.Q, lkf.R, lkf.H, lkf.F, lkf.B = Qd, R, H, F, Bm
    for _ in range(200):
        u = rng.standard_normal(1)
        z = rng.standard_normal(2)
        ekf.predict_linear(F, Bm, u)
        lkf.predict(u=u)
        ekf.update(z, lambda x: H @ x, lambda x: H)
        lkf.update(z)
        assert np.max(np.abs(ekf.x - lkf.x)) < 1e-10
        assert np.max(np.abs(ekf.P - lkf.P)) < 1e-10


# ---------------------------------------------------------------------------
# Q convention
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("q_mode", "expected"), [("continuous", 1.0 + 2.0 * 0.5), ("substep", 2.0),
                             ("discrete", 3.0)]
)
def test_q_convention_random_walk(q_mode, expected):
    kf = ExtendedKalmanFilter(1, 1, q_mode=q_mode, P0=[[1.0]], Q=[[2.0]])
    zero = lambda x, u: np.zeros(1)  # noqa: E731
    kf.predict(zero, None, 0.5, 5)
    assert kf.P[0, 0] == pytest.approx(expected, rel=1e-14)


def test_q_substep_mode_propagates_noise_through_dynamics():
    a, q, dt, n = -3.0, 2.0, 0.4, 8
    h = dt / n
    kf_c = ExtendedKalmanFilter(1, 1, q_mode="continuous", P0=[[1.0]], Q=[[q]])
    kf_s = ExtendedKalmanFilter(1, 1, q_mode="substep", P0=[[1.0]], Q=[[q]])
    f = lambda x, u: a * x  # noqa: E731
    kf_c.predict(f, None, dt, n, jac=lambda x, u: np.array([[a]]))
    kf_s.predict(f, None, dt, n, jac=lambda x, u: np.array([[a]]))
    ph = float(rk4_step_transition(np.array([[a]]), h)[0, 0])
    assert kf_c.P[0, 0] == pytest.approx(ph ** (2 * n) + q * dt, rel=1e-13)
    exp_s = ph ** (2 * n) + sum(q * h * ph ** (2 * i) for i in range(n))
    assert kf_s.P[0, 0] == pytest.approx(exp_s, rel=1e-13)
    assert kf_s.P[0, 0] < kf_c.P[0, 0]  # decaying dynamics shrink early noise


# ---------------------------------------------------------------------------
# numerical Jacobian (eq. 12 without an analytic A)
# ---------------------------------------------------------------------------


def test_numerical_jacobian_matches_analytic_pendulum():
    rng = np.random.default_rng(4)
    pts = [rng.uniform(-4, 4, size=2) for _ in range(20)]
    pts += [np.array([6 * math.pi, -35.0]), np.array([1e-9, 0.0])]
    for x in pts:
        u = float(rng.standard_normal())
        J = numerical_jacobian(pendulum, x, u)
        assert J.shape == (2, 2)
        assert np.max(np.abs(J - pendulum_jac(x, u))) < 1e-6


def test_numerical_jacobian_nonsquare_and_does_not_touch_x():
    def g(x, u):
        return np.array([x[0] * x[1], math.exp(x[2]), x[0] ** 3 - u * x[2]])

    x = np.array([0.3, -1.2, 0.7])
    x_copy = x.copy()
    J = numerical_jacobian(g, x, 2.0)
    Jref = np.array(
        [[x[1], x[0], 0.0], [0.0, 0.0, math.exp(x[2])], [3 * x[0] ** 2, 0.0, -2.0]]
    )
    assert np.array_equal(x, x_copy)
    assert np.max(np.abs(J - Jref)) < 1e-8


# ---------------------------------------------------------------------------
# nonlinear tracking
# ---------------------------------------------------------------------------


def test_pendulum_tracking_converges_and_is_consistent():
    rng = np.random.default_rng(5)
    sigma = 0.02  # rad
    q = 0.05  # (rad/s^2)^2 / Hz: white angular-acceleration density
    dt, n = 0.01, 10
    h = dt / n
    x_true = np.array([1.2, 0.0])
    ekf = ExtendedKalmanFilter(
        2,
        1,
        x0=[0.8, 1.0],  # wrong initial guess
        P0=np.diag([0.5**2, 1.0**2]),
        Q=np.diag([0.0, q]),  # PSD Q is allowed
        R=[[sigma**2]],
    )
    errs, vel_errs, nis, nees = [], [], [], []
    for k in range(600):
        for _ in range(n):  # truth: RK4 + white acceleration noise
            x_true = rk4_reference(pendulum, x_true, None, h, 1)
            x_true[1] += math.sqrt(q * h) * rng.standard_normal()
        z = np.array([x_true[0] + sigma * rng.standard_normal()])
        ekf.predict(pendulum, None, dt, n, jac=pendulum_jac)
        res = ekf.update(z, h_angle, H_angle)
        assert res.accepted
        if k >= 100:
            e = ekf.x - x_true
            errs.append(e[0])
            vel_errs.append(e[1])
            nis.append(res.nis)
            nees.append(float(e @ np.linalg.solve(ekf.P, e)))
    rms = math.sqrt(np.mean(np.square(errs)))
    assert rms < sigma
    assert rms < 0.6 * sigma  # filtering actually helps (~0.35 sigma)
    assert math.sqrt(np.mean(np.square(vel_errs))) < 0.2
    assert 0.5 < np.mean(nis) < 2.0
    assert 0.5 * 2 < np.mean(nees) < 2.0 * 2


def test_pendulum_tracking_numerical_jacobian():
    rng = np.random.default_rng(6)
    sigma = 0.02
    x_true = np.array([0.5, 0.0])
    ekf = ExtendedKalmanFilter(
        2, 1, x0=[0.0, 0.0], P0=np.eye(2), Q=np.diag([0.0, 1e-4]), R=[[sigma**2]]
    )
    errs = []
    for k in range(400):
        x_true = rk4_reference(pendulum, x_true, None, 1e-3, 10)
        z = np.array([x_true[0] + sigma * rng.standard_normal()])
        ekf.predict(pendulum, None, 0.01, 10)
        ekf.update(z, h_angle, H_angle)
        if k >= 100:
            errs.append(ekf.x[0] - x_true[0])
    assert math.sqrt(np.mean(np.square(errs))) < sigma


# ---------------------------------------------------------------------------
# Joseph form robustness
# ---------------------------------------------------------------------------


def _ill_conditioned_case():
    """4-state oscillator, 2 of 4 states measured with a tiny R."""
    A, _ = two_mass_oscillator()
    F = rk4_transition_matrix(A, 1e-4, 20)
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    R = np.diag([1e-14, 4e-14])
    return A, F, H, R


def _correlation(P):
    d = np.sqrt(np.diag(P))
    return P / np.outer(d, d)


def test_joseph_form_keeps_P_symmetric_pd_with_tiny_R():
    """The covariance promise (kalman module docstring) in the hardest case we know.

    Checked every step: P exactly symmetric, positive variances, Cholesky succeeds, no
    repair was needed (the Joseph form alone keeps it), and the correlation matrix's
    smallest eigenvalue stays far from 0.  What is *not* asserted: the smallest
    eigenvalue of P itself.  Its variances span 1e-15..1e6, so eigvalsh returns it with
    an absolute error ~n eps max|P| ~ 1e-9: measured -3.1e-10 with OpenBLAS' Haswell
    kernels, +1e-14 with Sandybridge, on the same P.  It is only bounded by that error.
    """
    rng = np.random.default_rng(7)
    A, F, H, R = _ill_conditioned_case()
    Qc = np.diag([0.0, 0.0, 1e-8, 1e-8])
    P0 = np.diag([1e4, 1e4, 1e6, 1e6])
    ekf = ExtendedKalmanFilter(4, 2, P0=P0, Q=Qc, R=R)
    f = lambda x, u: A @ x  # noqa: E731
    jac = lambda x, u: A  # noqa: E731
    hz = lambda x: H @ x  # noqa: E731
    Hj = lambda x: H  # noqa: E731
    min_corr_eig, min_rel_eig = np.inf, np.inf
    eps = np.finfo(float).eps
    for k in range(10_000):
        ekf.predict(f, None, 2e-3, 1, jac=jac)
        z = H @ ekf.x + rng.standard_normal(2) * np.sqrt(np.diag(R))
        assert ekf.update(z, hz, Hj).accepted
        P = ekf.P
        assert np.array_equal(P, P.T)
        assert np.all(np.diag(P) > 0.0)
        np.linalg.cholesky(P)  # raises if not PD in floating point
        if k % 10 == 0 or k > 9990:
            min_corr_eig = min(min_corr_eig, np.linalg.eigvalsh(_correlation(P))[0])
            w = np.linalg.eigvalsh(P)
            min_rel_eig = min(min_rel_eig, w[0] / w[-1])
    assert ekf.n_cov_repaired == 0
    # measured 0.197 on both kernels: the correlation matrix is well conditioned
    assert min_corr_eig > 0.05
    # eigvalsh's own error bound (n eps, with a factor 10 of slack), not a sign test
    assert min_rel_eig > -10 * 4 * eps
    assert np.all(np.isfinite(ekf.P))
    # the hard part: the measured variances fall ~17 orders of magnitude below
    # P0 (catastrophic cancellation in P - K S K^T), and stay at the R level
    assert ekf.P[0, 0] < 1e-13 and ekf.P[1, 1] < 1e-13
    assert ekf.P_prior[0, 0] > ekf.P[0, 0]


def test_covariance_promise_repairs_an_indefinite_P_and_counts_it():
    """A committed P that fails Cholesky is repaired (correlation floor) and counted;
    the small variances survive the repair (a floor on P's own eigenvalues would lift
    them to ~1e-10 * 1e6)."""
    from flexobs_core.estimation.covariance import CORR_EIG_FLOOR, is_cholesky_pd, repair_covariance

    ekf = ExtendedKalmanFilter(3, 1)
    d = np.array([1e-12, 1.0, 1e6])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0 + 1e-6], [0.0, 1.0 + 1e-6, 1.0]])
    P = C * np.outer(np.sqrt(d), np.sqrt(d))  # indefinite: |corr(2, 3)| > 1
    assert not is_cholesky_pd(P)
    ekf.commit_prediction(np.zeros(3), P, np.eye(3))
    assert ekf.n_cov_repaired == 1
    Pr = ekf.P
    assert np.array_equal(Pr, Pr.T) and is_cholesky_pd(Pr)
    assert np.linalg.eigvalsh(_correlation(Pr))[0] >= 0.5 * CORR_EIG_FLOOR
    # variances kept to their scale (the floor only adds, by ~ the violation)
    assert np.all(np.diag(Pr) >= d * (1 - 1e-9))
    assert np.all(np.diag(Pr) <= d * (1 + 1e-5))
    # a healthy P is committed untouched, bit for bit
    ok = np.diag(d)
    ekf.commit_prediction(np.zeros(3), ok, np.eye(3))
    assert ekf.n_cov_repaired == 1 and np.array_equal(ekf.P, ok)
    # a negative variance can never leave the filter
    bad = np.diag([1.0, -1e-3, 2.0])
    ekf.record_correction(np.zeros(1), np.eye(1), np.ones(1), 0.0, np.zeros((3, 1)),
                          np.zeros(3), bad)
    assert ekf.n_cov_repaired == 2
    assert np.all(np.diag(ekf.P) > 0.0) and is_cholesky_pd(ekf.P)
    # the repair is the same function the filter uses
    assert np.array_equal(repair_covariance(bad), ekf.P)


def test_standard_form_is_fragile_in_the_same_case():
    """Shows the Joseph test above is discriminating: P - KHP loses symmetry."""
    rng = np.random.default_rng(7)
    A, F, H, R = _ill_conditioned_case()
    lkf = LinearKalmanFilter(4, 2)
    lkf.P = np.diag([1e4, 1e4, 1e6, 1e6])
    lkf.Q = np.diag([0.0, 0.0, 1e-8, 1e-8]) * 2e-3
    lkf.R, lkf.H, lkf.F = R, H, F
    bad = False
    for _ in range(10_000):
        lkf.predict()
        z = H @ lkf.x + rng.standard_normal(2) * np.sqrt(np.diag(R))
        lkf.update(z, form="standard")
        P = lkf.P
        asym = np.max(np.abs(P - P.T)) / np.max(np.abs(P))
        if not np.all(np.isfinite(P)) or asym > 1e-6 or np.linalg.eigvalsh(
            0.5 * (P + P.T)
        )[0] <= 0:
            bad = True
            break
    assert bad


# ---------------------------------------------------------------------------
# bad input never poisons x or P
# ---------------------------------------------------------------------------


def _simple_filter(**kw):
    kf = ExtendedKalmanFilter(2, 1, x0=[0.1, 0.0], P0=np.diag([0.01, 0.04]),
                              Q=np.diag([0.0, 1e-3]), R=[[1e-4]], **kw)
    return kf


def test_wrong_shapes_raise_value_error_naming_argument():
    kf = _simple_filter()
    with pytest.raises(ValueError, match=r"z must have shape \(1,\)"):
        kf.update(np.zeros(2), h_angle, H_angle)
    with pytest.raises(ValueError, match=r"h\(x\) must have shape \(1,\)"):
        kf.update([0.1], lambda x: x, H_angle)
    with pytest.raises(ValueError, match=r"H_jac\(x\) must have shape \(1, 2\)"):
        kf.update([0.1], h_angle, lambda x: np.eye(2))
    with pytest.raises(ValueError, match=r"R must have shape \(1, 1\)"):
        kf.update([0.1], h_angle, H_angle, R=np.eye(2))
    with pytest.raises(ValueError, match=r"jac\(x, u\) must have shape \(2, 2\)"):
        kf.predict(pendulum, None, 0.01, 2, jac=lambda x, u: np.eye(3))
    with pytest.raises(ValueError, match=r"f\(x, u\) must return shape \(2,\)"):
        kf.predict(lambda x, u: np.zeros(3), None, 0.01, 2, jac=pendulum_jac)
    with pytest.raises(ValueError, match=r"f\(x, u\) must return shape \(2,\)"):
        kf.predict(lambda x, u: np.zeros(3), None, 0.01, 2)
    with pytest.raises(ValueError, match=r"x must have shape \(2,\)"):
        kf.x = np.zeros(3)
    with pytest.raises(ValueError, match=r"P must have shape \(2, 2\)"):
        kf.P = np.eye(3)
    with pytest.raises(ValueError, match=r"Q must have shape \(2, 2\)"):
        kf.Q = np.eye(1)
    with pytest.raises(ValueError, match=r"F must have shape \(2, 2\)"):
        kf.predict_linear(np.eye(3), dt=0.1)
    with pytest.raises(ValueError, match="n_substeps"):
        kf.predict(pendulum, None, 0.01, 0)
    with pytest.raises(ValueError, match="dt"):
        kf.predict(pendulum, None, -0.01, 2)
    with pytest.raises(ValueError, match="dt"):
        kf.predict(pendulum, None, float("nan"), 2)
    with pytest.raises(ValueError, match="dim_x"):
        ExtendedKalmanFilter(0, 1)
    with pytest.raises(ValueError, match="q_mode"):
        ExtendedKalmanFilter(2, 1, q_mode="per_second")
    # nothing was committed by any of the failed calls
    assert np.array_equal(kf.x, [0.1, 0.0])
    assert np.array_equal(kf.P, np.diag([0.01, 0.04]))
    assert kf.n_predict == 0 and kf.n_update == 0


def test_column_vector_z_is_accepted():
    kf = _simple_filter()
    assert kf.update(np.array([[0.12]]), h_angle, H_angle).accepted


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_measurement_rejected_and_counted(bad):
    kf = _simple_filter()
    x0, P0 = kf.x.copy(), kf.P.copy()
    res = kf.update([bad], h_angle, H_angle)
    assert not res and res.reason == REJECTED_NONFINITE
    assert kf.n_rejected_nan == 1 and kf.n_update == 0
    assert np.array_equal(kf.x, x0) and np.array_equal(kf.P, P0)
    assert kf.update([0.12], h_angle, H_angle).accepted
    assert kf.n_update == 1


def test_gating_rejects_outlier_only_when_on():
    sigma = 0.01
    for gate in (chi2_gate(1, 0.9999), None):
        kf = _simple_filter(gate_threshold=gate)
        x0, P0 = kf.x.copy(), kf.P.copy()
        sd = math.sqrt(kf.P[0, 0] + sigma**2)
        res = kf.update([x0[0] + 100 * sd], h_angle, H_angle)
        assert res.nis == pytest.approx(100.0**2, rel=1e-12)
        if gate is None:
            assert res.accepted and kf.n_rejected_gated == 0
            assert kf.x[0] > x0[0] + 50 * sd
        else:
            assert not res.accepted and res.reason == REJECTED_GATED
            assert kf.n_rejected_gated == 1 and kf.n_update == 0
            assert np.array_equal(kf.x, x0) and np.array_equal(kf.P, P0)
            # an ordinary 1-sigma measurement passes the gate
            assert kf.update([x0[0] + sd], h_angle, H_angle).accepted


def test_chi2_gate_values():
    assert chi2_gate(1, 0.95) == pytest.approx(3.841458820694124, rel=1e-9)
    assert chi2_gate(6, 0.99) == pytest.approx(16.811893829770927, rel=1e-9)
    with pytest.raises(ValueError):
        chi2_gate(0, 0.9)
    with pytest.raises(ValueError):
        chi2_gate(2, 1.0)


def test_non_spd_covariances_rejected():
    kf = _simple_filter()
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        kf.R = [[-1e-4]]
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        kf.update([0.1], h_angle, H_angle, R=[[0.0]])
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        ExtendedKalmanFilter(2, 2, R=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="P must be symmetric"):
        kf.P = [[1.0, 0.5], [0.0, 1.0]]
    with pytest.raises(ValueError, match="P must be symmetric positive definite"):
        kf.P = [[1.0, 0.0], [0.0, 0.0]]  # PSD is not enough for P
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        kf.Q = [[1.0, 0.0], [0.0, -1e-3]]
    with pytest.raises(ValueError, match="Q must be finite"):
        kf.Q = [[np.nan, 0.0], [0.0, 1.0]]
    with pytest.raises(ValueError, match="x must be finite"):
        kf.x = [np.nan, 0.0]
    kf.Q = np.zeros((2, 2))  # zero process noise is a valid PSD Q
    kf.Q = [[1.0, 1.0], [1.0, 1.0]]  # singular PSD too
    assert np.array_equal(kf.R, [[1e-4]]) and np.array_equal(kf.x, [0.1, 0.0])


def test_divergence_raises_and_keeps_last_finite_state():
    kf = _simple_filter()
    x0, P0 = kf.x.copy(), kf.P.copy()
    boom = lambda x, u: 1e300 * np.exp(np.abs(x) * 1e3)  # noqa: E731
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.raises(FilterDivergedError):
            kf.predict(boom, None, 1.0, 4, jac=lambda x, u: np.zeros((2, 2)))
    assert kf.diverged
    assert np.array_equal(kf.x, x0) and np.array_equal(kf.P, P0)
    with pytest.raises(FilterDivergedError):
        kf.predict(pendulum, None, 0.01, 2, jac=pendulum_jac)
    with pytest.raises(FilterDivergedError):
        kf.update([0.1], h_angle, H_angle)
    kf.reset([0.2, 0.0], np.eye(2))
    assert not kf.diverged and kf.n_predict == 0
    kf.predict(pendulum, None, 0.01, 2, jac=pendulum_jac)
    assert kf.n_predict == 1


def test_covariance_divergence_detected():
    kf = _simple_filter()
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.raises(FilterDivergedError, match="covariance"):
            kf.predict(lambda x, u: np.zeros(2), None, 1.0, 1,
                       jac=lambda x, u: np.full((2, 2), 1e200))


def test_dt_zero_is_noop_and_reset_validates():
    kf = _simple_filter()
    kf.predict(pendulum, None, 0.0, 5)
    assert kf.n_predict == 0
    with pytest.raises(ValueError, match="P0"):
        kf.reset([0.0, 0.0], -np.eye(2))
    with pytest.raises(ValueError, match="x0"):
        kf.reset([0.0], np.eye(2))


def test_log_likelihood_and_innovation_diagnostics():
    kf = _simple_filter()
    P0 = kf.P.copy()
    res = kf.update([0.13], h_angle, H_angle)
    S = P0[0, 0] + 1e-4
    assert kf.S[0, 0] == pytest.approx(S, rel=1e-14)
    assert kf.y[0] == pytest.approx(0.03, rel=1e-12)
    assert res.nis == pytest.approx(0.03**2 / S, rel=1e-12)
    assert kf.log_likelihood == pytest.approx(
        multivariate_normal(mean=[0.0], cov=[[S]]).logpdf([0.03]), rel=1e-12
    )
    assert kf.K[0, 0] == pytest.approx(P0[0, 0] / S, rel=1e-12)


def test_residual_function_wraps_angles():
    kf = ExtendedKalmanFilter(1, 1, x0=[math.pi - 0.01], P0=[[0.1]], R=[[0.01]])

    def wrap(z, hx):
        return (z - hx + math.pi) % (2 * math.pi) - math.pi

    kf.update([-math.pi + 0.01], lambda x: x.copy(), lambda x: np.eye(1),
              residual=wrap)
    assert kf.y[0] == pytest.approx(0.02, abs=1e-12)


def test_custom_integrator_hook():
    A, _ = two_mass_oscillator()
    f = lambda x, u: A @ x  # noqa: E731
    a = ExtendedKalmanFilter(4, 1, x0=[0.01, 0, 0, 0])
    b = ExtendedKalmanFilter(4, 1, x0=[0.01, 0, 0, 0])
    a.predict(f, None, 2e-3, 20, jac=lambda x, u: A)
    b.predict(f, None, 2e-3, 20, jac=lambda x, u: A,
              integrator=lambda x, u, h, n: rk4_reference(f, x, u, h, n))
    assert np.max(np.abs(a.x - b.x)) < 1e-15
    assert np.array_equal(a.P, b.P)


def test_nis_and_log_likelihood_multivariate():
    rng = np.random.default_rng(8)
    P0 = random_spd(rng, 3, 1.0)
    R = random_spd(rng, 2, 0.5)
    H = rng.standard_normal((2, 3))
    kf = ExtendedKalmanFilter(3, 2, P0=P0, R=R)
    z = rng.standard_normal(2)
    res = kf.update(z, lambda x: H @ x, lambda x: H)
    S = H @ P0 @ H.T + R
    assert np.allclose(kf.S, S, rtol=1e-13, atol=0)
    assert res.nis == pytest.approx(float(z @ np.linalg.inv(S) @ z), rel=1e-12)
    assert kf.log_likelihood == pytest.approx(
        multivariate_normal(mean=np.zeros(2), cov=S).logpdf(z), rel=1e-12
    )
    assert np.allclose(kf.K, P0 @ H.T @ np.linalg.inv(S), rtol=1e-12, atol=1e-14)
