"""The README's example is a test (scikit-fem's examples-as-tests): examples/quickstart.py runs
the public API end to end and its estimate tracks the truth."""
import runpy
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_estimates_the_tip_vibration():
    res = runpy.run_path(str(ROOT / "examples" / "quickstart.py"))["main"](n_samples=500)
    assert res["estimates"] >= 499
    # the tip's elastic displacement (RMS ~0.06 mm over the first second) is estimated to a
    # fraction of itself once the filter has converged (~9 % here: seed 0)
    assert res["tip_elastic_rms_m"] > 2e-5
    assert res["tip_elastic_rms_error_m"] < 0.2 * res["tip_elastic_rms_m"]


def test_import_flexobs_core_is_cheap_and_names_are_lazy():
    code = ("import sys, flexobs_core as fx\n"
            "heavy = [m for m in ('numpy', 'scipy', 'numba') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "assert fx.EstimatorCore.__module__ == 'flexobs_core.estimation.estimator'\n"
            "assert sorted(fx.__all__) == fx.__all__ and all(getattr(fx, n) for n in fx.__all__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
