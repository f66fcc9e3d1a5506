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
Every ``P`` the filter commits (after a prediction or a correction, on the
numpy path and on a compiled kernel's) is

* exactly symmetric (``P == P.T`` bit for bit), with a positive diagonal, and
* positive definite in floating point: its Cholesky factorisation (LAPACK
  ``dpotrf``) succeeds.

Cholesky's backward error is componentwise relative to ``sqrt(P_ii P_jj)``
(Demmel 1989), so this is a property of the *correlation* matrix
``C = D^-1 P D^-1`` (``D = diag(sqrt(P_ii))``), and it holds however far apart
the variances are (the six-bar's span ~10 orders of magnitude).  The smallest
eigenvalue of ``P`` itself is *not* a usable test: ``eigvalsh`` computes it
with an absolute error of order ``n eps max|P|``, so a covariance with
variances 1e-15 and 1e6 can show a "negative" eigenvalue of -3e-10 on one
CPU and +1e-14 on another.  A ``P`` that fails the check (round-off in the
Joseph form can do it once ``C`` itself is nearly singular) is repaired before
it is committed: ``C``'s eigenvalues are floored at :data:`CORR_EIG_FLOOR`
and ``P`` is rebuilt on its own variances (:func:`repair_covariance`); each
repair is counted in ``n_cov_repaired``.  A negative variance can therefore
never leave the filter (cf. robot_localization issue #388).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = [
    "ACCEPTED",
    "REJECTED_GATED",
    "REJECTED_NONFINITE",
    "REJECTED_SINGULAR",
    "ExtendedKalmanFilter",
    "FilterDivergedError",
    "LinearKalmanFilter",
    "UpdateResult",
    "chi2_gate",
    "is_cholesky_pd",
    "numerical_jacobian",
    "repair_covariance",
    "rk4_integrate",
    "rk4_step_transition",
    "rk4_transition_matrix",
]

ACCEPTED = "accepted"
REJECTED_NONFINITE = "nonfinite_measurement"
REJECTED_GATED = "gated"
REJECTED_SINGULAR = "singular_innovation_covariance"

_Q_MODES = ("continuous", "substep", "discrete")

#: relative tolerance for "symmetric" in covariance validation
SYM_RTOL = 1e-9
#: relative tolerance for "positive semi-definite":
#: smallest eigenvalue >= -PSD_RTOL * largest |eigenvalue|
PSD_RTOL = 1e-12
#: eigenvalue floor of the correlation matrix D^-1 P D^-1 in :func:`repair_covariance`
#: (a correlation of at most 1 - 5e-11 between any two state combinations)
CORR_EIG_FLOOR = 1e-10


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


def _finite(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).all())


def _fmt_shape(shape: tuple) -> str:
    inner = ", ".join(str(s) for s in shape)
    return "(" + inner + ("," if len(shape) == 1 else "") + ")"


def _as_vector(v: Any, n: int, name: str) -> np.ndarray:
    """Float vector of shape (n,); also accepts a column (n, 1)."""
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        if a.shape == (n, 1):
            a = a.reshape(n)
        else:
            raise ValueError(
                f"{name} must have shape ({n},), got {_fmt_shape(a.shape)}"
            )
    return a


def _as_matrix(m: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.shape != shape:
        raise ValueError(
            f"{name} must have shape {_fmt_shape(shape)}, got {_fmt_shape(a.shape)}"
        )
    return a


def _validate_cov(m: Any, n: int, name: str, *, psd_ok: bool) -> np.ndarray:
    """Validate a covariance: shape (n, n), finite, symmetric, PD (or PSD).

    Returns a symmetrised float copy.
    """
    a = np.array(_as_matrix(m, (n, n), name), dtype=float, copy=True)
    if not _finite(a):
        raise ValueError(f"{name} must be finite (contains NaN or inf)")
    scale = float(np.max(np.abs(a))) if a.size else 0.0
    asym = float(np.max(np.abs(a - a.T))) if a.size else 0.0
    if asym > SYM_RTOL * max(scale, np.finfo(float).tiny):
        raise ValueError(
            f"{name} must be symmetric: max |{name} - {name}^T| = {asym:.3g} "
            f"(max |{name}| = {scale:.3g})"
        )
    a = 0.5 * (a + a.T)
    if psd_ok:
        if scale == 0.0:
            return a
        w = np.linalg.eigvalsh(a)
        if w[0] < -PSD_RTOL * max(abs(w[-1]), abs(w[0])):
            raise ValueError(
                f"{name} must be positive semi-definite: smallest eigenvalue "
                f"{w[0]:.3g} < 0"
            )
    else:
        _, info = dpotrf(a, lower=1, clean=0)
        if info != 0:
            w0 = float(np.linalg.eigvalsh(a)[0])
            raise ValueError(
                f"{name} must be symmetric positive definite: Cholesky failed "
                f"(smallest eigenvalue {w0:.3g})"
            )
    return a


def is_cholesky_pd(P: np.ndarray) -> bool:
    """The covariance promise's test: ``dpotrf(P)`` succeeds (P PD in floating point)."""
    _, info = dpotrf(P, lower=1, clean=0, overwrite_a=0)
    return info == 0


def repair_covariance(P: np.ndarray, floor: float = CORR_EIG_FLOOR) -> np.ndarray:
    """Nearest-in-spirit PD covariance of a symmetric ``P`` that failed Cholesky.

    Works on the correlation matrix ``C = D^-1 P D^-1`` (``D = diag(sqrt(P_ii))``) so
    that small variances are not swamped by large ones: ``C = V diag(w) V^T`` with
    ``w <- max(w, floor)``, then ``P' = D C' D``, symmetrised exactly.  A non-positive
    variance (impossible, but round-off) is replaced by the smallest positive one (or
    1 if there is none) and decorrelated.  ``P'`` passes :func:`is_cholesky_pd`;
    every variance of ``P'`` is >= that of ``P`` up to round-off (a floor only adds).
    """
    P = 0.5 * (P + P.T)
    d2 = np.diagonal(P).copy()
    bad = ~(d2 > 0.0)
    if bad.all():
        d2[:] = 1.0
    elif bad.any():
        d2[bad] = d2[~bad].min()
    d = np.sqrt(d2)
    C = P / np.outer(d, d)
    C[bad, :] = 0.0
    C[:, bad] = 0.0
    np.fill_diagonal(C, 1.0)
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    w = np.maximum(w, floor)
    for k in range(8):  # the floor holds to round-off; grow it until Cholesky agrees
        Cr = (V * w) @ V.T
        Pr = Cr * np.outer(d, d)
        Pr = 0.5 * (Pr + Pr.T)
        if is_cholesky_pd(Pr):
            return Pr
        w = np.maximum(w, floor * 10.0 ** (k + 1))
    raise FloatingPointError("repair_covariance: no PD covariance found (P too far from PSD)")


def numerical_jacobian(
    f: Callable[[np.ndarray, Any], Any],
    x: Any,
    u: Any = None,
    eps: float | None = None,
) -> np.ndarray:
    """Central-difference Jacobian ``J[i, j] = d f_i / d x_j`` of ``f(x, u)``.

    Per-component step ``h_j = eps * max(|x_j|, 1)`` (default
    ``eps = machine_eps^(1/3) ~ 6e-6``, the optimum for central differences);
    the step actually used is the representable difference
    ``(x_j + h_j) - (x_j - h_j)``.  Truncation error O(h^2 f'''), round-off
    O(machine_eps |f| / h).  Costs ``2 * dim_x`` evaluations of ``f``.
    Used for eq. 12 when no analytic Jacobian is given.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {_fmt_shape(x.shape)}")
    if eps is None:
        eps = np.finfo(float).eps ** (1.0 / 3.0)
    if not (eps > 0.0 and math.isfinite(eps)):
        raise ValueError(f"eps must be a finite positive float, got {eps!r}")
    n = x.size
    xp = x.copy()
    J = None
    for j in range(n):
        xj = x[j]
        hj = eps * max(abs(xj), 1.0)
        xp[j] = xj + hj
        fp = np.array(f(xp, u), dtype=float, copy=True)
        xplus = xp[j]
        xp[j] = xj - hj
        fm = np.asarray(f(xp, u), dtype=float)
        xminus = xp[j]
        xp[j] = xj
        if J is None:
            if fp.ndim != 1 or fm.shape != fp.shape:
                raise ValueError(
                    f"f(x, u) must return a 1-D array, got shape {_fmt_shape(fp.shape)}"
                )
            J = np.empty((fp.size, n))
        J[:, j] = (fp - fm) / (xplus - xminus)
    if J is None:  # dim_x == 0
        J = np.empty((np.asarray(f(x, u)).size, 0))
    return J


def rk4_step_transition(A: np.ndarray, h: float) -> np.ndarray:
    """One RK4 step transition of the linear system ``xdot = A x``.

    ``Phi_h = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24`` (Horner form): this
    is exactly what one classic RK4 step of size ``h`` does to ``x``.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    hA = h * A
    T = hA * 0.25
    _add_identity(T, n)
    T = (hA * (1.0 / 3.0)) @ T
    _add_identity(T, n)
    T = (hA * 0.5) @ T
    _add_identity(T, n)
    T = hA @ T
    _add_identity(T, n)
    return T


def _add_identity(T: np.ndarray, n: int) -> None:
    T.ravel()[:: n + 1] += 1.0  # T is a fresh C-contiguous array: ravel is a view


def rk4_transition_matrix(A: np.ndarray, h: float, n_substeps: int) -> np.ndarray:
    """Transition over ``n_substeps`` RK4 steps of size ``h``: ``(Phi_h)^n``."""
    return np.linalg.matrix_power(rk4_step_transition(A, h), int(n_substeps))


def rk4_integrate(
    f: Callable[[np.ndarray, Any], Any],
    x: Any,
    u: Any,
    h: float,
    n_substeps: int,
) -> np.ndarray:
    """Classic RK4, ``n_substeps`` steps of size ``h``, ``u`` held constant (ZOH).

    Returns a new array; raises ``ValueError`` if ``f`` returns a wrong shape.
    """
    x = np.array(x, dtype=float, copy=True)
    shape = x.shape
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n_substeps):
        k1 = _fcall(f, x, u, shape)
        k2 = _fcall(f, x + hh * k1, u, shape)
        k3 = _fcall(f, x + hh * k2, u, shape)
        k4 = _fcall(f, x + h * k3, u, shape)
        s = k2 + k3  # new array: never modify what f returned (it may be cached)
        s *= 2.0
        s += k1
        s += k4
        s *= h6
        x += s
    return x


def _fcall(f, x, u, shape):
    k = f(x, u)
    if type(k) is not np.ndarray or k.dtype != np.float64:
        k = np.asarray(k, dtype=float)
    if k.shape != shape:
        raise ValueError(
            f"f(x, u) must return shape {_fmt_shape(shape)}, got {_fmt_shape(k.shape)}"
        )
    return k


def _check_nonneg_dt(dt: Any) -> float:
    try:
        dtf = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a finite float >= 0, got {dt!r}") from None
    if not (math.isfinite(dtf) and dtf >= 0.0):
        raise ValueError(f"dt must be a finite float >= 0, got {dt!r}")
    return dtf


def _check_substeps(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n_substeps must be an integer >= 1, got {n!r}")
    return int(n)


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


class LinearKalmanFilter:
    """Textbook discrete linear Kalman filter, written independently of the EKF.

    ``predict``: ``x = F x + B u``, ``P = F P F^T + Q`` (``Q`` discrete).
    ``update``: ``K = P H^T (H P H^T + R)^-1`` (``numpy.linalg.solve``),
    ``x = x + K (z - H x)`` and ``P = (I - K H) P`` (``form="standard"``) or
    the Joseph form (``form="joseph"``).  No validation, no symmetrisation:
    it is the reference, not a production filter.
    """

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0) -> None:
        self.dim_x, self.dim_z, self.dim_u = dim_x, dim_z, dim_u
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.R = np.eye(dim_z)
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.B = np.zeros((dim_x, dim_u))
        self.y = np.zeros(dim_z)
        self.S = np.zeros((dim_z, dim_z))
        self.K = np.zeros((dim_x, dim_z))

    def predict(self, u=None, F=None, Q=None, B=None) -> None:
        F = self.F if F is None else F
        Q = self.Q if Q is None else Q
        B = self.B if B is None else B
        x = np.dot(F, self.x)
        if u is not None:
            x = x + np.dot(B, u)
        self.x = x
        self.P = np.dot(np.dot(F, self.P), np.transpose(F)) + Q

    def update(self, z, H=None, R=None, form: str = "standard") -> None:
        H = self.H if H is None else H
        R = self.R if R is None else R
        PHt = np.dot(self.P, np.transpose(H))
        S = np.dot(H, PHt) + R
        K = np.transpose(np.linalg.solve(np.transpose(S), np.transpose(PHt)))
        y = np.asarray(z, dtype=float) - np.dot(H, self.x)
        self.x = self.x + np.dot(K, y)
        I_KH = np.eye(self.dim_x) - np.dot(K, H)
        if form == "standard":
            self.P = np.dot(I_KH, self.P)
        elif form == "joseph":
            self.P = np.dot(np.dot(I_KH, self.P), np.transpose(I_KH)) + np.dot(
                np.dot(K, R), np.transpose(K)
            )
        else:
            raise ValueError(f"form must be 'standard' or 'joseph', got {form!r}")
        self.y, self.S, self.K = y, S, K
