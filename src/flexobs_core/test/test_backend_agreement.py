"""The one agreement suite of the two backends (py-pde style): every compiled twin against its
numpy reference.

``CASES`` is a registry: a case is a function ``case(backend) -> {name: array}`` computing some
quantities with ``backend`` ("numpy" or "numba"), registered with ``@case(tol)``; the one test,
parametrised over the cases, computes each case with both backends and asserts, per returned
array, the relative difference max |a - b| / max |a| < tol.  A case builds its own inputs
(seeded), so both backends see exactly the same ones.  The test is at the end of the file (the
registry is complete when its parametrisation is read).

To add a case: a function ``name(backend)`` returning ``{name: array}``, decorated with
``@case(tol)``, in the section of its numpy reference's folder below; its docstring says what it
covers and, if its tolerance is not the module's, why.

Tolerances: the loop closure is solved to max |Phi| < 1e-12 by both backends, which reach it by
different round-off (and, on a warm start, possibly a different number of chord or Newton
iterations), so a few 1e-12 relative is the floor of everything derived from z; the bound
1e-10 leaves a factor ~30 for other CPUs/BLAS.  The LU cases compare with LAPACK
(np.linalg.solve) on matrices of condition number <= ~1e3: round-off ~1e-13, bound 1e-11.
"""
import functools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from flexobs_core.kernels import linalg  # noqa: E402
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.model.kinematics import Kinematics  # noqa: E402
from flexobs_core.model.mechanism import DATA_DIR, load_mechanism  # noqa: E402
from flexobs_core.simulation.trajectory import ReferenceMotion  # noqa: E402

BACKENDS = ("numpy", "numba")
CASES: dict = {}


def case(tol: float):
    """Register ``f(backend) -> {name: array}`` as an agreement case with relative bound tol."""
    def register(f):
        CASES[f.__name__] = (f, tol)
        return f
    return register


def rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.max(np.abs(a)) if a.size else 0.0
    return float(np.max(np.abs(a - b)) / (scale if scale > 0 else 1.0)) if a.size else 0.0


# ============================================================ shared inputs
SINGLE_LINK = Path(__file__).with_name("single_link_test.yaml")


@functools.lru_cache(maxsize=None)
def semicircle():
    """The six-bar's reference motion (numpy model: the same samples for both backends)."""
    return ReferenceMotion(FullModel(backend="numpy"), dt_grid=2e-2)


def skip_model_draws(rng, mech):
    """Draw (and drop) a sample's u, u_dot, tau of test_fast_backend's full-model samples: the
    kinematics cases then see the same (q, q_dot) as the full-model comparisons there."""
    rng.standard_normal(mech.n_u)
    rng.standard_normal(mech.n_u)
    rng.standard_normal(mech.n_q)


def kinematics_along(kin: Kinematics, samples) -> dict:
    """z, Z, S, Phi_z, S_dot, S_dot q_dot at the samples (q, qd), in order (the closure walks
    its warm start from one to the next), stacked."""
    out = {k: [] for k in ("z", "Z", "S", "Phi_z", "Sdot", "Sdot_qdot")}
    for q, qd in samples:
        st = kin.state(q)
        for k in ("z", "Z", "S", "Phi_z"):
            out[k].append(getattr(st, k))
        out["Sdot"].append(kin.Sdot(st, qd))
        out["Sdot_qdot"].append(kin.Sdot_qdot(st, qd))
        st2 = kin.state(q)                    # the cached state: the same numbers
        out["Sdot_qdot"].append(kin.Sdot_qdot(st2, qd))
    return {k: np.array(v) for k, v in out.items()}


# ============================================================ kernels/linalg (LU): np.linalg.solve
def _test_matrices():
    """Well-conditioned matrices of the kernels' sizes (n_z = 3..18, M_bar ~30, the EKF's ~26),
    one needing row swaps at every step (zero diagonal) and one with exact zeros below it."""
    rng = np.random.default_rng(11)
    out = []
    for n in (1, 3, 18, 30):
        out.append(rng.standard_normal((n, n)) + n * np.eye(n))
    P = np.eye(12)[::-1] + 0.1 * rng.standard_normal((12, 12))   # anti-diagonal dominant
    np.fill_diagonal(P, 0.0)
    out.append(P)
    U = np.triu(rng.standard_normal((9, 9))) + 4 * np.eye(9)
    out.append(U)
    return out


def _lu_solve(backend, A, B):
    if backend == "numpy":
        return np.linalg.solve(A, B)
    LU = A.copy()
    piv = np.empty(A.shape[0], np.int64)
    assert linalg.lu_factor(LU, piv) == 0
    X = B.copy()
    if X.ndim == 1:
        linalg.lu_solve_vec(LU, piv, X)
    else:
        linalg.lu_solve(LU, piv, X)
    return X


@case(1e-11)
def lu_solves(backend):
    """x = A^-1 b and X = A^-1 B (lu_factor + lu_solve_vec / lu_solve; linalg.solve)."""
    rng = np.random.default_rng(12)
    out = {}
    for i, A in enumerate(_test_matrices()):
        n = A.shape[0]
        b, B = rng.standard_normal(n), rng.standard_normal((n, 4))
        out[f"vec{i}"] = _lu_solve(backend, A, b)
        out[f"mat{i}"] = _lu_solve(backend, A, B)
        out[f"solve{i}"] = np.linalg.solve(A, B) if backend == "numpy" else linalg.solve(A, B)
    return out


@case(1e-11)
def spd_solves(backend):
    """x = A^-1 b for SPD A (linalg.spd_solve: Cholesky), and for an indefinite one (its LU)."""
    rng = np.random.default_rng(13)
    out = {}
    for n in (2, 13, 26):
        G = rng.standard_normal((n, n))
        for name, A in (("spd", G @ G.T + n * np.eye(n)), ("indef", G + G.T + 0.5 * n * np.eye(n) - 0.6 * n * np.diag(np.arange(n) % 2))):
            b = rng.standard_normal(n)
            out[f"{name}{n}"] = np.linalg.solve(A, b) if backend == "numpy" else linalg.spd_solve(A, b)
    return out


# ============================================================ model/closure, model/kinematics
@case(1e-10)
def kinematics_along_the_semicircle(backend):
    """The six-bar at 12 instants of the semicircle, random joint rates (test_fast_backend's
    samples): the closure, Z, S, S_dot."""
    ref = semicircle()
    mech = load_mechanism()
    kin = Kinematics(mech, backend=backend)
    rng = np.random.default_rng(3)
    samples = []
    for t in np.sort(rng.uniform(0.0, ref.duration, 12)):
        q = ref.q(t)
        qd = ref.qd(t) + 0.5 * rng.standard_normal(kin.n_q)
        skip_model_draws(rng, mech)
        samples.append((q, qd))
    return kinematics_along(kin, samples)


@case(1e-10)
def kinematics_on_a_refined_mesh(backend):
    """The six-bar meshed twice as finely (more nodes on the same closure), near q*."""
    mech = load_mechanism(refine=2)
    kin = Kinematics(mech, backend=backend)
    rng = np.random.default_rng(4)
    samples = []
    for _ in range(10):
        samples.append((mech.q_star + 0.05 * rng.standard_normal(kin.n_q), rng.standard_normal(kin.n_q)))
        skip_model_draws(rng, mech)
    return kinematics_along(kin, samples)


@case(1e-10)
def kinematics_of_a_single_link(backend):
    """One grounded link (no loop: the closure is the driver alone), angles over +-3 rad."""
    mech = load_mechanism(SINGLE_LINK)
    kin = Kinematics(mech, backend=backend)
    rng = np.random.default_rng(5)
    samples = []
    for _ in range(10):
        samples.append((rng.uniform(-3, 3, 1), rng.standard_normal(1)))
        skip_model_draws(rng, mech)
    return kinematics_along(kin, samples)


@case(1e-10)
def closure_large_jumps_and_explicit_guess(backend):
    """Jumps of up to 0.45 rad from q* (continuation sub-steps), a zero jump, and a solve
    from an explicit guess: the same branch and the same z by both backends."""
    kin = Kinematics(load_mechanism(), backend=backend)
    ref = Kinematics(load_mechanism(), backend="numpy")     # the guesses: the same for both
    q0 = kin.mech.q_star
    out = {}
    for i, dq in enumerate(([0.45, 0.0, 0.0], [-0.3, 0.25, 0.1], [0.0, 0.0, 0.0])):
        q = q0 + np.array(dq)
        out[f"state{i}"] = kin.state(q).z
        out[f"solve{i}"] = kin.solve(q)
        z = ref.solve(q)
        out[f"guess{i}"] = kin.solve(q, z_guess=z + 1e-3)
    return out


@case(1e-10)
def closure_long_continuation(backend):
    """Jumps of 3 rad on every coordinate of the two-link arm (relative coordinate) and of
    2 rad on the six-bar's crank: many sub-steps with first-order predictions in between."""
    out = {}
    for name, mech, dq in (("arm", load_mechanism(DATA_DIR / "two_link_arm.yaml"), [3.0, -3.0]),
                           ("six_bar", load_mechanism(), [2.0, 0.0, 0.0])):
        kin = Kinematics(mech, backend=backend)
        q = mech.q_star + np.array(dq)
        st = kin.state(q)
        out[f"{name}_z"], out[f"{name}_Z"] = st.z, st.Z
        out[f"{name}_back"] = kin.solve(mech.q_star)          # without first order
        out[f"{name}_again"] = kin.state(q).z                 # from a warm start without it
    return out


# ============================================================ the test (after every case)
@pytest.mark.parametrize("name", sorted(CASES))
def test_backends_agree(name):
    f, tol = CASES[name]
    a, b = f("numpy"), f("numba")
    assert a.keys() == b.keys() and a
    worst = {k: rel(a[k], b[k]) for k in a}
    assert max(worst.values()) < tol, worst


def test_every_case_is_a_real_comparison():
    """A case must compute something that depends on the inputs (not constants)."""
    assert len(CASES) >= 6
    for name, (f, _) in CASES.items():
        out = f("numpy")
        assert all(np.all(np.isfinite(v)) for v in out.values()), name
        assert any(np.max(np.abs(v)) > 0 for v in out.values()), name
