"""Issue #21: geometric (centrifugal) stiffness in the reduced model and its EKF.

K~_G(q, q_dot) = H^T K_bar_G H (reduced_geometric, eqs. R1-R2) against: the full model's own
K_bar projected by H (no reduction code in it), the full model's axial forces, finite
differences of the EKF's dynamics, and the independent references of
``test_geometric_stiffness.py`` (the co-rotational geometrically exact beam, the Ritz
eigenproblem; loaded from that file, no flexobs code in them).
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from flexobs_core.estimation.kalman import FilterDivergedError
from flexobs_core.estimation.observer import Observer, ObserverConfig
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import DATA_DIR
from flexobs_core.reduction.reduced_geometric import simulate_prescribed_reduced
from flexobs_core.reduction.reduced_model import ReducedModel
from flexobs_core.simulation.simulate import simulate_prescribed, spin_up

_spec = importlib.util.spec_from_file_location(
    "_geometric_references", Path(__file__).with_name("test_geometric_stiffness.py"))
REF = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(REF)

SPIN = str(DATA_DIR / "spin_up_beam.yaml")
SIX = str(DATA_DIR / "six_bar.yaml")


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.fixture(scope="module")
def spin_models():
    full = FullModel(SPIN)
    return (full, ReducedModel(full, backend="numba", geometric_stiffness=True),
            ReducedModel(full, backend="numpy", geometric_stiffness=True))


@pytest.mark.parametrize("mech", [SPIN, SIX])
@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_reduced_stiffness_is_the_projected_full_one(mech, backend):
    """K~(q, q_dot) = H^T K_bar(q, q_dot) H (K_bar with eq. G5's K_G) and the axial forces equal
    the full model's (the condensed static solve is exact); K~_G = 0 at rest (bit for bit);
    ``geometric_stiffness=False`` gives the q_dot-independent K~; the vector form (accel) of
    both backends agrees with the matrices."""
    full = FullModel(mech)
    red = ReducedModel(full, backend=backend, geometric_stiffness=True)
    off = ReducedModel(full, backend=backend)             # the default: off (opt-in)
    assert red.geometric_stiffness and not off.geometric_stiffness
    rng = np.random.default_rng(7)
    q = red.q_star + 0.3 * rng.standard_normal(red.n_q)
    qd = 2.0 * rng.standard_normal(red.n_q)
    N = red._geo.axial_forces(red, q, qd)
    np.testing.assert_allclose(N, full.axial_forces(q, qd), rtol=0, atol=1e-9 * np.abs(N).max())
    M, C, K, F = red.matrices(q, qd)
    Kr = red.matrices_reference(q, qd)[2]
    assert rel(K, Kr) < 1e-9
    KG, KGr = K - red.matrices(q, 0 * qd)[2], Kr - off.matrices_reference(q, qd)[2]
    assert np.abs(KGr).max() > 1.0                   # there is something to compare
    assert rel(KG, KGr) < 1e-8
    np.testing.assert_array_equal(red.matrices(q, 0 * qd)[2], off.matrices(q, 0 * qd)[2])
    np.testing.assert_array_equal(off.matrices(q, qd)[2], off.matrices(q, 0 * qd)[2])
    p = np.r_[q, 1e-3 * rng.standard_normal(red.r - red.n_q)]
    pd = np.r_[qd, 1e-2 * rng.standard_normal(red.r - red.n_q)]
    tau = rng.standard_normal(F.shape[1])
    a = red.accel(p, pd, tau)
    assert rel(a, np.linalg.solve(M, F @ tau - C @ pd - K @ p)) < 1e-9


def _ekf_pair(red):
    """(python, numba) observers on ``red`` in a spinning, deflected state."""
    py = Observer(red, ObserverConfig(backend="python"))
    nb = Observer(red, ObserverConfig(backend="numba"))
    assert (py.backend, nb.backend) == ("python", "numba")
    rng = np.random.default_rng(2)
    for o in (py, nb):
        o.reset(0.0, red.q_star)
    z = np.zeros(2 * red.r)
    z[0], z[red.r] = 0.3, 2.5                          # spinning at 2.5 rad/s (1.3 w1)
    z[1:red.r] = 0.05 * rng.standard_normal(red.r - 1)
    z[red.r + 1:] = 0.05 * rng.standard_normal(red.r - 1)
    P = np.diag(np.full(2 * red.r, 1e-4))
    for o in (py, nb):
        o.ekf._x, o.ekf._P = z.copy(), P.copy()
    return py, nb, z


def test_ekf_jacobian_against_finite_differences(spin_models):
    """The EKF's state Jacobian A = df/dz (eq. 12) with K~_G against central differences of the
    dynamics f (relative step 1e-4: f is quadratic in q_dot, linear in p, p_dot): the q_dot
    column (analytic: C~ and the new d(K~_G p)/d q_dot) to 1e-7 of its size, the q column
    (forward differences in the Observer) to 2e-4, the p, p_dot columns to 1e-3 (1 + size).
    Without the K~_G term the q_dot column would be off by ``term`` (> 1e3 x its tolerance)."""
    _, red, _ = spin_models
    py, _, z = _ekf_pair(red)
    tau = np.array([0.3])
    A = py.jacobian(z, tau)
    Afd = np.empty_like(A)
    for c in range(z.size):
        h = 1e-4 * max(1.0, abs(z[c]))
        zp, zm = z.copy(), z.copy()
        zp[c] += h
        zm[c] -= h
        Afd[:, c] = (py.f(zp, tau) - py.f(zm, tau)) / (2 * h)
    scale = np.abs(Afd).max(axis=0)
    err = np.abs(A - Afd).max(axis=0)
    r = red.r
    assert err[r] < 1e-7 * scale[r], (err[r], scale[r])
    assert err[0] < 2e-4 * scale[0], (err[0], scale[0])
    others = np.r_[1:r, r + 1:2 * r]
    assert np.all(err[others] < 1e-3 * (1 + scale[others])), err[others]
    q, qd, p = z[:1], z[r:r + 1], z[:r]
    M = red.matrices(q, qd)[0]
    dKG = 0.5 * (red.matrices(q, qd + 1)[2] - red.matrices(q, qd - 1)[2]) @ p
    term = np.abs(np.linalg.solve(M, dKG)).max() / scale[r]
    assert term > 1e-4, term


def _first_mode_p0(red, amp=0.01):
    """The reduced model's first clamped mode at q*, tip deflection ``amp``."""
    from scipy.linalg import eigh
    M, _, K, _ = red.matrices(red.q_star, np.zeros(red.n_q))
    nq = red.n_q
    _, V = eigh(K[nq:, nq:], M[nq:, nq:])
    v = V[:, 0]
    return amp * v / np.abs(v[red.tip_p - nq]).max()


def test_reduced_constant_spin_frequency(spin_models):
    """Constant spin W: the reduced model's first in-plane bending frequency (its own response,
    1 cm first-mode deflection released under prescribed spin, 30 s, fitted) against the Ritz
    reference and the full model.  Measured (reduced vs Ritz): +0.12 / +0.50 / +1.20 / +2.24 %
    at W = 0.5 / 1 / 1.5 / 2; the full model: +0.005 ... +0.07 %.  The reduced error grows as W^2
    and is the reduction's, not K~_G's: without geometric stiffness the reduced model is off
    the full one by as much (+0.6 / +2.7 % at W = 1 / 1.5).  Asked: 1 % at W = 1 (the issue's
    bound), 2.5 % at W = 2; without K~_G the softened frequency, > 5 % low at W = 1."""
    full, red, _ = spin_models
    ritz = REF.RitzBeam(**REF.BEAM)
    off = ReducedModel(full, geometric_stiffness=False)
    V = full.modes(clamped=True)[1]
    u0 = 0.01 * V[:, 0] / np.abs(V[:, 0]).max()
    for spin, tol in ((1.0, 0.01), (2.0, 0.025)):
        motion = (lambda W: lambda t: (np.array([W * t]), np.array([W]), np.array([0.0])))(spin)
        ref = ritz.frequency(spin)
        r = simulate_prescribed_reduced(red, motion, 30.0, h=1e-2, sample_dt=0.05, p0=_first_mode_p0(red))
        w = REF._fit_frequency(r.t, r.tip_local[:, 1])
        rf = simulate_prescribed(full, motion, 30.0, h=1e-2, sample_dt=0.05, u0=u0)
        wf = REF._fit_frequency(rf.t, rf.tip_local[:, 1])
        assert abs(w / ref - 1) < tol, (spin, w, ref)
        assert abs(w / wf - 1) < tol, (spin, w, wf)
        if spin == 1.0:      # without K~_G: the softened sqrt(w1^2 - W^2), > 5 % off
            r = simulate_prescribed_reduced(off, motion, 30.0, h=1e-2, sample_dt=0.05,
                                            p0=_first_mode_p0(off))
            assert REF._fit_frequency(r.t, r.tip_local[:, 1]) / ref - 1 < -0.05


def _reduced_peak_error(red, omega_s):
    ref = REF.CorotBeam(**REF.BEAM, ne=20).run(spin_up(omega_s), 20.0)
    tip = simulate_prescribed_reduced(red, spin_up(omega_s), 20.0, h=5e-3, sample_dt=0.05).tip_local[:, 1]
    return np.abs(tip).max() / np.abs(ref).max() - 1, np.abs(tip - ref).max() / np.abs(ref).max()


def test_reduced_spin_up(spin_models):
    """The spin-up benchmark through the reduced model (q prescribed along theta(t), eq. 9 with
    K~_G): omega_s = 1.5, peak within 2 % of the co-rotational reference, history within 2 %."""
    peak, hist = _reduced_peak_error(spin_models[1], 1.5)
    assert abs(peak) < 0.02 and hist < 0.02, (peak, hist)


@pytest.mark.slow
@pytest.mark.parametrize("omega_s, tol", [(0.25, 0.02), (1.0, 0.02), (2.0, 0.02), (4.0, 0.03),
                                          (6.0, 0.04), (10.0, 0.05)])
def test_reduced_spin_up_benchmark(spin_models, omega_s, tol):
    """All benchmark rates through the reduced model: bounded, peak within ``tol``.  Measured
    peak (history max error / peak): -0.07 (0.08) / -0.10 (0.18) / -0.14 (0.35) / -0.20 (0.59)
    / -0.34 (1.27) / -0.55 (2.19) / -1.65 (7.4) / -2.89 (13.4) / -3.55 (22.4) % at omega_s =
    0.25 / 0.5 / 0.75 / 1 / 1.5 / 2 / 4 / 6 / 10: the issue's 2 % up to omega_s = 2; beyond,
    the reduction's own error at high rates (the constant-spin frequency above: ~W^2; the
    history error is mostly phase) - the full model is within 1.5 % there."""
    peak, hist = _reduced_peak_error(spin_models[1], omega_s)
    assert abs(peak) < tol, (omega_s, peak, hist)


def _ekf_tip_errors(omega_s, t_end=20.0, seed=0):
    """Plant: the full model with K_G along the prescribed spin-up (exact torques), sampled at
    500 Hz, angle and root-curvature measurements with the mechanism's noise.  Observers: the
    reduced EKF with K~_G and without (geometric_stiffness=False), same tuning, fed the applied
    torques.  Returns (RMS tip elastic error with, without, RMS true tip elastic) over t >= 5 s."""
    full = FullModel(SPIN)
    run = simulate_prescribed(full, spin_up(omega_s), t_end, h=2e-3, sample_dt=2e-3)
    nq = full.n_q
    out = []
    for gs in (True, False):
        obs = Observer(ReducedModel(full, geometric_stiffness=gs), ObserverConfig())
        rng = np.random.default_rng(seed)
        sa = np.array([obs.sigma[n] for n in obs.y_names[:nq]])
        sc = np.array([obs.sigma[n] for n in obs.curv_names])
        obs.reset(run.t[0], run.x[0, :nq])
        err, true = [], []
        try:
            for k in range(1, len(run.t)):
                x = run.x[k]
                kap = full.curvature_matrix(x[:nq]) @ x[nq:]
                obs.step(run.t[k], x[:nq] + sa * rng.standard_normal(nq),
                         kap + sc * rng.standard_normal(kap.size), run.tau[k - 1])
                if run.t[k] >= 5.0:
                    err.append(obs.estimate()["tip_elastic"] - run.tip_elastic[k])
                    true.append(run.tip_elastic[k])
        except FilterDivergedError:
            err = [np.full(2, np.inf)]
        out.append(float(np.sqrt(np.mean(np.sum(np.square(err), axis=1)))))
    true = run.tip_elastic[run.t >= 5.0]
    return out[0], out[1], float(np.sqrt(np.mean(np.sum(np.square(true), axis=1))))


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue #21 follow-up: the reduced EKF with K~_G diverges on "
                   "the spin-up beam (its linearisation through the q_dot-dependent N turns unstable)")
def test_ekf_on_the_spin_up_beam():
    """The goal (not met yet): on the spin-up beam at omega_s = 1.5 (plant: the full model with
    K_G along the prescribed motion), the reduced EKF with K~_G tracks the tip vibration (RMS
    error < 5 % of the true RMS) and the one without does not.  Measured: without K~_G 15 %
    (0.056 m of 0.366 m; 72 % at omega_s = 1, 16 % at 0.75); with K~_G the filter diverges at
    t = 5.0 s (the same at omega_s = 0.75 ... 4, both backends, with or without the new Jacobian
    term).  The model itself is right in free motion (``test_reduced_free_motion``): the filter
    is not (docs/geometric_stiffness.md)."""
    with_kg, without, true = _ekf_tip_errors(1.5)
    assert with_kg < 0.05 * true and without > 0.1 * true


def test_reduced_free_motion(spin_models):
    """The reduced model with K~_G in *free* motion (q not prescribed): driven open loop by the
    exact torques of the omega_s = 1.5 spin-up (first 6 s, RK4 0.1 ms), it follows the full
    model's prescribed truth: tip elastic within 1 % of its peak (measured 0.035 %; over 8 s
    0.8 mm of 0.66 m, q within 1.6e-3 rad); without K~_G > 5 % off (measured 7.1 %; over 8 s
    0.14 m)."""
    from flexobs_core.reduction.reduced_model import integrate_reduced
    full, red, _ = spin_models
    run = simulate_prescribed(full, spin_up(1.5), 6.0, h=2e-3, sample_dt=2e-3)

    def torque(t):
        return run.tau[min(int(t / 2e-3), len(run.tau) - 1)]
    peak = np.abs(run.tip_elastic).max()
    errs = []
    for model in (red, ReducedModel(full)):
        P = integrate_reduced(model, torque, 6.0, np.zeros(1), h=1e-4, sample_dt=2e-3)[1]
        errs.append(np.abs(P[:, model.tip_p] - run.tip_elastic).max() / peak)
    assert errs[0] < 0.01 and errs[1] > 0.05, errs
