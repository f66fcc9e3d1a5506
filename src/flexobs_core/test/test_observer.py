"""Reduced-order EKF observer against the full-order truth (issue 5 acceptance)."""
import numpy as np
import pytest

from flexobs_core.estimation.discretisation import numerical_jacobian
from flexobs_core.estimation.observer import Observer, ObserverConfig
from flexobs_core.model.full_model import FullModel
from flexobs_core.reduction.reduced_model import ReducedModel
from flexobs_core.simulation.sensors import TABLE3_SIGMA
from flexobs_core.simulation.trajectory import ReferenceMotion
from flexobs_core.studies.study import observability_rank, run_study, workspace_configurations


@pytest.fixture(scope="module")
def reduced():
    return ReducedModel(FullModel())


@pytest.fixture(scope="module")
def study(reduced):
    obs = Observer(reduced)
    return obs, run_study(obs, duration=3.0, settle=0.5, seed=0)


def _moving_state(obs, rng):
    z = np.zeros(obs.nz)
    z[: obs.n_q] = obs.full.mech.q_star + rng.normal(0, 0.05, obs.n_q)
    z[obs.n_q: obs.r] = rng.normal(0, 1e-4, obs.r - obs.n_q)
    z[obs.r:] = rng.normal(0, 0.3, obs.r)
    return z


def test_jacobians_of_f_and_g_match_finite_differences(reduced):
    obs = Observer(reduced, ObserverConfig(jacobian_refresh=1))
    rng = np.random.default_rng(0)
    z = _moving_state(obs, rng)
    tau = np.array([0.2, -0.3, 1e-3])
    A = obs.jacobian(z, tau)
    A_fd = numerical_jacobian(obs.f, z, tau)
    assert np.max(np.abs(A - A_fd)) < 1e-5 * np.max(np.abs(A_fd))
    D = obs.g_jac(z)
    D_fd = numerical_jacobian(lambda x, u: obs.g(x), z, None)
    assert np.max(np.abs(D - D_fd)) < 1e-6 * np.max(np.abs(D_fd))
    # the q columns are the small, slow part that jacobian_refresh > 1 reuses: they are
    # nonzero (they matter), and orders of magnitude below the structural terms
    assert 0 < np.max(np.abs(A_fd[:, : obs.n_q])) < 1e-3 * np.max(np.abs(A_fd))


def test_rk4_predictor_is_stable_for_the_reduced_model(reduced):
    obs = Observer(reduced)
    assert obs.predictor == "rk4"
    assert 2 * np.pi * obs.f_max * obs.h <= 2.78


def test_estimation_accuracy_and_consistency(study):
    obs, res = study
    m = res.metrics
    assert not m["diverged"]
    for k in ("q1", "q2", "q3"):
        assert m["rms_error"][k] < TABLE3_SIGMA[k], (k, m["rms_error"][k])
    for a in ("tip_x", "tip_y"):
        assert m["rms_error"][a] <= 0.2 * m["rms_true_tip_elastic"][a], a
        pk = m["fft_peaks"][a]
        assert abs(pk["truth_hz"] - pk["estimate_hz"]) < 1.0
    assert 0.5 * obs.ny <= m["nis_mean"] <= 2 * obs.ny


def test_bad_measurements_never_poison_the_state(reduced):
    obs = Observer(reduced)
    obs.reset(0.0, reduced.full.mech.q_star)
    tau = np.zeros(3)
    ok = obs.step(0.002, reduced.full.mech.q_star, np.zeros(3), tau)
    assert ok["accepted"]
    bad = obs.step(0.004, [np.nan, 2.6, 4.7], np.zeros(3), tau)
    assert not bad["accepted"] and obs.ekf.n_rejected_nan == 1
    # the prediction happened, the correction was skipped: x, P are the finite prior
    assert np.array_equal(obs.ekf.x, obs.ekf.x_prior) and np.array_equal(obs.ekf.P, obs.ekf.P_prior)
    assert np.all(np.isfinite(obs.ekf.x)) and np.all(np.isfinite(obs.ekf.P))
    assert obs.step(0.004, reduced.full.mech.q_star, np.zeros(3), tau)["reason"] == "out_of_order"
    assert obs.step(0.003, reduced.full.mech.q_star, np.zeros(3), tau)["reason"] == "out_of_order"
    assert obs.n_out_of_order == 2
    assert obs.step(1.0, reduced.full.mech.q_star, np.zeros(3), tau)["reason"] == "stale"
    with pytest.raises(ValueError, match="measurement"):
        obs.step(0.006, [1.0, 2.0], np.zeros(3), tau)
    with pytest.raises(ValueError, match="torques"):
        obs.step(0.006, reduced.full.mech.q_star, np.zeros(3), [0.0])
    with pytest.raises(ValueError, match="predictor"):
        Observer(reduced, ObserverConfig(predictor="euler"))


def test_observability_rank_full_over_the_workspace(reduced):
    obs = Observer(reduced)
    ref = ReferenceMotion(reduced.full, dt_grid=5e-3)
    ranks = observability_rank(obs, workspace_configurations(ref, n=20))
    assert len(ranks) == 20 and min(ranks) == obs.nz


@pytest.mark.slow
def test_observer_stable_for_ten_seeds(reduced):
    for seed in range(10):
        obs = Observer(reduced)
        m = run_study(obs, duration=3.0, settle=0.5, seed=seed).metrics
        assert not m["diverged"]
        for k in ("q1", "q2", "q3"):
            assert m["rms_error"][k] < TABLE3_SIGMA[k], (seed, k)
        for a in ("tip_x", "tip_y"):
            assert m["rms_error"][a] <= 0.2 * m["rms_true_tip_elastic"][a], (seed, a)


@pytest.mark.slow
def test_full_order_baseline_same_seed(study):
    """Reduced EKF (2r states) vs full-order EKF (60 states), same data and tuning method."""
    _, res_r = study
    full = Observer(FullModel())
    assert full.nz == 60 and full.predictor == "ll"  # RK4 at 0.1 ms is unstable for the full model
    res_f = run_study(full, duration=3.0, settle=0.5, seed=0)
    er, ef = res_r.metrics["rms_error"], res_f.metrics["rms_error"]
    for a in ("tip_x", "tip_y"):
        sig = res_r.metrics["rms_true_tip_elastic"][a]
        # within 10 % of the full filter's error, or both negligible next to the signal
        assert er[a] <= 1.1 * ef[a] or er[a] < 0.1 * sig, (a, er[a], ef[a])
