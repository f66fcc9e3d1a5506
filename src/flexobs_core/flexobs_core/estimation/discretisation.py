"""Discretisation of the EKF's continuous model (paper eq. 10, eqs. 11-12's A): the numerical
Jacobian, classic RK4 of ``xdot = f(x, u)`` over ``n_substeps`` substeps, and RK4's transition
matrix (the degree-4 Taylor polynomial of ``A h``, raised to the substep count) with which the
covariance is propagated.  No physics: the functions take functions (or matrices).

The one numpy RK4 of the tree; two computations, not copies of one:

- :func:`rk4_integrate`: RK4 steps of a *nonlinear* f (the generic EKF, the reduced model's
  open-loop response ``reduction.reduced_model.integrate_reduced``); compiled twin for eq. 9:
  ``kernels/reduced_matrices.py:rk4_run``.
- :func:`rk4_step_transition`, :func:`rk4_transition_matrix`, :func:`rk4_affine`: what RK4
  does to a *linear* (frozen-coefficient) system: the transition polynomial, its power over the
  substeps (the covariance's Phi), and the state of the affine system x' = A x + b (the
  Observer's frozen eq. 9); compiled twins: ``kernels/observer_kernels.py``
  (``rk4_step_transition``, ``rk4_transition_matrix``, ``rk4_affine``).
For a linear f the two agree to round-off (test_kalman.py)."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from flexobs_core.estimation.covariance import _fmt_shape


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


def rk4_affine(A: np.ndarray, b: np.ndarray, x: np.ndarray, h: float, n_substeps: int) -> np.ndarray:
    """``n_substeps`` RK4 steps of size ``h`` of the affine system ``x' = A x + b`` (A, b
    constant: eq. 9 with its matrices frozen at the interval start, paper eq. 10): the one-step
    transition of the linear system on ``[x; 1]`` applied ``n_substeps`` times (n mat-vec
    products, cheaper than forming its power).  Returns a new array."""
    n = x.shape[0]
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[:n, n] = b
    T = rk4_step_transition(Aa, h)
    xa = np.empty(n + 1)
    xa[:n] = x
    xa[n] = 1.0
    for _ in range(int(n_substeps)):
        xa = T @ xa
    return xa[:n]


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
