"""Extended Kalman filter core (FilterPy-like), no physics, no ROS.

This module implements the estimator of Palomba, Richiedei, Trevisani (2018),
sec. 3.2, eqs. 10-15, with the multirate prediction of sec. 4.2: the
continuous-time model ``xdot = f(x, u)`` is integrated with classic RK4 in
``n_substeps`` substeps per measurement interval (the paper: 20 x 0.1 ms per
2 ms measurement), the measurements correct the state at the interval end.

The filter knows nothing about beams or mechanisms: it takes functions.

Notation (paper -> code)
------------------------
======================  =========================================
paper                   code
======================  =========================================
z (state)               ``x`` (shape ``(dim_x,)``)
y (measurement)         ``z`` (shape ``(dim_z,)``)
F~ (input)              ``u`` (anything, passed through to ``f``)
f, eq. 8 / f_d, eq. 10  ``f(x, u) -> xdot``, discretised by RK4
g, eq. 10               ``h(x) -> predicted measurement``
A, eq. 12               ``jac(x, u)`` or :func:`numerical_jacobian`
D, eq. 13               ``H_jac(x)``
P^zz                    ``P``
P^yy (eq. 13)           ``S``
K (eq. 14)              ``K``
======================  =========================================

Process-noise convention
------------------------
``ExtendedKalmanFilter.Q`` is, by default (``q_mode="continuous"``), the
*continuous-time* spectral density of the process noise (units: state^2 / s),
and the covariance added per measurement interval of length ``dt`` is
``Q_d = Q * dt`` (rectangular rule, added once after the propagation
``Phi P Phi^T``).  This keeps the tuning independent of the measurement rate
and of ``n_substeps``.  Two alternatives are selectable:

* ``q_mode="substep"``: same spectral density ``Q``, but the covariance is
  propagated substep by substep, ``P <- Phi_h P Phi_h^T + Q h`` (``n_substeps``
  times), so the noise injected early in the interval is also propagated by
  the dynamics (more accurate when ``|A| dt`` is not small, costs
  ``2 n_substeps`` matrix products instead of ~``log2 n_substeps``).
* ``q_mode="discrete"``: ``Q`` is the covariance added per ``predict`` call
  as is, whatever ``dt`` (the FilterPy / paper eq. 12 convention, where ``Q``
  belongs to the discrete-time model of eq. 10).

Argument checks and the covariance repair are in :mod:`.covariance`, the RK4 discretisation
and the numerical Jacobian in :mod:`.discretisation`.

Robustness
----------
Bad input never poisons ``x`` or ``P``: every new value is computed into a
temporary and committed only when finite.  Wrong shapes raise ``ValueError``
naming the argument and the expected shape; non-finite measurements and
measurements failing the NIS gate are rejected (counted, the state untouched);
a non-finite predicted or corrected state raises :class:`FilterDivergedError`
and sets ``diverged`` (further calls raise until :meth:`reset`).

The covariance promise
----------------------
Every ``P`` the filter commits is exactly symmetric, with a positive diagonal, and positive
definite in floating point (Cholesky succeeds); see :mod:`.covariance`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from flexobs_core.estimation.covariance import (
    _as_matrix,
    _as_vector,
    _finite,
    _fmt_shape,
    _validate_cov,
    is_cholesky_pd,
    repair_covariance,
)
from flexobs_core.estimation.discretisation import (
    _check_nonneg_dt,
    _check_substeps,
    numerical_jacobian,
    rk4_integrate,
    rk4_step_transition,
)

__all__ = [
    "ACCEPTED",
    "REJECTED_GATED",
    "REJECTED_NONFINITE",
    "REJECTED_SINGULAR",
    "ExtendedKalmanFilter",
    "FilterDivergedError",
    "UpdateResult",
    "chi2_gate",
]

ACCEPTED = "accepted"
REJECTED_NONFINITE = "nonfinite_measurement"
REJECTED_GATED = "gated"
REJECTED_SINGULAR = "singular_innovation_covariance"

_Q_MODES = ("continuous", "substep", "discrete")


class FilterDivergedError(RuntimeError):
    """The predicted or corrected state/covariance became non-finite.

    The filter keeps the last finite ``x`` and ``P`` and sets ``diverged``;
    it must be :meth:`ExtendedKalmanFilter.reset` before it is used again.
    """


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """Outcome of :meth:`ExtendedKalmanFilter.update`.

    ``accepted`` is True when the correction (eq. 14-15) was applied; ``reason``
    is one of :data:`ACCEPTED`, :data:`REJECTED_NONFINITE`,
    :data:`REJECTED_GATED`, :data:`REJECTED_SINGULAR`; ``nis`` is the
    normalised innovation squared ``y^T S^-1 y`` (NaN when not computed).
    The object is truthy iff the measurement was accepted.
    """

    accepted: bool
    reason: str
    nis: float = math.nan

    def __bool__(self) -> bool:
        return self.accepted


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


def chi2_gate(dim: int, prob: float = 0.999) -> float:
    """Chi-square quantile to use as NIS (squared Mahalanobis) gate.

    ``chi2_gate(dim_z, prob)`` is the NIS value that a consistent filter
    exceeds with probability ``1 - prob``, e.g. ``chi2_gate(1, 0.95) = 3.84``.
    """
    if isinstance(dim, bool) or int(dim) != dim or dim < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}")
    if not (0.0 < prob < 1.0):
        raise ValueError(f"prob must be in (0, 1), got {prob!r}")
    from scipy.stats import chi2  # local import: scipy.stats is slow to import

    return float(chi2.ppf(prob, int(dim)))


# ----------------------------------------------------------------------------
# Extended Kalman filter
# ----------------------------------------------------------------------------


class ExtendedKalmanFilter:
    """Multirate extended Kalman filter (paper sec. 3.2 and 4.2, eqs. 10-15).

    Parameters
    ----------
    dim_x, dim_z:
        state and measurement sizes.
    q_mode:
        meaning of ``Q``: ``"continuous"`` (default, spectral density,
        ``Q_d = Q dt``), ``"substep"`` (spectral density, ``Q h`` added at
        each RK4 substep) or ``"discrete"`` (``Q`` added per predict call).
        See the module docstring.
    x0, P0, Q, R:
        initial values (default zeros, identity, identity, identity).
    gate_threshold:
        NIS gate (``None`` = off); see :func:`chi2_gate`.
    jac_eps:
        relative step of :func:`numerical_jacobian` when ``jac`` is not given.

    Attributes
    ----------
    x, P, Q, R:
        validated on assignment (``ValueError`` on wrong shape, non-finite,
        asymmetric, non-PD ``P``/``R``, non-PSD ``Q``).  In-place edits of
        the returned arrays bypass validation.
    F, A:
        interval transition ``Phi`` and Jacobian ``A`` (eq. 12) of the last
        predict.
    y, S, K, nis, log_likelihood:
        innovation, its covariance (``P^yy``, eq. 13), gain (eq. 14), NIS and
        Gaussian log-likelihood of the last update that reached the
        innovation stage (gated updates set ``y``, ``S``, ``nis`` and leave
        ``K`` zero).
    x_prior, P_prior / x_post, P_post:
        copies after the last predict / accepted update.
    n_predict, n_update:
        number of predict intervals / *accepted* corrections.
    n_rejected_nan, n_rejected_gated, n_rejected_singular:
        rejected measurements by cause.
    n_cov_repaired:
        committed covariances that failed the covariance promise (module docstring)
        and were repaired by :func:`repair_covariance`.
    diverged:
        True after a :class:`FilterDivergedError`; cleared by :meth:`reset`.
    """

    def __init__(
        self,
        dim_x: int,
        dim_z: int,
        *,
        q_mode: str = "continuous",
        x0: Any = None,
        P0: Any = None,
        Q: Any = None,
        R: Any = None,
        gate_threshold: float | None = None,
        jac_eps: float | None = None,
    ) -> None:
        for name, v in (("dim_x", dim_x), ("dim_z", dim_z)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if q_mode not in _Q_MODES:
            raise ValueError(f"q_mode must be one of {_Q_MODES}, got {q_mode!r}")
        self.dim_x = int(dim_x)
        self.dim_z = int(dim_z)
        self.q_mode = q_mode
        self.jac_eps = jac_eps
        self._I = np.eye(self.dim_x)
        self.x = np.zeros(self.dim_x) if x0 is None else x0
        self.P = np.eye(self.dim_x) if P0 is None else P0
        self.Q = np.eye(self.dim_x) if Q is None else Q
        self.R = np.eye(self.dim_z) if R is None else R
        self.gate_threshold = gate_threshold
        self._reset_diagnostics()
        self.reset_counters()

    # -- validated attributes -------------------------------------------------

    @property
    def x(self) -> np.ndarray:
        """State estimate, shape ``(dim_x,)``."""
        return self._x

    @x.setter
    def x(self, value: Any) -> None:
        v = np.array(_as_vector(value, self.dim_x, "x"), dtype=float, copy=True)
        if not _finite(v):
            raise ValueError("x must be finite (contains NaN or inf)")
        self._x = v

    @property
    def P(self) -> np.ndarray:
        """State error covariance ``P^zz``, symmetric positive definite."""
        return self._P

    @P.setter
    def P(self, value: Any) -> None:
        self._P = _validate_cov(value, self.dim_x, "P", psd_ok=False)

    @property
    def Q(self) -> np.ndarray:
        """Process noise (see ``q_mode``), symmetric positive semi-definite."""
        return self._Q

    @Q.setter
    def Q(self, value: Any) -> None:
        self._Q = _validate_cov(value, self.dim_x, "Q", psd_ok=True)

    @property
    def R(self) -> np.ndarray:
        """Measurement noise covariance, symmetric positive definite."""
        return self._R

    @R.setter
    def R(self, value: Any) -> None:
        self._R = _validate_cov(value, self.dim_z, "R", psd_ok=False)

    @property
    def gate_threshold(self) -> float | None:
        """NIS gate: updates with ``nis > gate_threshold`` are rejected (None = off)."""
        return self._gate

    @gate_threshold.setter
    def gate_threshold(self, value: float | None) -> None:
        if value is not None:
            value = float(value)
            if not (value > 0.0):  # also rejects NaN; +inf is allowed (= off)
                raise ValueError(f"gate_threshold must be > 0 or None, got {value!r}")
        self._gate = value

    @property
    def log_likelihood(self) -> float:
        """Gaussian log-likelihood of the last innovation, ``log N(y; 0, S)``."""
        if self._chol_diag is None:
            return math.nan
        logdet = 2.0 * float(np.sum(np.log(self._chol_diag)))
        return -0.5 * (self.nis + logdet + self.dim_z * math.log(2.0 * math.pi))

    # -- state management ----------------------------------------------------

    def _reset_diagnostics(self) -> None:
        nx, nz = self.dim_x, self.dim_z
        self.F = np.eye(nx)
        self.A = np.zeros((nx, nx))
        self.y = np.zeros(nz)
        self.S = np.zeros((nz, nz))
        self.K = np.zeros((nx, nz))
        self.nis = math.nan
        self._chol_diag = None
        self.x_prior = self._x.copy()
        self.P_prior = self._P.copy()
        self.x_post = self._x.copy()
        self.P_post = self._P.copy()
        self.diverged = False

    def reset_counters(self) -> None:
        """Zero ``n_predict``, ``n_update`` and the rejection counters."""
        self.n_predict = 0
        self.n_update = 0
        self.n_rejected_nan = 0
        self.n_rejected_gated = 0
        self.n_rejected_singular = 0
        self.n_cov_repaired = 0

    def reset(self, x0: Any, P0: Any, *, clear_counters: bool = True) -> None:
        """Restart from ``x0``, ``P0`` (validated); clears ``diverged``."""
        x = np.array(_as_vector(x0, self.dim_x, "x0"), dtype=float, copy=True)
        if not _finite(x):
            raise ValueError("x0 must be finite (contains NaN or inf)")
        P = _validate_cov(P0, self.dim_x, "P0", psd_ok=False)
        self._x, self._P = x, P
        self._reset_diagnostics()
        if clear_counters:
            self.reset_counters()

    def _check_alive(self) -> None:
        if self.diverged:
            raise FilterDivergedError(
                "filter has diverged; call reset(x0, P0) before using it again"
            )

    def _keep_promise(self, P: np.ndarray) -> np.ndarray:
        """The covariance promise (module docstring) on a finite ``P`` about to be committed:
        returned as is when it passes Cholesky, else repaired and counted."""
        if is_cholesky_pd(P):
            return P
        self.n_cov_repaired += 1
        return repair_covariance(P)

    def _diverge(self, what: str) -> None:
        self.diverged = True
        raise FilterDivergedError(
            f"{what} became non-finite; x and P keep their last finite values"
        )

    def discrete_Q(self, dt: float | None) -> np.ndarray:
        """Process covariance added over an interval ``dt`` (per ``q_mode``)."""
        if self.q_mode == "discrete":
            return self._Q
        if dt is None:
            raise ValueError(f"dt is required with q_mode={self.q_mode!r}")
        return self._Q * _check_nonneg_dt(dt)

    # -- prediction (eqs. 11-12) ----------------------------------------------

    def predict(
        self,
        f: Callable[[np.ndarray, Any], Any],
        u: Any = None,
        dt: float = 0.0,
        n_substeps: int = 1,
        jac: Callable[[np.ndarray, Any], Any] | None = None,
        *,
        integrator: Callable[[np.ndarray, Any, float, int], Any] | None = None,
    ) -> None:
        """Multirate prediction over one measurement interval ``dt``.

        State (eq. 11): ``x <- f_d(x, u)``, with ``f_d`` = ``n_substeps``
        classic RK4 steps of size ``h = dt / n_substeps`` on ``xdot = f(x, u)``,
        ``u`` held constant over the interval.

        Covariance (eq. 12): ``A = df/dx`` at the interval start (``jac(x, u)``
        if given, else :func:`numerical_jacobian`), ``Phi_h`` = the RK4
        transition of the linearised system (:func:`rk4_step_transition`),
        ``Phi = Phi_h^n``, ``P <- Phi P Phi^T + Q_d`` (see ``q_mode``).

        ``integrator(x, u, h, n_substeps) -> x_new`` optionally replaces the
        built-in :func:`rk4_integrate` (e.g. a compiled RK4 of the same model:
        it should be classic RK4 with ZOH ``u`` for ``Phi`` to be its
        linearisation); ``f`` is then only used for the numerical Jacobian.

        ``dt == 0`` is a no-op.  Raises ``ValueError`` on bad arguments or
        wrong shapes returned by ``f`` / ``jac``, :class:`FilterDivergedError`
        if the predicted ``x`` or ``P`` is non-finite (nothing is committed).
        """
        self._check_alive()
        dt = _check_nonneg_dt(dt)
        n = _check_substeps(n_substeps)
        if dt == 0.0:
            return
        x0 = self._x
        nx = self.dim_x
        if jac is None:
            A = numerical_jacobian(f, x0, u, self.jac_eps)
            if A.shape != (nx, nx):
                raise ValueError(
                    f"f(x, u) must return shape ({nx},), got ({A.shape[0]},)"
                )
        else:
            A = _as_matrix(jac(x0, u), (nx, nx), "jac(x, u)")
        if not _finite(A):
            self._diverge("Jacobian A = df/dx (eq. 12)")
        h = dt / n
        if integrator is None:
            x_new = rk4_integrate(f, x0, u, h, n)
        else:
            x_new = np.array(
                _as_vector(integrator(x0.copy(), u, h, n), nx, "integrator(x, u, h, n)"),
                dtype=float,
                copy=True,
            )
        Phi_h = rk4_step_transition(A, h)
        if self.q_mode == "substep":
            Qh = self._Q * h
            P = self._P
            for _ in range(n):
                P = Phi_h @ P @ Phi_h.T + Qh
            Phi = np.linalg.matrix_power(Phi_h, n)
        else:
            Phi = np.linalg.matrix_power(Phi_h, n)
            P = Phi @ self._P @ Phi.T
            P += self.discrete_Q(dt)
        P = 0.5 * (P + P.T)
        self.commit_prediction(x_new, P, Phi, A)

    def predict_linear(
        self,
        F: Any,
        B: Any = None,
        u: Any = None,
        dt: float | None = None,
    ) -> None:
        """Linear prediction ``x <- F x + B u``, ``P <- F P F^T + Q_d``.

        ``Q_d`` per ``q_mode`` (``dt`` is required unless ``q_mode="discrete"``).
        """
        self._check_alive()
        nx = self.dim_x
        F = _as_matrix(F, (nx, nx), "F")
        Qd = self.discrete_Q(dt)
        x_new = F @ self._x
        if B is not None or u is not None:
            if B is None or u is None:
                raise ValueError("B and u must be given together")
            u = np.asarray(u, dtype=float)
            if u.ndim != 1:
                raise ValueError(f"u must be 1-D, got shape {_fmt_shape(u.shape)}")
            B = _as_matrix(B, (nx, u.size), "B")
            x_new = x_new + B @ u
        P = F @ self._P @ F.T + Qd
        P = 0.5 * (P + P.T)
        self.commit_prediction(x_new, P, F.copy())

    def commit_prediction(self, x_new: np.ndarray, P: np.ndarray, F: np.ndarray,
                          A: np.ndarray | None = None, checked: bool = False) -> None:
        """Commit a prediction computed elsewhere (here, or a compiled kernel of the same
        equations): ``x <- x_new``, ``P <- P`` (symmetric), ``F = Phi`` of the interval.
        Raises :class:`FilterDivergedError` if either is non-finite (nothing committed);
        ``checked``: the caller has already found both finite (a kernel's own check)."""
        self._check_alive()
        if not checked and not _finite(x_new):
            self._diverge("predicted state x")
        if not checked and not _finite(P):
            self._diverge("predicted covariance P")
        P = self._keep_promise(P)
        self._x, self._P = x_new, P
        self.F = F
        if A is not None:
            self.A = A
        self.x_prior = x_new.copy()
        self.P_prior = P.copy()
        self.n_predict += 1

    # -- correction (eqs. 13-15) ----------------------------------------------

    def update(
        self,
        z: Any,
        h: Callable[[np.ndarray], Any],
        H_jac: Callable[[np.ndarray], Any],
        R: Any = None,
        *,
        residual: Callable[[np.ndarray, np.ndarray], Any] | None = None,
        rows: np.ndarray | None = None,
    ) -> UpdateResult:
        """Measurement correction.

        ``D = H_jac(x)`` (eq. 13), innovation ``y = z - h(x)`` (or
        ``residual(z, h(x))``, e.g. to wrap angles), ``S = D P D^T + R``
        (``P^yy``, eq. 13), ``K = P D^T S^-1`` via Cholesky of ``S``,
        ``x <- x + K y`` (eq. 14) and the Joseph form of eq. 15,
        ``P <- (I - K D) P (I - K D)^T + K R K^T`` (symmetrised), which keeps
        ``P`` symmetric positive definite where ``P - K S K^T`` can lose it.

        ``R`` overrides ``self.R`` for this call (validated).  ``rows`` (indices into the
        measurement vector): a correction with only those rows of h, H_jac and R (a message
        carrying a subset of the sensors); ``z`` then has ``len(rows)`` values.  Returns an
        :class:`UpdateResult`; a non-finite ``z`` or ``nis > gate_threshold``
        or a non-PD ``S`` skip the correction (``x`` and ``P`` untouched) and
        increment ``n_rejected_nan`` / ``n_rejected_gated`` /
        ``n_rejected_singular``.
        """
        self._check_alive()
        nx, nz = self.dim_x, self.dim_z
        R = self._R if R is None else _validate_cov(R, nz, "R", psd_ok=False)
        if rows is not None:
            rows = np.asarray(rows, dtype=int)
            R = R[np.ix_(rows, rows)]
        z = _as_vector(z, nz if rows is None else len(rows), "z")
        if not _finite(z):
            self.n_rejected_nan += 1
            return UpdateResult(False, REJECTED_NONFINITE)
        x, P = self._x, self._P
        hx = _as_vector(h(x), nz, "h(x)")
        if not _finite(hx):
            raise ValueError("h(x) returned non-finite values for a finite x")
        D = _as_matrix(H_jac(x), (nz, nx), "H_jac(x)")
        if rows is not None:
            hx, D = hx[rows], D[rows]
        if not _finite(D):
            raise ValueError("H_jac(x) returned non-finite values for a finite x")
        if residual is None:
            y = z - hx
        else:
            y = _as_vector(residual(z, hx), nz, "residual(z, h(x))")
        PDt = P @ D.T
        S = D @ PDt
        S += R
        S = 0.5 * (S + S.T)
        c, info = dpotrf(S, lower=1, clean=0)
        if info != 0:
            self.n_rejected_singular += 1
            return UpdateResult(False, REJECTED_SINGULAR)
        Sinv_y, _ = dpotrs(c, y, lower=1)
        nis = float(y @ Sinv_y)
        gate = self._gate
        if gate is not None and not (nis <= gate):
            return self.record_correction(y, S, np.diagonal(c).copy(), nis)
        Kt, _ = dpotrs(c, PDt.T, lower=1)  # S^-1 D P = K^T  (S, P symmetric)
        K = Kt.T
        x_new = x + K @ y
        IKD = self._I - K @ D
        P_new = IKD @ P @ IKD.T
        P_new += K @ R @ Kt
        P_new = 0.5 * (P_new + P_new.T)
        return self.record_correction(y, S, np.diagonal(c).copy(), nis, K, x_new, P_new)

    def record_correction(self, y: np.ndarray, S: np.ndarray, chol_diag: np.ndarray, nis: float,
                          K: np.ndarray | None = None, x_new: np.ndarray | None = None,
                          P_new: np.ndarray | None = None, checked: bool = False) -> UpdateResult:
        """Commit a correction computed elsewhere (here, or a compiled kernel of the same
        equations): innovation ``y``, its covariance ``S`` and Cholesky diagonal, the NIS;
        ``K is None`` means the gate rejected it (counted, state untouched), else
        ``x <- x_new``, ``P <- P_new`` (:class:`FilterDivergedError` if non-finite;
        ``checked``: the caller has already found both finite)."""
        self.y, self.S, self.nis = y, S, float(nis)
        self._chol_diag = chol_diag  # for the lazy log_likelihood
        if K is None:
            self.K = np.zeros((self.dim_x, self.dim_z))
            self.n_rejected_gated += 1
            return UpdateResult(False, REJECTED_GATED, self.nis)
        self.K = K
        if not checked and not _finite(x_new):
            self._diverge("corrected state x")
        if not checked and not _finite(P_new):
            self._diverge("corrected covariance P")
        P_new = self._keep_promise(P_new)
        self._x, self._P = x_new, P_new
        self.x_post = x_new.copy()
        self.P_post = P_new.copy()
        self.n_update += 1
        return UpdateResult(True, ACCEPTED, self.nis)


# ----------------------------------------------------------------------------
# Textbook linear Kalman filter (independent implementation, for cross-checks)
# ----------------------------------------------------------------------------
