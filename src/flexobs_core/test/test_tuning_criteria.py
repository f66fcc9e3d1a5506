"""flexobs_core.studies.tuning: the criteria besides the likelihood (prediction error, whiteness,
multi-step prediction error), the gain-only search with its consistency scale, and the
innovation covariance read from the core's outputs (``innovation_cov``)."""
import math

import numpy as np
import pytest

from flexobs_core.studies import tuning as T
from flexobs_core.studies import tuning_criteria as TC


@pytest.fixture(scope="module")
def rec_short():
    """0.7 s of the semicircle, every channel's noise x 2 (seed 4)."""
    rec = T.simulate_recording(noise_scale=2.0, seed=4, settle=0.0)
    n = 350
    return T.Recording(rec.parts[:3 * n], rec.stamps[:n], rec.q[:n], rec.tip_elastic[:n])


def test_every_criterion_computed_and_the_chosen_one_is_J(rec_short):
    tu = T.Tuner(rec_short.parts, {}, burn_in=0.1, criterion="pem", horizon=5)
    ev = tu.evaluate({}, keep=True)
    assert set(ev.criteria) == set(TC.CRITERIA)
    assert all(math.isfinite(v) for v in ev.criteria.values())
    assert ev.criterion == ev.criteria["pem"]
    # pem = log det of the innovations' sample covariance, whitened innovations nu = L w
    assert ev.summary()["criteria"] == ev.criteria
    with pytest.raises(T.TuningError, match="criterion"):
        T.Tuner(rec_short.parts, {}, criterion="ml")


def test_joint_scale_of_q_and_r_keeps_the_gain_and_divides_nis(rec_short):
    """Q and R x c (rescale): the innovations (and every gain-only criterion) stay, NIS / c."""
    tu = T.Tuner(rec_short.parts, {}, burn_in=0.1)
    v = dict(tu.start)
    a = tu.evaluate(v)
    b = tu.evaluate(T.rescale(v, 4.0))
    assert T.rescale(v, 4.0)["q_model"] == pytest.approx(4 * v["q_model"])
    assert T.rescale(v, 4.0)["sigma_scale_angles"] == pytest.approx(2 * v["sigma_scale_angles"])
    assert b.nis_mean == pytest.approx(a.nis_mean / 4, rel=0.03)
    for c in ("pem", "pem_trace"):
        assert b.criteria[c] == pytest.approx(a.criteria[c], abs=0.02 * abs(a.criteria[c]) + 0.02)
    # the likelihood does see the level
    assert abs(b.criteria["likelihood"] - a.criteria["likelihood"]) > 0.5


def test_whiteness_statistic_of_white_and_coloured_sequences():
    rng = np.random.default_rng(0)
    n, m = 2000, 6
    white = rng.normal(size=(n, m))
    ar = np.zeros((n, m))
    for k in range(1, n):
        ar[k] = 0.5 * ar[k - 1] + white[k]
    for w, lo, hi in ((white, 0.6, 1.5), (ar, 20.0, np.inf)):
        used = [(True, 0.0, 1.0, m, w[k], None, w[k]) for k in range(n)]
        q = T._other_criteria(used, m, np.ones(m), "")["whiteness"]
        assert lo < q < hi
    assert T._other_criteria([], m, np.ones(m), "infeasible")["pem"] == math.inf


def test_gain_only_search_ends_consistent(rec_short):
    """criterion pem: the angle scale is left out of the search (one level is free), the best
    set is then scaled to NIS = m."""
    tu = T.Tuner(rec_short.parts, {}, burn_in=0.1, criterion="pem")
    s = T.tune(tu, params=("q_model", "sigma_scale_angles", "sigma_scale_curvatures"), budget=8)
    assert s.tuned[0] == "sigma_scale_angles" and len(s.tuned) == 3
    assert s.best.nis_mean / s.best.meas_dim == pytest.approx(1.0, abs=0.05)
    assert all(math.isfinite(e.criteria["pem"]) for e in s.history if not e.infeasible)
