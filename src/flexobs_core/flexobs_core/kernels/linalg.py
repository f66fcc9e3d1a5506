"""The compiled backend's small dense linear algebra (the one LU of every kernel module).

- :func:`lu_factor`: in-place LU with partial pivoting, A = P L U (L unit lower, U upper in
  the same array, row swaps recorded in ``piv`` as LAPACK's getrf does); returns 0, or
  1 + the index of the first zero pivot (that column is then skipped: a singular matrix is
  reported, never divided by zero);
- :func:`lu_solve_vec` / :func:`lu_solve`: solve in place with those factors, one right-hand
  side (n,) or several (n x m);
- :func:`solve`: X = A^{-1} B on copies; :func:`spd_solve`: Cholesky for a symmetric positive
  definite A (LU when a pivot is <= 0).

The numpy reference of all of them is ``np.linalg.solve`` (LAPACK getrf/getrs): the results
agree to round-off (test_backend_agreement.py, cases ``lu_solves``, ``spd_solves``).  Written
as row loops over 1-d views so that LLVM vectorises the updates.  The solves skip a zero
multiplier's row update (outside the inner loop): the factors of the loop-closure Jacobian
and of the reduced model's matrices are sparse, and the observer's EKF interval ran 1.5x
slower without the skip; the factorisation does not (a branch there made the Newmark step's
dense LU 1.5x slower).
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels.jit import HAVE_NUMBA, njit  # noqa: F401


@njit
def lu_factor(A, piv):
    """In-place LU with partial pivoting (A = P L U); returns 0 or 1 + first zero pivot."""
    n = A.shape[0]
    info = 0
    for k in range(n):
        p = k
        amax = abs(A[k, k])
        for i in range(k + 1, n):
            v = abs(A[i, k])
            if v > amax:
                amax = v
                p = i
        piv[k] = p
        if amax == 0.0:
            if info == 0:
                info = k + 1
            continue
        if p != k:
            for j in range(n):
                t = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = t
        inv = 1.0 / A[k, k]
        rowk = A[k, k + 1:]      # 1-d row views: lets LLVM vectorise the update (2x faster)
        m = n - k - 1
        for i in range(k + 1, n):   # no "if f != 0" here: it made the Newmark step's dense
            f = A[i, k] * inv       # LU (n = 30) 1.5x slower (issue #15 measurements)
            A[i, k] = f
            rowi = A[i, k + 1:]
            for j in range(m):
                rowi[j] -= f * rowk[j]
    return info


@njit
def lu_solve_vec(LU, piv, b):
    """Solve (in place) with the factors of lu_factor, b of shape (n,)."""
    n = LU.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            t = b[k]
            b[k] = b[p]
            b[p] = t
    for i in range(n):
        s = b[i]
        row = LU[i]
        for k in range(i):
            s -= row[k] * b[k]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        row = LU[i]
        for k in range(i + 1, n):
            s -= row[k] * b[k]
        b[i] = s / row[i]


@njit
def lu_solve(LU, piv, B):
    """Solve (in place) with the factors of lu_factor, B of shape (n, m)."""
    n = LU.shape[0]
    m = B.shape[1]
    for k in range(n):
        p = piv[k]
        if p != k:
            for j in range(m):
                t = B[k, j]
                B[k, j] = B[p, j]
                B[p, j] = t
    for i in range(n):
        bi = B[i]
        for k in range(i):
            f = LU[i, k]
            if f != 0.0:
                bk = B[k]
                for j in range(m):
                    bi[j] -= f * bk[j]
    for i in range(n - 1, -1, -1):
        bi = B[i]
        for k in range(i + 1, n):
            f = LU[i, k]
            if f != 0.0:
                bk = B[k]
                for j in range(m):
                    bi[j] -= f * bk[j]
        inv = 1.0 / LU[i, i]
        for j in range(m):
            bi[j] *= inv


@njit
def solve(A, B):
    """X = A^{-1} B (B: n x k) for small A, on copies (see lu_factor)."""
    a = A.copy()
    piv = np.empty(a.shape[0], np.int64)
    lu_factor(a, piv)
    x = B.copy()
    lu_solve(a, piv, x)
    return x


@njit
def spd_solve(A, b):
    """x = A^{-1} b for a symmetric positive definite A (Cholesky); LU if a pivot is <= 0."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return solve(A, b.reshape((n, 1)).copy())[:, 0]
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    y = b.copy()
    for i in range(n):
        t = y[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = y[i]
        for k in range(i + 1, n):
            t -= L[k, i] * y[k]
        y[i] = t / L[i, i]
    return y
