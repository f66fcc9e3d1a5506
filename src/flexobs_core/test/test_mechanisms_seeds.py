"""Issue #16 acceptance over noise draws: every shipped example, 10 seeds, the full motion: no
divergence, joint RMS < the angle sensor's sigma, tip elastic RMS error <= 30 % of its true RMS,
mean NIS within [0.5, 2] x dim.  Slow (~1.5 min on 2 cores): ./flexobs test --slow.
Measured (seeds 0-9): joint/sigma <= 0.31 / 0.27 / 0.34, tip error/true <= 2.4 / 9.6 / 5.3 %,
NIS/dim 0.92-1.00 / 0.89-0.93 / 0.92-0.98 (single link / four-bar / two-link arm)."""
import copy
from pathlib import Path

import pytest

from flexobs_core.estimation.observer import make_observer
from flexobs_core.model.mechanism import load_mechanism
from flexobs_core.simulation.sensors import noise_sigma
from flexobs_core.studies.study import run_study

DATA = Path(__file__).resolve().parents[1] / "flexobs_core" / "data"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single_link", "four_bar", "two_link_arm"])
def test_ten_seeds_meet_the_criteria(name):
    path = str(DATA / f"{name}.yaml")
    mech = load_mechanism(path)
    sigma = noise_sigma(mech)
    base = make_observer("reduced", mechanism=path)
    for seed in range(10):
        m = run_study(copy.deepcopy(base), seed=seed, mechanism=path).metrics
        where = f"{name} seed {seed}"
        assert not m["diverged"], where
        for q in mech.q_names:
            if q in sigma:
                assert m["rms_error"][q] < sigma[q], (where, q, m["rms_error"][q])
        for a in "xy":
            assert m["rms_error"][f"tip_{a}"] <= 0.3 * m["rms_true_tip_elastic"][f"tip_{a}"], (where, a)
        assert 0.5 <= m["nis_mean"] / m["measurement_dim"] <= 2.0, (where, m["nis_mean"])
