"""The compiled twin of ``model/closure.py:LoopClosure``: eq. 1's loop closure Phi(z, q) = 0.

One kernel set for every caller (the full model's ``Kinematics`` through ``fast_kernels``, the
Newmark steps of the truth, the reduced model and the observer through ``reduction_kernels``):

- the closure's structure is one tuple ``cs = (t_pair, t_link, t_s, t_sign, const, drv_link,
  drv_ref)`` (the arrays of ``LoopClosure``; each caller slices it from its own pack);
- :func:`residual`, :func:`jacobian`: Phi(z, q) and Phi_z (rows as ``LoopClosure``);
- :func:`solve`: the warm-started solve, step for step the algorithm of ``LoopClosure.solve``
  (continuation in <= 0.2 rad sub-steps, at most 64; first-order prediction z + Z dq while a
  first-order warm start is valid, optionally chord iterations with its stored LU of Phi_z,
  then Newton);
- :func:`first_order`: Phi_z, its LU and Z = dz/dq = Phi_z^{-1} E at a solution;
  :func:`solve_state` = solve + first_order + store the warm start;
- :func:`convective`: Phi_z^{-1} c(za, zb), the second derivative z_qq[a, b] (for S_dot q_dot
  and eq. 7's S_dot terms).

The warm start is one float array W that the kernels update in place (so an observer's deep
copy of its model keeps it, and the kernels take one argument):
W = [flag, q (n_q), z (n_z), Z (n_z n_q), LU of Phi_z (n_z^2), pivots (n_z, as floats)];
flag 1: Z and LU belong to (q, z); flag 0: only (q, z) (after a solve without first order).
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels.jit import HAVE_NUMBA, njit, njit_internal  # noqa: F401
from flexobs_core.kernels.linalg import lu_factor, lu_solve, lu_solve_vec

# status codes of the closure kernels
OK, NOT_CONVERGED, SINGULAR, INVALID = 0, 1, 2, 3
#: continuation: sub-steps of at most STEP rad, at most MAX_CONTINUATION of them (a jump of more
#: than 12.8 rad, a diverged state, fails in bounded time); chord iterations start below CHORD_RES
STEP, MAX_CONTINUATION, CHORD_ITER, CHORD_RES = 0.2, 64, 4, 1e-3


def warm_size(nq: int, nz: int) -> int:
    """Length of the warm-start array W (module docstring)."""
    return 1 + nq + nz + nz * nq + nz * nz + nz


def warm_init(q: np.ndarray, z: np.ndarray) -> np.ndarray:
    """A warm start at the solution (q, z), without first order (flag 0)."""
    nq, nz = q.shape[0], z.shape[0]
    W = np.zeros(warm_size(nq, nz))
    W[1:1 + nq] = q
    W[1 + nq:1 + nq + nz] = z
    return W


@njit_internal
def warm_views(W, nq, nz):
    """(q, z, Z, LU, piv) views into W (piv as floats)."""
    o = 1
    wq = W[o:o + nq]
    o += nq
    wz = W[o:o + nz]
    o += nz
    wZ = W[o:o + nz * nq].reshape((nz, nq))
    o += nz * nq
    wLU = W[o:o + nz * nz].reshape((nz, nz))
    o += nz * nz
    return wq, wz, wZ, wLU, W[o:o + nz]


@njit_internal
def store(W, q, z, Z, LU, piv, first_order):
    """Record the solution (q, z) in W, with Z and the LU of Phi_z when first_order."""
    wq, wz, wZ, wLU, wpiv = warm_views(W, q.shape[0], z.shape[0])
    wq[:] = q
    wz[:] = z
    if first_order:
        wZ[:, :] = Z
        wLU[:, :] = LU
        for i in range(piv.shape[0]):
            wpiv[i] = piv[i]
        W[0] = 1.0
    else:
        W[0] = 0.0


@njit_internal
def link_trig(z, cz, sz):
    """cos, sin of every link angle z[3 l + 2] into cz, sz."""
    for ln in range(cz.shape[0]):
        cz[ln] = math.cos(z[3 * ln + 2])
        sz[ln] = math.sin(z[3 * ln + 2])


@njit_internal
def residual(z, q, cs, cz, sz, r):
    """Phi(z, q) into r (rows as LoopClosure.residual); cz, sz = cos, sin of link angles."""
    tp, tl, ts, tg, const, dl, dr = cs
    n2 = const.shape[0]
    for i in range(n2):
        r[i] = 0.0
    for t in range(tp.shape[0]):
        ln = tl[t]
        r[2 * tp[t]] += tg[t] * (z[3 * ln] + ts[t] * cz[ln])
        r[2 * tp[t] + 1] += tg[t] * (z[3 * ln + 1] + ts[t] * sz[ln])
    for i in range(n2):
        r[i] += const[i]
    for k in range(dl.shape[0]):
        v = z[3 * dl[k] + 2]
        if dr[k] >= 0:
            v -= z[3 * dr[k] + 2]
        r[n2 + k] = v - q[k]


@njit_internal
def jacobian(cs, cz, sz, J):
    """Phi_z into J (n_z x n_z); cz, sz = cos, sin of the link angles."""
    tp, tl, ts, tg, const, dl, dr = cs
    n2 = const.shape[0]
    J[:, :] = 0.0
    for t in range(tp.shape[0]):
        ln = tl[t]
        p = tp[t]
        J[2 * p, 3 * ln] += tg[t]
        J[2 * p + 1, 3 * ln + 1] += tg[t]
        J[2 * p, 3 * ln + 2] += -tg[t] * ts[t] * sz[ln]
        J[2 * p + 1, 3 * ln + 2] += tg[t] * ts[t] * cz[ln]
    for k in range(dl.shape[0]):
        J[n2 + k, 3 * dl[k] + 2] = 1.0
        if dr[k] >= 0:
            J[n2 + k, 3 * dr[k] + 2] = -1.0


@njit_internal
def _maxabs(r):
    m = 0.0
    for i in range(r.shape[0]):
        v = abs(r[i])
        if not v <= m:  # also catches NaN
            m = v if v == v else np.inf
    return m


@njit_internal
def _res(q, z, cs, r, cz, sz):
    """Phi(z, q) into r; returns max |Phi| (inf for NaN)."""
    link_trig(z, cz, sz)
    residual(z, q, cs, cz, sz, r)
    return _maxabs(r)


@njit_internal
def _newton(q, z, tol, max_iter, cs, r, J, piv, cz, sz):
    """Newton on Phi(z, q) = 0 in place from z; returns (status, max |residual|)."""
    for _ in range(max_iter):
        res = _res(q, z, cs, r, cz, sz)
        if res < tol:
            return OK, res
        jacobian(cs, cz, sz, J)
        if lu_factor(J, piv) != 0:
            return SINGULAR, res
        lu_solve_vec(J, piv, r)
        z -= r
    res = _res(q, z, cs, r, cz, sz)
    if res < 1e3 * tol:
        return OK, res
    return NOT_CONVERGED, res


@njit_internal
def _chord(q, z, tol, LU, piv, cs, r, cz, sz):
    """Up to CHORD_ITER chord iterations with the LU of a nearby Phi_z, in place from z;
    returns (converged, max |residual|)."""
    res = np.inf
    for _ in range(CHORD_ITER):
        res = _res(q, z, cs, r, cz, sz)
        if res < tol:
            return True, res
        if not res < CHORD_RES:
            return False, res
        lu_solve_vec(LU, piv, r)
        z -= r
    return False, res


@njit_internal
def _factor_Z(z, nq, cs, cz, sz, Phi, LU, piv, Z):
    """Phi_z at z into Phi, its LU into (LU, piv), Z = Phi_z^{-1} E; returns lu_factor's info."""
    n2 = cs[4].shape[0]
    link_trig(z, cz, sz)
    jacobian(cs, cz, sz, Phi)
    LU[:, :] = Phi
    info = lu_factor(LU, piv)
    Z[:, :] = 0.0
    for k in range(nq):
        Z[n2 + k, k] = 1.0
    if info == 0:
        lu_solve(LU, piv, Z)
    return info


@njit_internal
def solve(q, W, z_guess, use_guess, tol, max_iter, chord, cs):
    """LoopClosure.solve: from the warm start W, or by Newton from z_guess; chord iterations
    first when ``chord`` (LoopClosure's ``chord``).  W is not changed.
    Returns (z, status, residual, q where it stopped)."""
    nq = q.shape[0]
    nz = cs[4].shape[0] + nq
    wq, wz, wZ, wLU, wpiv = warm_views(W, nq, nz)
    r = np.empty(nz)
    J = np.empty((nz, nz))
    piv = np.empty(nz, np.int64)
    cz = np.empty(nz // 3)
    sz = np.empty(nz // 3)
    for i in range(nq):
        if not math.isfinite(q[i]):
            return wz.copy(), INVALID, np.inf, q.copy()
    if use_guess:
        z = z_guess.copy()
        st, res = _newton(q, z, tol, max_iter, cs, r, J, piv, cz, sz)
        return z, st, res, q.copy()
    dmax = 0.0
    for i in range(nq):
        d = abs(q[i] - wq[i])
        if d > dmax:
            dmax = d
    nsub = min(MAX_CONTINUATION, max(1, int(math.ceil(min(dmax, 1e6) / STEP))))
    # the predictor's state: (q, z, Z, LU) of the last solution, first the warm start's
    valid = W[0] == 1.0
    z = wz.copy()
    qp = wq.copy()
    Zp = wZ            # views of W until a sub-step has its own first order
    LUp = wLU
    pivp = np.empty(nz, np.int64)
    for i in range(nz):
        pivp[i] = int(wpiv[i])
    qk = np.empty(nq)
    res = 0.0
    for k in range(1, nsub + 1):
        for i in range(nq):      # the last sub-step is q itself (no round-off of the fraction)
            qk[i] = q[i] if k == nsub else wq[i] + (q[i] - wq[i]) * k / nsub
        done = False
        if valid:
            for j in range(nq):
                dq = qk[j] - qp[j]
                for i in range(nz):
                    z[i] += Zp[i, j] * dq
            if chord:
                done, res = _chord(qk, z, tol, LUp, pivp, cs, r, cz, sz)
        if not done:
            st, res = _newton(qk, z, tol, max_iter, cs, r, J, piv, cz, sz)
            if st != OK:
                return z, st, res, qk.copy()
        if k < nsub:      # first order at this sub-step: the next one's prediction and chord
            if k == 1:
                Zp = np.empty((nz, nq))
                LUp = np.empty((nz, nz))
            valid = _factor_Z(z, nq, cs, cz, sz, J, LUp, pivp, Zp) == 0
            qp[:] = qk
    return z, OK, res, qk.copy()


@njit_internal
def first_order(z, nq, cs):
    """(Phi_z, LU, piv, Z, info) at the solution z: Z = dz/dq = Phi_z^{-1} E."""
    n = z.shape[0]
    Phi = np.empty((n, n))
    LU = np.empty((n, n))
    piv = np.empty(n, np.int64)
    Z = np.empty((n, nq))
    cz = np.empty(n // 3)
    sz = np.empty(n // 3)
    info = _factor_Z(z, nq, cs, cz, sz, Phi, LU, piv, Z)
    return Phi, LU, piv, Z, info


@njit_internal
def solve_state(q, W, z_guess, use_guess, tol, max_iter, chord, cs):
    """solve + first_order; on success the warm start W is updated in place (flag 1).
    Returns (z, Phi_z, LU, piv, Z, status, residual, q_failed)."""
    nq = q.shape[0]
    z, st, res, qf = solve(q, W, z_guess, use_guess, tol, max_iter, chord, cs)
    n = z.shape[0]
    if st != OK:
        return (z, np.zeros((n, n)), np.zeros((n, n)), np.zeros(n, np.int64), np.zeros((n, nq)),
                st, res, qf)
    Phi, LU, piv, Z, info = first_order(z, nq, cs)
    if info != 0:
        st = SINGULAR
        W[0] = 0.0
    else:
        store(W, q, z, Z, LU, piv, True)
    return z, Phi, LU, piv, Z, st, res, qf


@njit_internal
def convective(z, LU, piv, za, zb, cs):
    """Phi_z^{-1} c(za, zb) for columns za, zb (n_z x m), with the LU of Phi_z: z_qq[a, b]."""
    tp, tl, ts, tg = cs[0], cs[1], cs[2], cs[3]
    n = z.shape[0]
    m = za.shape[1]
    c = np.zeros((n, m))
    for t in range(tp.shape[0]):
        ln = tl[t]
        p = tp[t]
        th = z[3 * ln + 2]
        a = tg[t] * ts[t] * math.cos(th)
        b = tg[t] * ts[t] * math.sin(th)
        ca = c[2 * p]
        cb = c[2 * p + 1]
        for j in range(m):
            w = za[3 * ln + 2, j] * zb[3 * ln + 2, j]
            ca[j] += a * w
            cb[j] += b * w
    lu_solve(LU, piv, c)
    return c
