"""The one agreement suite of the two backends (py-pde style): every compiled twin against its
numpy reference.

``CASES`` is a registry: a case is a function ``case(backend) -> {name: array}`` computing some
quantities with ``backend`` ("numpy" or "numba"), registered with ``@case(tol)``; the one test,
parametrised over the cases, computes each case with both backends and asserts, per returned
array, the relative difference max |a - b| / max |a| < tol.  A case builds its own inputs
(seeded), so both backends see exactly the same ones.

To add a case: write ``@case(tol)\ndef name(backend): ... return {...}`` below (one section per
folder of the numpy reference), with the reason of its tolerance in the docstring.  The test is
at the end of the file (the registry is complete when its parametrisation is read).

Tolerances: the loop closure is solved to max |Phi| < 1e-12 by both backends, which reach it by
different round-off (and, on a warm start, possibly a different number of chord or Newton
iterations), so a few 1e-12 relative is the floor of everything derived from z (the kinematics cases: bound
1e-10, a factor ~30 for other CPUs/BLAS; the LU cases compare with LAPACK, np.linalg.solve, on
matrices of condition number <= ~1e3: round-off ~1e-13, bound 1e-11).  The EKF's
q columns of A are forward differences with a 1e-7 step of two different vector forms of
eq. 9 (~1e-9 relative), and the numpy Observer differences the curvatures in q with a 1e-6
step through loop-closure solves (~3e-7 in D's q columns): the observer cases are bounded at
1e-9 ... 1e-6 accordingly (each case says which).  An expensive computation shared by several
cases (a prediction, a noisy run) is cached per backend (``functools.lru_cache``): its arrays
are not modified by the cases.
"""
import copy
import functools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from flexobs_core.estimation import discretisation  # noqa: E402
from flexobs_core.estimation.config import EstimatorConfig, make_core_observer  # noqa: E402
from flexobs_core.estimation.observer import Observer, ObserverConfig, make_observer  # noqa: E402
from flexobs_core.kernels import linalg  # noqa: E402
from flexobs_core.kernels import observer_kernels as ok  # noqa: E402
from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.model.kinematics import Kinematics  # noqa: E402
from flexobs_core.model.mechanism import DATA_DIR, load_mechanism  # noqa: E402
from flexobs_core.reduction.reduced_model import ReducedModel, integrate_reduced  # noqa: E402
from flexobs_core.simulation.trajectory import ReferenceMotion  # noqa: E402
from flexobs_core.studies.study import run_study  # noqa: E402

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


SPIN = str(DATA_DIR / "spin_up_beam.yaml")
OBSERVER_BACKEND = {"numpy": "python", "numba": "numba"}    # the Observer's names of the two


@functools.lru_cache(maxsize=None)
def six_bar_full():
    """The six-bar's full model (default backend: the reduced models' own input)."""
    return FullModel()


@functools.lru_cache(maxsize=None)
def spin_beam_full():
    return FullModel(SPIN)


@functools.lru_cache(maxsize=None)
def spin_beam_reduced():
    """The spin-up beam's reduced model with K~_G (issue #21), shared by both observers."""
    return ReducedModel(spin_beam_full(), backend="numba", geometric_stiffness=True)


@functools.lru_cache(maxsize=None)
def mid_motion_observers():
    """{backend: Observer} on one reduced model (the six-bar's), the numpy one run 0.4 s into
    the semicircle (a realistic x, P mid-motion)."""
    py = make_observer("reduced", config=ObserverConfig(backend="python"))
    run_study(py, duration=0.4, settle=0.0, seed=3)
    nb = Observer(py.model, ObserverConfig(backend="numba"))
    assert (py.backend, nb.backend) == ("python", "numba")
    return {"numpy": py, "numba": nb}


def observer_twin(backend, **cfg):
    """A copy of the mid-motion observer of ``backend`` in the numpy one's filter state (with
    optional config changes), its Jacobian memos cleared."""
    obs = mid_motion_observers()
    py0 = obs["numpy"]
    o = copy.deepcopy(obs[backend])
    for k, v in cfg.items():
        setattr(o.cfg, k, v)
    o.t = py0.t
    o._Aq = o._Dq = o._Aq_t = o._Dq_t = None
    o.ekf._x, o.ekf._P = py0.ekf._x.copy(), py0.ekf._P.copy()
    return o


def pick(d: dict, *keys) -> dict:
    return {k: d[k] for k in keys}


# ============================================================ estimation/discretisation (eq. 10)
def _linear_system():
    """A damped oscillator-like 21 x 21 system (the six-bar EKF's augmented size 2r + 1) with
    omega h ~ 0.3, a forcing b and a state x."""
    rng = np.random.default_rng(21)
    n = 21
    A = rng.standard_normal((n, n)) * 300.0 - 50.0 * np.eye(n)
    return A, rng.standard_normal(n), rng.standard_normal(n)


@case(1e-12)
def rk4_of_a_linear_system(backend):
    """discretisation.rk4_step_transition, rk4_transition_matrix (20 substeps), rk4_affine
    against observer_kernels' twins: the same arithmetic in another order (round-off ~1e-15
    relative per product; bound 1e-12 for other BLAS kernels)."""
    A, b, x = _linear_system()
    h, n = 1e-4, 20
    mod = discretisation if backend == "numpy" else ok
    return {"step": mod.rk4_step_transition(A, h), "power": mod.rk4_transition_matrix(A, h, n),
            "affine": mod.rk4_affine(A, b, x, h, n)}


@functools.lru_cache(maxsize=None)
def _reduced_rk4_run(backend):
    """integrate_reduced (RK4 of eq. 9, 0.1 ms steps) over 50 ms of the semicircle's computed
    torques from rest: discretisation.rk4_integrate on ReducedModel.rhs vs
    reduced_matrices.rk4_run."""
    full = six_bar_full()
    ref = ReferenceMotion(full, dt_grid=2e-2)
    red = ReducedModel(full, backend=backend)
    _, P, Pd = integrate_reduced(red, ref.torque, 0.05, ref.q(0.0), h=1e-4, sample_dt=2e-3)
    nq = red.n_q
    return {"q": P[:, :nq], "q_dot": Pd[:, :nq], "u": P[:, nq:], "u_dot": Pd[:, nq:]}


@case(1e-10)
def reduced_rk4_run_configuration(backend):
    """The run's q: each step's accelerations agree to the closure's ~1e-12, twice integrated
    over 500 steps (measured 1.1e-12: bound 1e-10)."""
    return pick(_reduced_rk4_run(backend), "q")


@case(1e-6)
def reduced_rk4_run_elastic_and_rates(backend):
    """The run's elastic coordinates [u_m; eta], their rates and q_dot, each relative to its
    own size (the motion starts from rest: all small at 50 ms): the elastic accelerations are
    omega^2 u against the rigid motion's inertia loads, in two vector forms of eq. 9 (the numpy
    solve of the assembled M~, C~, K~ and reduced_matrices.accel), so the closure's ~1e-12 of
    the rigid scale is ~1e-9 of theirs a step.  Measured 1.1e-7 (u), 2e-8 (q_dot) over the 500
    steps: bound 1e-6."""
    return pick(_reduced_rk4_run(backend), "q_dot", "u", "u_dot")


# ============================================================ reduction/reduced_model (eq. 7)
@case(1e-11)
def reduced_matrices_random_states(backend):
    """M~, C~, K~, F~ (n_interior = 5) at 3 random states around q* (test_reduction's draws):
    the superelement products of ReducedModel._core/_Ct_fast vs reduced_matrices.evaluate /
    combine, both from the loop closure (1e-12): bound 1e-11 relative to each matrix."""
    full = six_bar_full()
    red = ReducedModel(full, n_interior=5, backend=backend)
    rng = np.random.default_rng(3)
    out = {}
    for i in range(3):
        q, qd = full.mech.q_star + 0.3 * rng.standard_normal(full.n_q), rng.standard_normal(full.n_q)
        for name, m in zip("MCKF", red.matrices(q, qd), strict=True):
            out[f"{name}{i}"] = m
    return out


@case(1e-12)
def reduced_geometric_stiffness(backend):
    """K~ with K~_G (issue #21) of the spin-up beam at q = 0.4, q_dot = 3: ReducedGeometric.matrix
    vs reduced_geometric_kernels.geometric (a single link: no loop, the closure is exact)."""
    red = ReducedModel(spin_beam_full(), backend=backend, geometric_stiffness=True)
    return {"K": red.matrices(np.array([0.4]), np.array([3.0]))[2]}


# ============================================================ estimation/observer (eqs. 10-15)
@functools.lru_cache(maxsize=None)
def _prediction(backend):
    o = observer_twin(backend)
    o.predict(2e-3, np.array([0.8, -0.3, 0.2]))
    return {"x": o.ekf.x, "P": o.ekf.P, "F": o.ekf.F, "Q": o.ekf.Q, "Aq": o._Aq}


@case(1e-9)
def observer_prediction_state(backend):
    """One 2 ms prediction mid-motion (Observer.predict vs observer_kernels.predict): the state
    and Q_d (exact columns of A: the closure's round-off)."""
    return pick(_prediction(backend), "x", "Q")


@case(1e-7)
def observer_prediction_covariance(backend):
    """The same prediction's P and transition F (through A's forward-difference q columns)."""
    return pick(_prediction(backend), "P", "F")


@case(1e-6)
def observer_prediction_q_columns(backend):
    """The same prediction's q columns of A: forward differences (step 1e-7) of two vector
    forms of eq. 9, whose ~1e-12 agreement is divided by the step (measured 1.4e-8 of the
    largest entry; bound 1e-6 as before the move)."""
    return pick(_prediction(backend), "Aq")


@functools.lru_cache(maxsize=None)
def _cached_columns(backend):
    o = observer_twin(backend, torque_filter_hz=50.0, jacobian_refresh=5)
    for _ in range(3):
        o.predict(2e-3, np.array([0.5, 0.1, -0.2]))
        o.t += 2e-3
    return {"P": o.ekf.P, "Q": o.ekf.Q, "Aq_t": np.array([o._Aq_t])}


@case(1e-7)
def observer_cached_q_columns_covariance(backend):
    """Three intervals inside the refresh period (the cached q columns on both paths), the
    torque low-pass on: P."""
    return pick(_cached_columns(backend), "P")


@case(1e-9)
def observer_cached_q_columns_noise(backend):
    """The same three intervals: Q_d scaled by the torque low-pass."""
    return pick(_cached_columns(backend), "Q")


@case(1e-300)
def observer_refresh_schedule(backend):
    """The same three intervals: the q columns were last refreshed at the same filter time
    (bitwise: tol 1e-300 admits no difference)."""
    return pick(_cached_columns(backend), "Aq_t")


@functools.lru_cache(maxsize=None)
def _correction(backend):
    py = observer_twin("numpy")
    y = py.g(py.ekf.x) + np.array([1e-4, -2e-4, 3e-4, 1e-3, -1e-3, 5e-4])
    o = observer_twin(backend)
    x0 = o.ekf.x.copy()
    r = o.update(y)
    assert r.accepted
    return {"nis": np.array([r.nis]), "P": o.ekf.P, "S": o.ekf.S, "K": o.ekf.K, "dx": o.ekf.x - x0}


@case(1e-8)
def observer_correction_covariance(backend):
    """One full correction mid-motion (Observer.update vs observer_kernels.update): NIS, P, S."""
    return pick(_correction(backend), "nis", "P", "S")


@case(1e-7)
def observer_correction_gain(backend):
    """The same correction's gain K and the correction K y itself (measured 1.9e-8 of the
    correction, K 3.8e-8, on both OpenBLAS kernels: through D's q columns)."""
    return pick(_correction(backend), "K", "dx")


@case(1e-8)
def observer_gated_correction(backend):
    """A correction rejected by a tiny NIS gate: the NIS both backends computed."""
    o = observer_twin(backend)
    o.ekf.gate_threshold = 1e-6
    py = observer_twin("numpy")
    r = o.update(py.g(py.ekf.x) + 1e-3)
    assert not r.accepted
    return {"nis": np.array([r.nis])}


@functools.lru_cache(maxsize=None)
def _scaled_torque_noise(backend):
    py0 = mid_motion_observers()["numpy"]
    out = {}
    for scale in (0.05, 0.0):
        o = Observer(py0.model, ObserverConfig(backend=OBSERVER_BACKEND[backend],
                                               torque_sigma_scale=scale))
        o.reset(py0.t, py0.ekf.x[:3])
        o.ekf._x, o.ekf._P = py0.ekf.x.copy(), py0.ekf.P.copy()
        o.predict(2e-3, np.array([0.8, -0.3, 0.2]))
        out[f"Q{scale}"], out[f"P{scale}"] = o.ekf.Q, o.ekf.P
    return out


@case(1e-9)
def observer_torque_sigma_scale_noise(backend):
    """ObserverConfig.torque_sigma_scale 0.05 and 0 (the applied-torque input): Q_d."""
    return pick(_scaled_torque_noise(backend), "Q0.05", "Q0.0")


@case(1e-7)
def observer_torque_sigma_scale_covariance(backend):
    """The same predictions' P."""
    return pick(_scaled_torque_noise(backend), "P0.05", "P0.0")


@functools.lru_cache(maxsize=None)
def _noisy_run(backend):
    o = make_observer("reduced", config=ObserverConfig(backend=OBSERVER_BACKEND[backend]))
    return run_study(o, duration=1.0, settle=0.0, seed=1)


@case(1e-7)
def observer_noisy_run_estimates(backend):
    """1 s of the semicircle, noise on: q, q_dot, the tip's elastic state throughout."""
    res = _noisy_run(backend)
    return {k: np.asarray(res.est[k]) for k in ("q", "q_dot", "tip_elastic", "tip_elastic_velocity")}


@case(1e-6)
def observer_noisy_run_nis(backend):
    """The same run's NIS, each sample relative to itself (one key a sample), and where it is
    not finite (the same samples)."""
    nis = np.asarray(_noisy_run(backend).nis, float)
    out = {f"nis{i:04d}": np.array([v]) for i, v in enumerate(nis) if np.isfinite(v)}
    out["finite"] = np.isfinite(nis).astype(float)
    return out


@functools.lru_cache(maxsize=None)
def _subset_updates(backend):
    """test_estimation_async's set-up: the estimator's default observer (numba) and a numpy
    one, 1.3 ms predicted from rest, then corrections with three subsets of the rows."""
    nb = make_core_observer(EstimatorConfig())
    o = nb if backend == "numba" else make_observer(
        "reduced", None, EstimatorConfig(backend="python").observer_config())
    q0 = np.asarray(nb.full.mech.q_star, float)
    for ob in {id(nb): nb, id(o): o}.values():
        ob.reset(0.0, q0)
        ob.time_update(1.3e-3, np.array([0.5, -0.2, 0.05]))
    y = nb.g(nb.ekf.x) + np.array([2e-3, -1e-3, 3e-3, 1e-3, -2e-3, 5e-4])
    out = {}
    for rows in ([0, 1, 2], [3, 4, 5], [1, 4]):
        a = copy.deepcopy(o)
        r = a.update(y, rows)
        assert r.accepted
        out[f"nis{rows}"], out[f"dx{rows}"] = np.array([r.nis]), a.ekf.x - o.ekf.x
    return out


@case(1e-6)
def observer_subset_update_nis(backend):
    """Observer.update with a subset of the rows (one sensor's message): NIS."""
    return {k: v for k, v in _subset_updates(backend).items() if k.startswith("nis")}


@case(1e-7)
def observer_subset_update_correction(backend):
    """The same corrections of the state (through D's q columns: the numpy path's ~3e-7
    relative there, damped in K y)."""
    return {k: v for k, v in _subset_updates(backend).items() if k.startswith("dx")}


@functools.lru_cache(maxsize=None)
def _spin_prediction(backend):
    """test_reduced_geometric's pair: the spin-up beam's observer spinning at 2.5 rad/s, one 2 ms
    prediction; then again from the same state with the numpy observer's q columns."""
    red = spin_beam_reduced()
    o = Observer(red, ObserverConfig(backend=OBSERVER_BACKEND[backend]))
    o.reset(0.0, red.q_star)
    rng = np.random.default_rng(2)
    z = np.zeros(2 * red.r)
    z[0], z[red.r] = 0.3, 2.5
    z[1:red.r] = 0.05 * rng.standard_normal(red.r - 1)
    z[red.r + 1:] = 0.05 * rng.standard_normal(red.r - 1)
    P0 = np.diag(np.full(2 * red.r, 1e-4))
    tau = np.array([0.3])
    o.ekf._x, o.ekf._P = z.copy(), P0.copy()
    o.predict(2e-3, tau)
    out = {"Aq": o._Aq.copy(), "x1": o.ekf.x}
    o._Aq = _spin_prediction("numpy")["Aq"].copy() if backend == "numba" else o._Aq
    o.ekf._x, o.ekf._P = z.copy(), P0.copy()
    o.predict(2e-3, tau)                    # the same filter time: the cached q columns
    out.update(x2=o.ekf.x, F2=o.ekf.F, P2=o.ekf.P)
    return out


@case(1e-3)
def observer_geometric_q_columns(backend):
    """With K~_G (issue #21): A's q columns on the stiff spinning beam (forward differences of
    two vector forms whose 1e-11 agreement is 1e-4 of a column here)."""
    return pick(_spin_prediction(backend), "Aq")


@case(1e-9)
def observer_geometric_prediction(backend):
    """With K~_G: the predicted state, then (the same q columns) state and transition."""
    return pick(_spin_prediction(backend), "x1", "x2", "F2")


@case(1e-8)
def observer_geometric_covariance(backend):
    """With K~_G, the same q columns: the predicted covariance."""
    return pick(_spin_prediction(backend), "P2")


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


# ============================================================ the test (after every case: CASES is full)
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
