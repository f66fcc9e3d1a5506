"""The numba EKF interval (observer_kernels.py) and the Observer's backend choice: the
behaviour both paths share (rejections, divergence, read-only inputs, warm starts), and the
Jacobians against independent truth (Richardson extrapolation, finite differences).

The numerical agreement of the two backends (a prediction, a correction, a noisy run) is in
the one agreement suite, test_backend_agreement.py.
"""
import copy

import numpy as np
import pytest

pytest.importorskip("numba")

from flexobs_core.estimation.kalman import REJECTED_GATED, REJECTED_NONFINITE  # noqa: E402
from flexobs_core.estimation.observer import (  # noqa: E402
    Observer,
    ObserverConfig,
    make_observer,  # noqa: E402
)
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.studies.study import run_study


@pytest.fixture(scope="module")
def pair():
    """(python, numba) observers on the same reduced model, in a mid-motion state."""
    py = make_observer("reduced", config=ObserverConfig(backend="python"))
    run_study(py, duration=0.4, settle=0.0, seed=3)     # a realistic x, P mid-motion
    nb = Observer(py.model, ObserverConfig(backend="numba"))
    assert (py.backend, nb.backend) == ("python", "numba")
    return py, nb


def _twins(pair, **cfg):
    """Copies of the pair with the same filter state (and optional config changes)."""
    py0, nb0 = pair
    py, nb = copy.deepcopy(py0), copy.deepcopy(nb0)
    for o in (py, nb):
        for k, v in cfg.items():
            setattr(o.cfg, k, v)
        o.t = py0.t
        o._Aq = o._Dq = o._Aq_t = o._Dq_t = None
    nb.ekf._x, nb.ekf._P = py.ekf._x.copy(), py.ekf._P.copy()
    return py, nb


def test_measurement_jacobian_q_columns_against_richardson(pair):
    """D's q columns, d (C_kappa~(q) p) / dq: the numpy path differences q with a 1e-6 step
    (each point a loop-closure solve to 1e-12: ~1e-6 relative error), the kernel differences
    the link angles along d theta/dq (no solves: ~1e-9). Both against a Richardson
    extrapolation of wider central differences in q (~1e-10)."""
    py, nb = _twins(pair)
    m, p = py.model, py.ekf.x[:py.r].copy()
    y = py.g(py.ekf.x)
    py.update(y)
    nb.update(y)

    def kappa(q):
        pq = np.r_[q, p[m.n_q:]]
        return m.curvature_matrix(q) @ pq

    def central(h):
        return np.array([(kappa(p[:3] + h * e) - kappa(p[:3] - h * e)) / (2 * h)
                         for e in np.eye(3)]).T

    ref = (4 * central(5e-5) - central(1e-4)) / 3
    scale = np.abs(ref).max()
    assert np.abs(nb._Dq - ref).max() < 1e-8 * scale
    assert np.abs(py._Dq - ref).max() < 3e-6 * scale


def test_curvatures_from_the_link_angles_equal_the_curvature_matrix(pair):
    """rm.curvature_at_angles(theta(q), p) == C_kappa~(q) p: the curvatures depend on q only
    through the link angles (what the kernel's D columns difference)."""
    from flexobs_core.kernels import reduced_matrices as rm
    py, _ = pair
    m = py.model
    rng = np.random.default_rng(4)
    out = np.empty(len(py.curv_names))
    for s in np.linspace(0.0, 1.0, 5):
        q = np.asarray(m.full.mech.q_star, float) + s * np.array([0.3, -0.2, 0.4])
        p = np.r_[q, 1e-3 * rng.standard_normal(m.r - m.n_q)]
        th = m.full.kin.state(q).z[2::3]
        rm.curvature_at_angles(th, p, *m._nb_args[1:], out)
        want = m.curvature_matrix(q) @ p
        np.testing.assert_allclose(out, want, rtol=1e-10, atol=1e-13 * np.abs(want).max())


def test_gate_and_nonfinite_rejections_are_the_same(pair):
    py, nb = _twins(pair)
    for o in (py, nb):
        o.ekf.gate_threshold = 1e-6
    y = py.g(py.ekf.x) + 1e-3
    x0 = nb.ekf.x.copy()
    n_gated, n_nan = nb.ekf.n_rejected_gated, nb.ekf.n_rejected_nan
    r_py, r_nb = py.update(y), nb.update(y)
    assert (r_py.reason, r_nb.reason) == (REJECTED_GATED, REJECTED_GATED)   # NIS: agreement suite
    np.testing.assert_array_equal(nb.ekf.x, x0)
    assert nb.ekf.n_rejected_gated == n_gated + 1 and not nb.ekf.K.any()
    y[2] = np.nan
    assert nb.update(y).reason == REJECTED_NONFINITE
    assert nb.ekf.n_rejected_nan == n_nan + 1
    with pytest.raises(ValueError, match="z"):
        nb.update(np.zeros(4))


def test_backend_choice():
    full = FullModel()
    assert Observer(full).backend == "python"        # full-order baseline: no kernel
    with pytest.raises(ValueError, match="unavailable"):
        Observer(full, ObserverConfig(backend="numba"))
    with pytest.raises(ValueError, match="backend must be"):
        make_observer("reduced", config=ObserverConfig(backend="fortran"))
    assert make_observer("reduced").backend == "numba"   # the default picks the kernels


def test_tip_covariance_is_J_P_Jt_with_a_finite_difference_J(pair):
    """estimate()'s tip_position_cov against J P J^T with J = d tip_position / d z by central
    differences of estimate() itself (the tip moves with q through the loop closure)."""
    _, nb = _twins(pair)
    e0 = nb.estimate()
    z0 = nb.ekf.x.copy()
    J = np.empty((2, nb.nz))
    for c in range(nb.nz):
        h = 1e-6
        for sgn, col in ((1, "p"), (-1, "m")):
            nb.ekf._x = z0.copy()
            nb.ekf._x[c] += sgn * h
            if col == "p":
                tp = nb.estimate()["tip_position"]
            else:
                J[:, c] = (tp - nb.estimate()["tip_position"]) / (2 * h)
    nb.ekf._x = z0
    P = e0["P"]
    C = e0["tip_position_cov"]
    np.testing.assert_allclose(C, J @ P @ J.T, rtol=0, atol=1e-5 * np.max(np.diag(C)))
    assert not J[:, nb.nz // 2:].any()           # the rates do not move the tip


def test_estimator_backend_parameter():
    from flexobs_core.estimation.config import ConfigError
    from flexobs_core.estimation.estimator import EstimatorCore
    assert EstimatorCore({"backend": "python"}).obs.backend == "python"
    with pytest.raises(ConfigError, match="'backend'"):
        EstimatorCore({"backend": "cuda"})
    with pytest.raises(ConfigError, match="'backend'.*unavailable"):
        EstimatorCore({"filter": "full", "backend": "numba"})


def test_torque_sigma_scale_scales_sigma_T_on_both_paths(pair):
    """ObserverConfig.torque_sigma_scale (the applied-torque input): Sigma_T scaled by its
    square in __init__, which both backends read (their predictions agree:
    test_backend_agreement.py)."""
    py0, nb0 = pair
    for scale in (0.05, 0.0):
        py = Observer(py0.model, ObserverConfig(backend="python", torque_sigma_scale=scale))
        nb = Observer(py0.model, ObserverConfig(backend="numba", torque_sigma_scale=scale))
        np.testing.assert_allclose(py.Sigma_T, scale**2 * py0.Sigma_T)
        np.testing.assert_array_equal(nb.Sigma_T, py.Sigma_T)
    with pytest.raises(ValueError, match="torque_sigma_scale"):
        Observer(py0.model, ObserverConfig(torque_sigma_scale=-1.0))


def test_read_only_inputs_reuse_the_compiled_kernels():
    """Inputs that are views of message bytes are read-only arrays: numba would compile another
    specialisation for them on the first live sample (~70 ms of latency). The wrappers pass
    writable copies, so only the warm-up's specialisations exist."""
    from flexobs_core.kernels import observer_kernels as ok
    o = make_observer("reduced")
    q0 = np.asarray(o.full.mech.q_star, float)
    o.reset(0.0, q0)

    def ro(a):
        a = np.array(a, float)
        a.setflags(write=False)
        return a

    o.step(2e-3, ro(q0[o.angle_idx]), ro(np.zeros(3)), ro(np.zeros(3)))
    o.update(ro(o.g(o.ekf.x)))
    sigs = ok.predict.signatures + ok.update.signatures
    from numba import types
    read_only = [t for sig in sigs for t in sig if isinstance(t, types.Array) and not t.mutable]
    assert sigs and not read_only, read_only


def test_nonfinite_prediction_diverges_on_both_paths(pair):
    """A non-finite covariance makes the prediction non-finite: the kernel reports it and the
    EKF's own check raises FilterDivergedError, nothing committed, as on the numpy path."""
    from flexobs_core.estimation.kalman import FilterDivergedError
    for o in _twins(pair):
        o.ekf._P = o.ekf._P.copy()
        o.ekf._P[4, 4] = np.inf
        x0 = o.ekf.x.copy()
        n0 = o.ekf.n_predict
        with pytest.raises(FilterDivergedError, match="predicted"):
            o.predict(2e-3, np.array([0.1, 0.2, 0.3]))
        assert o.ekf.diverged and o.ekf.n_predict == n0
        np.testing.assert_array_equal(o.ekf.x, x0)


def test_nonfinite_configuration_is_refused_and_leaves_the_warm_start(pair):
    """A NaN configuration (a state written past the EKF's checks) makes estimate() raise, and
    the loop-closure warm start shared by the kernels is left as it was: the next finite state
    estimates as before."""
    from flexobs_core.reduction.reduced_model import ReductionError
    _, nb = _twins(pair)
    e0 = nb.estimate()
    st0 = nb._nb[0].copy()
    x = nb.ekf._x
    nb.ekf._x = x.copy()
    nb.ekf._x[1] = np.nan
    with pytest.raises(ReductionError, match="loop closure"):
        nb.estimate()
    np.testing.assert_array_equal(nb._nb[0], st0)
    nb.ekf._x = x
    np.testing.assert_allclose(nb.estimate()["tip_position"], e0["tip_position"], rtol=0, atol=1e-12)
