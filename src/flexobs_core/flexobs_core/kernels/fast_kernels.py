"""Numba kernels of the full model: the ``backend="numba"`` of Kinematics / FullModel.

The same mathematics as the numpy reference in ``kinematics.py`` / ``full_model.py``
(results agree to round-off, see test_backend_agreement.py and test_fast_backend.py),
written as loops that exploit the structure instead of dense small-array algebra:

- loop closure (eq. 1): the one compiled closure, ``closure_kernels`` (warm start, Newton,
  Z = Phi_z^{-1} E, convective terms), on the closure segments of the Kinematics pack; LU:
  ``linalg``;
- S = D Z written per node (D is 3 nonzeros per node);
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

import numpy as np

from flexobs_core.kernels import closure_kernels as ck
from flexobs_core.kernels.jit import HAVE_NUMBA, njit, njit_internal  # noqa: F401
from flexobs_core.kernels.linalg import lu_factor

# status codes of the closure kernels (closure_kernels)
OK, NOT_CONVERGED, SINGULAR, INVALID = ck.OK, ck.NOT_CONVERGED, ck.SINGULAR, ck.INVALID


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




@njit_internal
def _cs(kin):
    """The closure structure (closure_kernels' ``cs``) of a Kinematics pack."""
    return kin[0], kin[1], kin[2], kin[3], kin[4], kin[5], kin[6]


# ---------------------------------------------------------------------- closure, first order
@njit_internal
def _state(q, W, z_guess, use_guess, tol, max_iter, kin):
    """Closure (with chord iterations, as Kinematics' LoopClosure) + first order
    (closure_kernels.solve_state) + S = D Z (global axes); on success the warm start W is
    updated in place.
    Returns (z, Phi_z, LU, piv, Z, S, status, residual, q_failed)."""
    node_link, node_s = kin[7], kin[8]
    z, Phi, LU, piv, Z, st, res, qf = ck.solve_state(q, W, z_guess, use_guess, tol, max_iter,
                                                     True, _cs(kin))
    nq = q.shape[0]
    S = np.zeros((3 * node_link.shape[0], nq))
    if st != OK:
        return z, Phi, LU, piv, Z, S, st, res, qf
    cl, sl = _link_trig(z)
    for nd in range(node_link.shape[0]):
        ln = node_link[nd]
        sn = node_s[nd]
        a = -sn * sl[ln]
        b = sn * cl[ln]
        for i in range(nq):
            zt = Z[3 * ln + 2, i]
            S[3 * nd, i] = Z[3 * ln, i] + a * zt
            S[3 * nd + 1, i] = Z[3 * ln + 1, i] + b * zt
            S[3 * nd + 2, i] = zt
    return z, Phi, LU, piv, Z, S, st, res, qf


@njit
def solve_closure(q, W, z_guess, use_guess, tol, max_iter, pi, pf, oi, of):
    """Kinematics.solve; returns (z, status, residual, q_failed); updates W (flag 0)."""
    kin = _kin(pi, pf, oi, of)
    z, st, res, qf = ck.solve(q, W, z_guess, use_guess, tol, max_iter, True, _cs(kin))
    if st == OK:
        ck.store(W, q, z, np.empty((0, 0)), np.empty((0, 0)), np.empty(0, np.int64), False)
    return z, st, res, qf


@njit
def kin_state(q, W, z_guess, use_guess, tol, max_iter, pi, pf, oi, of):
    """Kinematics.state: (z, Phi_z, Z, S, status, residual, q_failed)."""
    z, Phi, LU, piv, Z, S, st, res, qf = _state(q, W, z_guess, use_guess, tol, max_iter,
                                                _kin(pi, pf, oi, of))
    return z, Phi, Z, S, st, res, qf


# ---------------------------------------------------------------------- second order
@njit_internal
def _gamma_cols(z, Za, zb, kin, LU, piv):
    """Convective link accelerations zc[:, i] = Phi_z^{-1} c(Za[:, i], zb) (Za: n_z x m, zb
    one rate vector for every column), with the LU of Phi_z (closure_kernels.convective)."""
    m = Za.shape[1]
    ZB = np.empty((zb.shape[0], m))
    for i in range(zb.shape[0]):
        for j in range(m):
            ZB[i, j] = zb[i]
    return ck.convective(z, LU, piv, Za, ZB, _cs(kin))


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
    kin = _kin(pi, pf, oi, of)
    node_link, node_s = kin[7], kin[8]
    n = z.shape[0]
    Za = _matmul(Z, a)
    zb = _matvec(Z, qd)
    LU = Phi.copy()
    piv = np.empty(n, np.int64)
    lu_factor(LU, piv)
    cl, sl = _link_trig(z)
    zc = _gamma_cols(z, Za, zb, kin, LU, piv)
    N = node_link.shape[0]
    m = a.shape[1]
    out = np.empty((3 * N, m))
    for nd in range(N):
        ln = node_link[nd]
        sn = node_s[nd]
        c, s = cl[ln], sl[ln]
        for i in range(m):
            w = Za[3 * ln + 2, i] * zb[3 * ln + 2]
            zt = zc[3 * ln + 2, i]
            out[3 * nd, i] = zc[3 * ln, i] - sn * s * zt - sn * c * w
            out[3 * nd + 1, i] = zc[3 * ln + 1, i] + sn * c * zt - sn * s * w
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
    """(cos, sin) of every link angle, as new arrays (closure_kernels.link_trig)."""
    L = z.shape[0] // 3
    cl = np.empty(L)
    sl = np.empty(L)
    ck.link_trig(z, cl, sl)
    return cl, sl
