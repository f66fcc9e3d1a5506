"""examples/spin_up.py is a test (scikit-fem's examples-as-tests): with the geometric stiffness
the spin-up beam's peak tip deflection is the geometrically exact reference's, without it far off."""
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_spin_up_example_matches_the_exact_beam():
    res = runpy.run_path(str(ROOT / "examples" / "spin_up.py"))["main"](omega_s=1.5)
    # issue #21's acceptance: the peak within 2 % of the converged co-rotational beam (measured
    # +0.05 %: the margin covers integrator round-off on any CPU); the linear ERLS model is +34 %
    assert abs(res["with_kg"] / res["reference_peak_m"] - 1) < 0.02, res
    assert res["without_kg"] > 1.2 * res["reference_peak_m"], res
    assert 0.7 < res["omega_s_over_omega1"] < 0.9, res
