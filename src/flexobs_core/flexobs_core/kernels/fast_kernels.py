"""Numba kernels of the full model: the ``backend="numba"`` of Kinematics / FullModel.

The same mathematics as the numpy reference in ``kinematics.py`` / ``full_model.py``
(results agree to round-off, see test_fast_backend.py), written as loops that exploit
the structure instead of dense small-array algebra:

- loop closure: Newton on Phi(z, q) = 0 with a hand LU (n_z = 3 links, ~15), warm start
  from the last solution with the same sub-stepping as the numpy path;
- Z = Phi_z^{-1} E and S = D Z written per node (D is 3 nonzeros per node);
- X_loc = T [S, P]: the S columns are formed directly in link axes
  (x: c Z_x + s Z_y, y: -s Z_x + c Z_y + s_n Z_th, theta: Z_th) and T P is kept as a
  compressed-column list of (row, a, b, d) with value a cos(th) + b sin(th) + d, since P is
  0/1 (at most one 1 per row);
- M_loc, K_loc, W_loc, D_loc (block diagonal by link, banded) share one CSR pattern;
- the products X_loc^T (A X_loc) use the dense S columns and the sparse P columns;
- S_dot from the bilinear Gamma(e_i, q_dot): the convective link accelerations
  z_c = Phi_z^{-1} c(Z e_i, Z q_dot) and their nodal image, already in link axes.

Every kernel is ``@njit(cache=True)`` (compiled once per machine into __pycache__; the
first call in a fresh checkout compiles, later processes load the cache).  Without numba
this module still imports (``HAVE_NUMBA`` is False) and the callers use numpy.
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels.jit import HAVE_NUMBA, njit, njit_internal  # noqa: F401

# status codes of the closure kernels
OK, NOT_CONVERGED, SINGULAR, INVALID = 0, 1, 2, 3


# ---------------------------------------------------------------------- small dense LU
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
        for i in range(k + 1, n):   # no "if f != 0" here: a branch stops the vectorisation
            f = A[i, k] * inv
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
def lu_solve_mat(LU, piv, B):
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
            bk = B[k]
            for j in range(m):
                bi[j] -= f * bk[j]
    for i in range(n - 1, -1, -1):
        bi = B[i]
        for k in range(i + 1, n):
            f = LU[i, k]
            bk = B[k]
            for j in range(m):
                bi[j] -= f * bk[j]
        inv = 1.0 / LU[i, i]
        for j in range(m):
            bi[j] *= inv


# ---------------------------------------------------------------------- structure packs
# The kernels take the constant structure of a mechanism as one "pack" of four arrays
# (ints, floats, int offsets, float offsets): segment k of the ints is
# ints[ioff[k]:ioff[k + 1]].  Four arguments instead of ~30 keep numba's per-call
# dispatch cost (~60 ns an argument) low; the entry kernels slice the pack once.
# Segment order (Kinematics packs only the KIN_* segments, FullModel all of them):
KIN_INTS = ("t_pair", "t_link", "drv_link", "drv_ref", "node_link")
KIN_FLOATS = ("t_s", "t_sign", "const", "node_s")
MODEL_INTS = ("indptr", "indices", "pl_ptr", "pl_row", "tri_o", "tri_e", "tri_f", "tri_k",
              "n_act", "ge_nodes", "ge_k")
MODEL_FLOATS = ("mdat", "kdat", "wdat", "ddat", "pl_a", "pl_b", "pl_d", "A_act", "ge_eal", "ge_g")


def pack(ints: list, floats: list) -> tuple:
    """(ints, floats, ioff, foff) from lists of arrays (2-d arrays are flattened)."""
    ia = [np.ascontiguousarray(a, np.int64).ravel() for a in ints]
    fa = [np.ascontiguousarray(a, np.float64).ravel() for a in floats]
    ioff = np.zeros(len(ia) + 1, np.int64)
    foff = np.zeros(len(fa) + 1, np.int64)
    np.cumsum([a.size for a in ia], out=ioff[1:])
    np.cumsum([a.size for a in fa], out=foff[1:])
    cat_i = np.concatenate(ia) if ia else np.zeros(0, np.int64)
    cat_f = np.concatenate(fa) if fa else np.zeros(0)
    return cat_i, cat_f, ioff, foff


@njit_internal
def _kin(pi, pf, oi, of):
    """(t_pair, t_link, t_s, t_sign, const, drv_link, drv_ref, node_link, node_s)."""
    return (pi[oi[0]:oi[1]], pi[oi[1]:oi[2]], pf[of[0]:of[1]], pf[of[1]:of[2]],
            pf[of[2]:of[3]], pi[oi[2]:oi[3]], pi[oi[3]:oi[4]], pi[oi[4]:oi[5]], pf[of[3]:of[4]])




# ---------------------------------------------------------------------- closure
@njit_internal
def _trig(z, cz, sz):
    for ln in range(cz.shape[0]):
        cz[ln] = math.cos(z[3 * ln + 2])
        sz[ln] = math.sin(z[3 * ln + 2])


@njit_internal
def _residual(z, q, tp, tl, ts, tg, const, dl, dr, cz, sz, r):
    """Phi(z, q) into r (same rows as Kinematics.residual); cz, sz = cos, sin of link angles."""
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
def _jacobian(tp, tl, ts, tg, n2, dl, dr, cz, sz, J):
    """Phi_z into J (n_z x n_z); cz, sz = cos, sin of the link angles."""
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
def _newton(q, z, tol, max_iter, tp, tl, ts, tg, const, dl, dr, r, J, piv, cz, sz):
    """Newton on Phi(z, q) = 0 in place from z; returns (status, max |residual|)."""
    n = z.shape[0]
    n2 = const.shape[0]
    for _ in range(max_iter):
        _trig(z, cz, sz)
        _residual(z, q, tp, tl, ts, tg, const, dl, dr, cz, sz, r)
        res = _maxabs(r)
        if res < tol:
            return OK, res
        _jacobian(tp, tl, ts, tg, n2, dl, dr, cz, sz, J)
        if lu_factor(J, piv) != 0:
            return SINGULAR, res
        lu_solve_vec(J, piv, r)
        for i in range(n):
            z[i] -= r[i]
    _trig(z, cz, sz)
    _residual(z, q, tp, tl, ts, tg, const, dl, dr, cz, sz, r)
    res = _maxabs(r)
    if res < 1e3 * tol:
        return OK, res
    return NOT_CONVERGED, res


# Warm start of the closure, kept by Kinematics in two arrays that the kernels update in
# place: W = [flag, q (n_q), z (n_z), Z (n_z n_q), LU of Phi_z (n_z^2)], WP = pivots.
# flag 1: Z and LU belong to (q, z).  Then a step to a nearby q starts from the first-order
# prediction z + Z dq and iterates with the stored LU (chord Newton: converges to the same
# tolerance as Newton, typically in 1-2 cheap iterations), falling back to Newton.
@njit_internal
def _warm_views(W, nq, nz):
    o = 1
    wq = W[o:o + nq]
    o += nq
    wz = W[o:o + nz]
    o += nz
    wZ = W[o:o + nz * nq].reshape((nz, nq))
    o += nz * nq
    wLU = W[o:o + nz * nz].reshape((nz, nz))
    return wq, wz, wZ, wLU


def warm_size(nq: int, nz: int) -> int:
    return 1 + nq + nz + nz * nq + nz * nz


@njit_internal
def _solve(q, W, WP, z_guess, use_guess, tol, max_iter, tp, tl, ts, tg, const, dl, dr):
    """Kinematics.solve: from the warm start W (sub-steps of <= 0.2 rad, as the numpy path)
    or from z_guess.  Returns (z, status, residual, q where it stopped)."""
    nq = q.shape[0]
    nz = WP.shape[0]
    wq, wz, wZ, wLU = _warm_views(W, nq, nz)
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
        st, res = _newton(q, z, tol, max_iter, tp, tl, ts, tg, const, dl, dr, r, J, piv, cz, sz)
        return z, st, res, q.copy()
    dmax = 0.0
    for i in range(nq):
        d = abs(q[i] - wq[i])
        if d > dmax:
            dmax = d
    if W[0] == 1.0 and dmax <= 0.2:
        z = wz.copy()
        for k in range(nq):
            dq = q[k] - wq[k]
            for i in range(nz):
                z[i] += wZ[i, k] * dq
        for _ in range(4):
            _trig(z, cz, sz)
            _residual(z, q, tp, tl, ts, tg, const, dl, dr, cz, sz, r)
            res = _maxabs(r)
            if res < tol:
                return z, OK, res, q.copy()
            if not res < 1e-3:
                break
            lu_solve_vec(wLU, WP, r)
            for i in range(nz):
                z[i] -= r[i]
        st, res = _newton(q, z, tol, max_iter, tp, tl, ts, tg, const, dl, dr, r, J, piv, cz, sz)
        return z, st, res, q.copy()
    # at most 64 continuation steps (kinematics.MAX_CONTINUATION): bounded after a divergence
    nsub = min(64, max(1, int(math.ceil(min(dmax, 1e6) / 0.2))))
    z = wz.copy()
    qk = np.empty(nq)
    res = 0.0
    for k in range(1, nsub + 1):
        for i in range(nq):
            qk[i] = wq[i] + (q[i] - wq[i]) * k / nsub
        st, res = _newton(qk, z, tol, max_iter, tp, tl, ts, tg, const, dl, dr, r, J, piv, cz, sz)
        if st != OK:
            return z, st, res, qk
    return z, OK, res, qk


@njit_internal
def _first_order(z, nq, tp, tl, ts, tg, n2, dl, dr, node_link, node_s):
    """Phi_z, its LU, Z = Phi_z^{-1} E and S = D Z (global axes)."""
    n = z.shape[0]
    Phi = np.empty((n, n))
    cz, sz = _link_trig(z)
    _jacobian(tp, tl, ts, tg, n2, dl, dr, cz, sz, Phi)
    LU = Phi.copy()
    piv = np.empty(n, np.int64)
    info = lu_factor(LU, piv)
    Z = np.zeros((n, nq))
    for k in range(nq):
        Z[n2 + k, k] = 1.0
    S = np.zeros((3 * node_link.shape[0], nq))
    if info != 0:
        return Phi, LU, piv, Z, S, info
    lu_solve_mat(LU, piv, Z)
    for nd in range(node_link.shape[0]):
        ln = node_link[nd]
        sn = node_s[nd]
        a = -sn * sz[ln]
        b = sn * cz[ln]
        for i in range(nq):
            zt = Z[3 * ln + 2, i]
            S[3 * nd, i] = Z[3 * ln, i] + a * zt
            S[3 * nd + 1, i] = Z[3 * ln + 1, i] + b * zt
            S[3 * nd + 2, i] = zt
    return Phi, LU, piv, Z, S, info


@njit_internal
def _state(q, W, WP, z_guess, use_guess, tol, max_iter, kin):
    """Closure + first order; on success the warm start W, WP is updated in place."""
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = kin
    z, st, res, qf = _solve(q, W, WP, z_guess, use_guess, tol, max_iter, tp, tl, ts, tg, const,
                            dl, dr)
    nq = q.shape[0]
    n = z.shape[0]
    if st != OK:
        return (z, np.zeros((n, n)), np.zeros((n, n)), np.zeros(n, np.int64), np.zeros((n, nq)),
                np.zeros((3 * node_link.shape[0], nq)), st, res, qf)
    Phi, LU, piv, Z, S, info = _first_order(z, nq, tp, tl, ts, tg, const.shape[0], dl, dr,
                                            node_link, node_s)
    if info != 0:
        st = SINGULAR
        W[0] = 0.0
    else:
        wq, wz, wZ, wLU = _warm_views(W, nq, n)
        wq[:] = q
        wz[:] = z
        wZ[:, :] = Z
        wLU[:, :] = LU
        WP[:] = piv
        W[0] = 1.0
    return z, Phi, LU, piv, Z, S, st, res, qf


@njit
def solve_closure(q, W, WP, z_guess, use_guess, tol, max_iter, pi, pf, oi, of):
    """Kinematics.solve; returns (z, status, residual, q_failed); updates W (flag 0)."""
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = _kin(pi, pf, oi, of)
    z, st, res, qf = _solve(q, W, WP, z_guess, use_guess, tol, max_iter, tp, tl, ts, tg, const,
                            dl, dr)
    if st == OK:
        wq, wz, wZ, wLU = _warm_views(W, q.shape[0], z.shape[0])
        wq[:] = q
        wz[:] = z
        W[0] = 0.0
    return z, st, res, qf


@njit
def kin_state(q, W, WP, z_guess, use_guess, tol, max_iter, pi, pf, oi, of):
    """Kinematics.state: (z, Phi_z, Z, S, status, residual, q_failed)."""
    z, Phi, LU, piv, Z, S, st, res, qf = _state(q, W, WP, z_guess, use_guess, tol, max_iter,
                                                _kin(pi, pf, oi, of))
    return z, Phi, Z, S, st, res, qf


# ---------------------------------------------------------------------- second order
@njit_internal
def _gamma_cols(z, Za, zb, tp, tl, ts, tg, LU, piv, cl, sl):
    """Convective link accelerations, transposed: out[i] = Phi_z^{-1} c(Za[:, i], zb)
    (Za: n_z x m; out: m x n_z), with the LU of Phi_z; cl, sl: cos, sin of the link angles."""
    n = z.shape[0]
    m = Za.shape[1]
    c = np.zeros((m, n))
    for t in range(tp.shape[0]):
        ln = tl[t]
        p = tp[t]
        fx = tg[t] * ts[t] * cl[ln]
        fy = tg[t] * ts[t] * sl[ln]
        wb = zb[3 * ln + 2]
        for i in range(m):
            w = Za[3 * ln + 2, i] * wb
            c[i, 2 * p] += fx * w
            c[i, 2 * p + 1] += fy * w
    for i in range(m):
        lu_solve_vec(LU, piv, c[i])
    return c


@njit_internal
def _matmul(A, B):
    out = np.zeros((A.shape[0], B.shape[1]))
    for r in range(A.shape[0]):
        for k in range(A.shape[1]):
            a = A[r, k]
            for j in range(B.shape[1]):
                out[r, j] += a * B[k, j]
    return out


@njit_internal
def _matvec(A, x):
    out = np.zeros(A.shape[0])
    for r in range(A.shape[0]):
        s = 0.0
        for k in range(A.shape[1]):
            s += A[r, k] * x[k]
        out[r] = s
    return out


@njit
def gamma_b_global(z, Phi, Z, a, qd, pi, pf, oi, of):
    """Kinematics.gamma_b(st, a, q_dot) for a (n_q x m): nodal, global axes (3N x m)."""
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = _kin(pi, pf, oi, of)
    n = z.shape[0]
    Za = _matmul(Z, a)
    zb = _matvec(Z, qd)
    LU = Phi.copy()
    piv = np.empty(n, np.int64)
    lu_factor(LU, piv)
    cl, sl = _link_trig(z)
    zc = _gamma_cols(z, Za, zb, tp, tl, ts, tg, LU, piv, cl, sl)
    N = node_link.shape[0]
    m = a.shape[1]
    out = np.empty((3 * N, m))
    for nd in range(N):
        ln = node_link[nd]
        sn = node_s[nd]
        c, s = cl[ln], sl[ln]
        for i in range(m):
            w = Za[3 * ln + 2, i] * zb[3 * ln + 2]
            zt = zc[i, 3 * ln + 2]
            out[3 * nd, i] = zc[i, 3 * ln] - sn * s * zt - sn * c * w
            out[3 * nd + 1, i] = zc[i, 3 * ln + 1] + sn * c * zt - sn * s * w
            out[3 * nd + 2, i] = zt
    return out


# ---------------------------------------------------------------------- eq. 2 projections
# Model structure (built by FullModel.refresh):
#   indptr, indices            CSR pattern shared by M_loc, K_loc, W_loc, D_loc (data arrays)
#   pl_ptr, pl_row, pl_a/b/d   P_l = T P by columns: entry e of column j sits at row pl_row[e]
#                              with value a cos + b sin + d of that row's link angle
#   tri_o, tri_e, tri_f, tri_k P_l^T A P_l as a sum of triplets: flat[tri_o] of the n x n
#                              output += v[tri_e] data[tri_k] v[tri_f]  (v: P_l entry values)
@njit_internal
def _link_trig(z):
    L = z.shape[0] // 3
    cl = np.empty(L)
    sl = np.empty(L)
    for ln in range(L):
        cl[ln] = math.cos(z[3 * ln + 2])
        sl[ln] = math.sin(z[3 * ln + 2])
    return cl, sl
