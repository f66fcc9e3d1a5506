"""The numba backend of the full model against the numpy reference (same results): eq. 2's
matrices, accelerations and trajectories.  The kinematics under them (loop closure, Z, S,
S_dot, at these same samples) are compared in test_backend_agreement.py.

Relative agreement is measured per matrix/vector: max |a - b| / max |a|.  The closure is
solved to a residual of 1e-12 by both backends from different warm starts, so a few 1e-12
is the floor; the acceptance bound is 1e-10 (trajectories 1e-9).
"""
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("numba")

from flexobs_core.kernels.jit import resolve_backend  # noqa: E402
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.model.kinematics import Kinematics, KinematicsError  # noqa: E402
from flexobs_core.model.mechanism import load_mechanism, mechanism_from_dict  # noqa: E402
from flexobs_core.simulation.integrators import Newmark  # noqa: E402
from flexobs_core.simulation.simulate import simulate_open_loop  # noqa: E402
from flexobs_core.simulation.trajectory import ReferenceMotion  # noqa: E402

TOL = 1e-10


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    scale = np.max(np.abs(a))
    return np.max(np.abs(a - b)) / (scale if scale > 0 else 1.0)


SINGLE_LINK = Path(__file__).with_name("single_link_test.yaml")


def single_link(n_el=None):
    """The single link of the backend tests (single_link_test.yaml), optionally re-meshed."""
    d = yaml.safe_load(SINGLE_LINK.read_text())
    if n_el is not None:
        d["links"][0]["elements"] = n_el
    return mechanism_from_dict(d)


@pytest.fixture(scope="module")
def six_bar():
    return FullModel(backend="numpy"), FullModel(backend="numba")


@pytest.fixture(scope="module")
def reference(six_bar):
    return ReferenceMotion(six_bar[0], dt_grid=2e-2)


def compare_models(fa, fb, samples):
    """Every public eq. 2 quantity at (q, qd, u, ud, tau) samples: worst relative difference."""
    worst = {}

    def note(name, a, b):
        worst[name] = max(worst.get(name, 0.0), rel(a, b))

    for q, qd, u, ud, tau in samples:
        for name, a, b in zip("MCKF", fa.matrices(q, qd), fb.matrices(q, qd), strict=True):
            note(name, a, b)
        x, xd = np.r_[q, u], np.r_[qd, ud]
        note("accel", fa.accel(x, xd, tau), fb.accel(x, xd, tau))
        note("tip", fa.tip_position(x), fb.tip_position(x))
        # cached state (second call at the same q) must give the same numbers
        for name, a, b in zip("MCKF", fa.matrices(q, qd), fb.matrices(q, qd), strict=True):
            note(name, a, b)
    return worst


def test_backends_agree_along_the_semicircle(six_bar, reference):
    fa, fb = six_bar
    rng = np.random.default_rng(3)
    samples = []
    for t in np.sort(rng.uniform(0.0, reference.duration, 12)):
        q = reference.q(t)
        qd = reference.qd(t) + 0.5 * rng.standard_normal(fa.n_q)
        samples.append((q, qd, 2e-4 * rng.standard_normal(fa.n_u), 5e-2 * rng.standard_normal(fa.n_u),
                        rng.standard_normal(fa.n_q)))
    worst = compare_models(fa, fb, samples)
    assert max(worst.values()) < TOL, worst


def test_backends_agree_on_a_refined_mesh():
    mech = load_mechanism(refine=2)
    fa, fb = FullModel(mech, backend="numpy"), FullModel(mech, backend="numba")
    assert fb.n_u > 27
    rng = np.random.default_rng(4)
    samples = [(mech.q_star + 0.05 * rng.standard_normal(fa.n_q), rng.standard_normal(fa.n_q),
                1e-4 * rng.standard_normal(fa.n_u), 1e-2 * rng.standard_normal(fa.n_u),
                rng.standard_normal(fa.n_q)) for _ in range(10)]
    worst = compare_models(fa, fb, samples)
    assert max(worst.values()) < TOL, worst


def test_backends_agree_on_a_single_link():
    mech = single_link()
    fa, fb = FullModel(mech, backend="numpy"), FullModel(mech, backend="numba")
    rng = np.random.default_rng(5)
    samples = [(rng.uniform(-3, 3, 1), rng.standard_normal(1), 1e-4 * rng.standard_normal(fa.n_u),
                1e-2 * rng.standard_normal(fa.n_u), rng.standard_normal(1)) for _ in range(10)]
    worst = compare_models(fa, fb, samples)
    assert max(worst.values()) < TOL, worst
    fqa, _ = fa.modes(clamped=True)
    fqb, _ = fb.modes(clamped=True)
    assert rel(fqa, fqb) < TOL


def test_short_simulation_same_trajectory(six_bar, reference):
    fa = FullModel(backend="numpy")
    fb = FullModel(backend="numba")
    ra = simulate_open_loop(fa, reference, t_end=0.05)
    rb = simulate_open_loop(fb, reference, t_end=0.05)
    assert ra.x.shape == rb.x.shape == (26, 30)
    assert rel(ra.x, rb.x) < 1e-9 and rel(ra.v, rb.v) < 1e-9
    assert rel(ra.x[:, 3:], rb.x[:, 3:]) < 1e-9          # the elastic part on its own scale
    assert rel(ra.tip_elastic, rb.tip_elastic) < 1e-9
    assert np.max(np.abs(ra.x[:, 3:])) > 1e-7           # something elastic actually happened


def test_newmark_fast_path_matches_generic_with_corrector(reference):
    fa, fb = FullModel(backend="numpy"), FullModel(backend="numba")
    x0 = np.r_[reference.q(0.5), np.zeros(fa.n_u)]
    v0 = np.r_[reference.qd(0.5), np.zeros(fa.n_u)]
    ia = Newmark(fa, 1e-4, x0=x0, v0=v0, tau0=reference.torque(0.5), corrector_iterations=1)
    ib = Newmark(fb, 1e-4, x0=x0, v0=v0, tau0=reference.torque(0.5), corrector_iterations=1)
    assert ia._fast is None and ib._fast is not None
    for k in range(200):
        tau = reference.torque(0.5 + k * 1e-4)
        ia.step(tau)
        ib.step(tau)
    assert rel(ia.x, ib.x) < 1e-9 and rel(ia.v, ib.v) < 1e-9 and rel(ia.a, ib.a) < 1e-8
    assert ia.t == ib.t
    x_keep = ib.x
    ib.step(tau)
    assert ib.x is not x_keep                            # fresh state arrays every step


def test_errors_are_the_same(six_bar):
    fa, fb = six_bar
    for fm in (fa, fb):
        with pytest.raises(ValueError):
            fm.kin.state(np.array([np.nan, 0.0, 0.0]))
        with pytest.raises(ValueError):
            fm.kin.state(np.zeros(2))
        with pytest.raises(KinematicsError, match="did not converge"):
            fm.kin.solve(fm.mech.q_star + 0.1, tol=1e-30, max_iter=3)
        np.testing.assert_allclose(fm.kin.state(fm.mech.q_star + 0.1).z,  # usable after it
                                   fa.kin.solve(fa.mech.q_star + 0.1), rtol=0, atol=1e-10)
    with pytest.raises(ValueError):
        fb.matrices(fb.mech.q_star, np.zeros(2))
    with pytest.raises(ValueError):
        fb.accel(np.zeros(30), np.zeros(30), np.zeros(2))


def test_backend_selection(monkeypatch):
    mech = single_link(2)
    assert FullModel(mech).backend == "numba"           # default when numba is importable
    assert FullModel(mech, backend="numpy").backend == "numpy"
    assert Kinematics(mech, backend="numpy").backend == "numpy"
    monkeypatch.setenv("FLEXOBS_BACKEND", "numpy")
    assert FullModel(mech).backend == "numpy"
    assert FullModel(mech, backend="numba").backend == "numba"   # explicit wins
    with pytest.raises(ValueError):
        FullModel(mech, backend="fortran")
    assert resolve_backend("auto") == "numpy"


def test_refresh_after_changing_the_nodal_matrices():
    mech = single_link()
    fa, fb = FullModel(mech, backend="numpy"), FullModel(mech, backend="numba")
    for fm in (fa, fb):
        fm.Mloc = fm.Mloc * 1.1
        fm.Dloc = fm.alpha * fm.Mloc + fm.beta * fm.Kloc
        fm.refresh()
    q, qd = np.array([0.4]), np.array([1.3])
    for a, b in zip(fa.matrices(q, qd), fb.matrices(q, qd), strict=True):
        assert rel(a, b) < TOL


def test_advance_equals_repeated_steps_and_failures_keep_the_last_good_state(reference):
    for backend in ("numpy", "numba"):
        fm = FullModel(backend=backend)
        x0 = np.r_[reference.q(1.0), np.zeros(fm.n_u)]
        v0 = np.r_[reference.qd(1.0), np.zeros(fm.n_u)]
        tau = reference.torque(1.0)
        i1 = Newmark(fm, 1e-4, x0=x0, v0=v0, tau0=tau)
        i2 = Newmark(FullModel(backend=backend), 1e-4, x0=x0, v0=v0, tau0=tau)
        for _ in range(20):
            i1.step(tau)
        i2.advance(tau, 20)
        assert i1.t == i2.t
        np.testing.assert_array_equal(i1.x, i2.x)
        np.testing.assert_array_equal(i1.v, i2.v)
        x_before, t_before = i2.x.copy(), i2.t
        with pytest.raises(FloatingPointError, match="diverged"):
            i2.advance(np.array([np.nan, 0.0, 0.0]), 5)
        np.testing.assert_array_equal(i2.x, x_before)
        assert i2.t == t_before
        i2.advance(tau, 1)                                # still usable
        assert np.all(np.isfinite(i2.x))
