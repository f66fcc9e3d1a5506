"""Covariance checks and repair of the EKF (the covariance promise of :mod:`.kalman`): argument
validation of vectors, matrices and covariances, the Cholesky test of positive definiteness
and :func:`repair_covariance` (the eigenvalue floor of the correlation matrix).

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

from typing import Any

import numpy as np
from scipy.linalg.lapack import dpotrf

#: relative tolerance for "symmetric" in covariance validation
SYM_RTOL = 1e-9


#: relative tolerance for "positive semi-definite":
#: smallest eigenvalue >= -PSD_RTOL * largest |eigenvalue|
PSD_RTOL = 1e-12


#: eigenvalue floor of the correlation matrix D^-1 P D^-1 in :func:`repair_covariance`
#: (a correlation of at most 1 - 5e-11 between any two state combinations)
CORR_EIG_FLOOR = 1e-10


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
