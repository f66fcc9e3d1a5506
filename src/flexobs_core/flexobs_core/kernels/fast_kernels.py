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
import os

import numpy as np

try:  # pragma: no cover - exercised by the environment, not by a test
    import numba

    HAVE_NUMBA = True
    njit = numba.njit(cache=True, nogil=True)
    # internal kernels (called from numba code only): no CPython wrapper to compile
    njit_internal = numba.njit(cache=True, nogil=True, no_cpython_wrapper=True)
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(f):
        return f

    njit_internal = njit

# status codes of the closure kernels
OK, NOT_CONVERGED, SINGULAR, INVALID = 0, 1, 2, 3

BACKENDS = ("numpy", "numba")


def resolve_backend(backend: str | None = None) -> str:
    """"numpy" or "numba" from a request: None/"auto" = $FLEXOBS_BACKEND, else numba if present."""
    if backend is None or backend == "auto":
        backend = os.environ.get("FLEXOBS_BACKEND", "auto").strip().lower() or "auto"
        if backend == "auto":
            return "numba" if HAVE_NUMBA else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS} or 'auto', got {backend!r}")
    if backend == "numba" and not HAVE_NUMBA:
        raise ImportError("backend='numba' needs the numba package (pip install numba)")
    return backend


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


@njit_internal
def _mod(pi, pf, oi, of):
    """(indptr, indices, mdat, kdat, wdat, ddat, pl_ptr, pl_row, pl_a, pl_b, pl_d,
    (tri_o, tri_e, tri_f, tri_k), A_act)."""
    k, m = 5, 4
    R = 3 * (oi[5] - oi[4])
    na = pi[oi[k + 8]]
    return (pi[oi[k]:oi[k + 1]], pi[oi[k + 1]:oi[k + 2]],
            pf[of[m]:of[m + 1]], pf[of[m + 1]:of[m + 2]], pf[of[m + 2]:of[m + 3]],
            pf[of[m + 3]:of[m + 4]],
            pi[oi[k + 2]:oi[k + 3]], pi[oi[k + 3]:oi[k + 4]],
            pf[of[m + 4]:of[m + 5]], pf[of[m + 5]:of[m + 6]], pf[of[m + 6]:of[m + 7]],
            (pi[oi[k + 4]:oi[k + 5]], pi[oi[k + 5]:oi[k + 6]], pi[oi[k + 6]:oi[k + 7]],
             pi[oi[k + 7]:oi[k + 8]]),
            pf[of[m + 7]:of[m + 8]].reshape((R, na)))


@njit_internal
def _geo(pi, pf, oi, of):
    """Geometric stiffening data (full_model, eq. G3-G5): (ge_nodes (ne x 2), ge_k (ne x 16)
    CSR positions of each element's bending block, ge_eal (ne) EA/L, ge_g (ne x 16) G)."""
    ne = (oi[15] - oi[14]) // 2
    return (pi[oi[14]:oi[15]].reshape((ne, 2)), pi[oi[15]:oi[16]].reshape((ne, 16)),
            pf[of[12]:of[13]], pf[of[13]:of[14]].reshape((ne, 16)))


@njit_internal
def _geo_force(geo, N, ud, out, scale_k, kd):
    """out += K_G(N) ud = sum_e N_e G_e d_e (link axes, eq. G4), d_e the bending dofs of
    ``ud``; with scale_k != 0 also kd[ge_k] += scale_k N_e G_e (K_G on the CSR pattern)."""
    ge_nodes, ge_k, ge_eal, ge_g = geo
    d = np.empty(4)
    for e in range(ge_nodes.shape[0]):
        a = ge_nodes[e, 0]
        b = ge_nodes[e, 1]
        d[0] = ud[3 * a + 1]
        d[1] = ud[3 * a + 2]
        d[2] = ud[3 * b + 1]
        d[3] = ud[3 * b + 2]
        for i in range(4):
            r = 3 * a + 1 + i if i < 2 else 3 * b - 1 + i
            s = 0.0
            for j in range(4):
                s += ge_g[e, 4 * i + j] * d[j]
            out[r] += N[e] * s
        if scale_k != 0.0:
            for t in range(16):
                kd[ge_k[e, t]] += scale_k * N[e] * ge_g[e, t]


@njit_internal
def _spd_solve_sparse(A, b):
    """b <- A^{-1} b for a symmetric positive definite A (overwritten): Gaussian elimination
    without pivoting (stable for SPD) that skips zero multipliers, so a banded/sparse A (the
    elastic stiffness P_l^T K P_l: link-banded, a few joint couplings) costs ~its fill-in, not
    n^3/3.  Returns False on a non-positive pivot."""
    n = A.shape[0]
    for k in range(n):
        d = A[k, k]
        if not d > 0.0:
            return False
        inv = 1.0 / d
        for i in range(k + 1, n):
            f = A[i, k]
            if f == 0.0:
                continue
            f *= inv
            for j in range(k + 1, n):
                A[i, j] -= f * A[k, j]
            b[i] -= f * b[k]
    for k in range(n - 1, -1, -1):
        s = b[k]
        for j in range(k + 1, n):
            s -= A[k, j] * b[j]
        b[k] = s / A[k, k]
    return True


@njit_internal
def _axial_forces(geo, sdq, plv, pl_ptr, pl_row, tri, indptr, indices, mdat, kdat, nq, n):
    """N_e of eq. G3: the elements' axial forces in the quasi-static response of the clamped
    ERLS structure to the rigid motion's velocity loading, P_l^T K P_l u_s = -P_l^T M (S_dot
    q_dot)_l, N_e = EA/L (u_b - u_a) of P_l u_s (``sdq``: S_dot q_dot in link axes)."""
    ge_nodes, ge_k, ge_eal, ge_g = geo
    ne = ge_nodes.shape[0]
    N = np.zeros(ne)
    if ne == 0:
        return N
    R = sdq.shape[0]
    f = np.zeros(R)
    _csr_vec(indptr, indices, mdat, sdq, f)
    nu = n - nq
    rhs = np.empty(nu)
    for j in range(nu):
        s = 0.0
        for e in range(pl_ptr[j], pl_ptr[j + 1]):
            s += plv[e] * f[pl_row[e]]
        rhs[j] = -s
    Kf = np.zeros((n, n))
    _triplets(tri, plv, kdat, Kf)
    Kuu = Kf[nq:, nq:].copy()
    if not _spd_solve_sparse(Kuu, rhs):
        return N
    ub = _pl_vec(pl_ptr, pl_row, plv, rhs, R)
    for e in range(ne):
        N[e] = ge_eal[e] * (ub[3 * ge_nodes[e, 1]] - ub[3 * ge_nodes[e, 0]])
    return N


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


@njit_internal
def _s_loc(Z, cl, sl, node_link, node_s):
    """T S (3N x n_q), formed in link axes directly."""
    nq = Z.shape[1]
    N = node_link.shape[0]
    Sl = np.empty((3 * N, nq))
    for nd in range(N):
        ln = node_link[nd]
        c, s = cl[ln], sl[ln]
        sn = node_s[nd]
        for i in range(nq):
            zx, zy, zt = Z[3 * ln, i], Z[3 * ln + 1, i], Z[3 * ln + 2, i]
            Sl[3 * nd, i] = c * zx + s * zy
            Sl[3 * nd + 1, i] = -s * zx + c * zy + sn * zt
            Sl[3 * nd + 2, i] = zt
    return Sl


@njit_internal
def _pl_values(cl, sl, node_link, pl_row, pl_a, pl_b, pl_d):
    plv = np.empty(pl_row.shape[0])
    for e in range(pl_row.shape[0]):
        ln = node_link[pl_row[e] // 3]
        plv[e] = pl_a[e] * cl[ln] + pl_b[e] * sl[ln] + pl_d[e]
    return plv


@njit_internal
def _csr_right(indptr, indices, data, S):
    """A S (R x m) for A in CSR."""
    R = indptr.shape[0] - 1
    m = S.shape[1]
    Y = np.zeros((R, m))
    for r in range(R):
        yr = Y[r]
        for k in range(indptr[r], indptr[r + 1]):
            a = data[k]
            sc = S[indices[k]]
            for j in range(m):
                yr[j] += a * sc[j]
    return Y


@njit_internal
def _csr_left(indptr, indices, data, S):
    """S^T A (m x R) for A in CSR."""
    R = indptr.shape[0] - 1
    m = S.shape[1]
    Y = np.zeros((m, R))
    for r in range(R):
        sr = S[r]
        for k in range(indptr[r], indptr[r + 1]):
            a = data[k]
            c = indices[k]
            for i in range(m):
                Y[i, c] += sr[i] * a
    return Y


@njit_internal
def _dense_tn(S, Y, out, r0, c0):
    """out[r0:, c0:] = S^T Y."""
    R = S.shape[0]
    for i in range(S.shape[1]):
        for k in range(Y.shape[1]):
            s = 0.0
            for r in range(R):
                s += S[r, i] * Y[r, k]
            out[r0 + i, c0 + k] = s


@njit_internal
def _pl_t_rows(pl_ptr, pl_row, plv, Y, out, r0, c0):
    """out[r0 + j, c0 + i] = (P_l^T Y)[j, i]."""
    m = Y.shape[1]
    for j in range(pl_ptr.shape[0] - 1):
        for i in range(m):
            s = 0.0
            for e in range(pl_ptr[j], pl_ptr[j + 1]):
                s += plv[e] * Y[pl_row[e], i]
            out[r0 + j, c0 + i] = s


@njit_internal
def _pl_cols(pl_ptr, pl_row, plv, SA, out, r0, c0):
    """out[r0 + i, c0 + j] = (SA P_l)[i, j]."""
    for j in range(pl_ptr.shape[0] - 1):
        for i in range(SA.shape[0]):
            s = 0.0
            for e in range(pl_ptr[j], pl_ptr[j + 1]):
                s += SA[i, pl_row[e]] * plv[e]
            out[r0 + i, c0 + j] = s


@njit_internal
def _pl_vec(pl_ptr, pl_row, plv, u, R):
    """P_l u (3N)."""
    out = np.zeros(R)
    for j in range(pl_ptr.shape[0] - 1):
        uj = u[j]
        for e in range(pl_ptr[j], pl_ptr[j + 1]):
            out[pl_row[e]] += plv[e] * uj
    return out


@njit_internal
def _triplets(tri, plv, data, out):
    """out += P_l^T A P_l in the u block (out: n x n C-contiguous; flat triplet indices)."""
    to, te, tf, tk = tri
    flat = out.reshape(out.size)
    for t in range(to.shape[0]):
        flat[to[t]] += plv[te[t]] * data[tk[t]] * plv[tf[t]]


@njit_internal
def _triplets3(tri, plv, d1, d2, d3, o1, o2, o3):
    """_triplets for three data arrays and outputs in one pass."""
    to, te, tf, tk = tri
    f1 = o1.reshape(o1.size)
    f2 = o2.reshape(o2.size)
    f3 = o3.reshape(o3.size)
    for t in range(to.shape[0]):
        p = plv[te[t]] * plv[tf[t]]
        k = tk[t]
        o = to[t]
        f1[o] += p * d1[k]
        f2[o] += p * d2[k]
        f3[o] += p * d3[k]


@njit_internal
def _sdot_loc(zc, Za, zb, cl, sl, node_link, node_s):
    """Gamma(Za[:, i], zb) at the nodes in link axes (3N x m), from zc[i] = Phi_z^{-1} c_i."""
    N = node_link.shape[0]
    m = Za.shape[1]
    Sd = np.empty((3 * N, m))
    for nd in range(N):
        ln = node_link[nd]
        c, s = cl[ln], sl[ln]
        sn = node_s[nd]
        wb = zb[3 * ln + 2]
        for i in range(m):
            zx, zy, zt = zc[i, 3 * ln], zc[i, 3 * ln + 1], zc[i, 3 * ln + 2]
            w = Za[3 * ln + 2, i] * wb
            Sd[3 * nd, i] = c * zx + s * zy - sn * w
            Sd[3 * nd + 1, i] = -s * zx + c * zy + sn * zt
            Sd[3 * nd + 2, i] = zt
    return Sd


@njit_internal
def _gdat(zd, node_link, indptr, wdat, ddat):
    """CSR data of G = 2 diag(theta_dot of each row's link) W_loc + D_loc."""
    g = np.empty(wdat.shape[0])
    for r in range(indptr.shape[0] - 1):
        f = 2.0 * zd[3 * node_link[r // 3] + 2]
        for k in range(indptr[r], indptr[r + 1]):
            g[k] = f * wdat[k] + ddat[k]
    return g


@njit_internal
def _matrices(z, Z, LU, piv, qd, kin, mod, geo):
    """(M_bar, C_bar, K_bar, F_bar) of eq. 2:
        M_bar = X_l^T M X_l,  C_bar = X_l^T [M Sd_l, G P_l],  K_bar = diag(0, P_l^T (K + K_G) P_l),
        F_bar = X_l^T A   with X_l = [S_l, P_l]."""
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = kin
    (indptr, indices, mdat, kdat, wdat, ddat, pl_ptr, pl_row, pl_a, pl_b, pl_d, tri,
     A_act) = mod
    nq = Z.shape[1]
    n = nq + pl_ptr.shape[0] - 1
    cl, sl = _link_trig(z)
    Sl = _s_loc(Z, cl, sl, node_link, node_s)
    plv = _pl_values(cl, sl, node_link, pl_row, pl_a, pl_b, pl_d)
    zd = _matvec(Z, qd)
    gdat = _gdat(zd, node_link, indptr, wdat, ddat)
    M = np.zeros((n, n))
    C = np.zeros((n, n))
    K = np.zeros((n, n))
    # q rows / columns
    Ys = _csr_right(indptr, indices, mdat, Sl)     # M S_l
    SA = _csr_left(indptr, indices, mdat, Sl)      # S_l^T M
    _dense_tn(Sl, Ys, M, 0, 0)
    _pl_cols(pl_ptr, pl_row, plv, SA, M, 0, nq)
    _pl_t_rows(pl_ptr, pl_row, plv, Ys, M, nq, 0)
    zc = _gamma_cols(z, Z, zd, tp, tl, ts, tg, LU, piv, cl, sl)
    Sd = _sdot_loc(zc, Z, zd, cl, sl, node_link, node_s)
    Ysd = _csr_right(indptr, indices, mdat, Sd)    # M Sd_l
    _dense_tn(Sl, Ysd, C, 0, 0)
    _pl_t_rows(pl_ptr, pl_row, plv, Ysd, C, nq, 0)
    SG = _csr_left(indptr, indices, gdat, Sl)      # S_l^T G
    _pl_cols(pl_ptr, pl_row, plv, SG, C, 0, nq)
    # the P_l^T (.) P_l blocks of M, K, C in one pass
    _triplets3(tri, plv, mdat, kdat, gdat, M, K, C)
    if geo[0].shape[0]:
        # + P_l^T K_G(N(q, q_dot)) P_l (eq. G5)
        R = Sd.shape[0]
        sdq = np.zeros(R)
        for r in range(R):
            for i in range(nq):
                sdq[r] += Sd[r, i] * qd[i]
        N = _axial_forces(geo, sdq, plv, pl_ptr, pl_row, tri, indptr, indices, mdat, kdat, nq, n)
        kg = np.zeros(kdat.shape[0])
        _geo_force(geo, N, sdq, np.zeros(R), 1.0, kg)
        _triplets(tri, plv, kg, K)
    F = np.empty((n, A_act.shape[1]))
    _dense_tn(Sl, A_act, F, 0, 0)
    _pl_t_rows(pl_ptr, pl_row, plv, A_act, F, nq, 0)
    return M, C, K, F


@njit_internal
def _newmark_system(z, Z, LU, piv, qd, tau, x_t, v_t, cg, cb, kin, mod, A, b, geo):
    """A = M_bar + cg C_bar + cb K_bar and b = F_bar tau - C_bar v~ - K_bar x~ at (z, qd),
    assembled directly from the nodal matrices (never forming M_bar, C_bar, K_bar); K holds
    the geometric stiffness K_G(N(q, q_dot)) (eq. G5):

        A_qq = S_l^T M (S_l + cg Sd_l)     A_qu = S_l^T (M + cg G) P_l
        A_uq = P_l^T M (S_l + cg Sd_l)     A_uu = P_l^T (M + cg G + cb K) P_l
        b = X_l^T (A_act tau - M Sd_l v~_q - G P_l v~_u) - [0; P_l^T K P_l x~_u]
    """
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = kin
    (indptr, indices, mdat, kdat, wdat, ddat, pl_ptr, pl_row, pl_a, pl_b, pl_d, tri,
     A_act) = mod
    nq = Z.shape[1]
    R = 3 * node_link.shape[0]
    na = A_act.shape[1]
    cl, sl = _link_trig(z)
    Sl = _s_loc(Z, cl, sl, node_link, node_s)
    plv = _pl_values(cl, sl, node_link, pl_row, pl_a, pl_b, pl_d)
    zd = _matvec(Z, qd)
    zc = _gamma_cols(z, Z, zd, tp, tl, ts, tg, LU, piv, cl, sl)
    Sd = _sdot_loc(zc, Z, zd, cl, sl, node_link, node_s)
    Sc = np.empty((R, nq))
    sv = np.empty(R)
    for r in range(R):
        s = 0.0
        for i in range(nq):
            Sc[r, i] = Sl[r, i] + cg * Sd[r, i]
            s += Sd[r, i] * v_t[i]
        sv[r] = s
    pv = _pl_vec(pl_ptr, pl_row, plv, v_t[nq:], R)
    px = _pl_vec(pl_ptr, pl_row, plv, x_t[nq:], R)
    # one pass over the CSR pattern of the nodal matrices
    A[:, :] = 0.0
    Y1 = np.zeros((R, nq))       # M (S_l + cg Sd_l)
    SA = np.zeros((nq, R))       # S_l^T (M + cg G)
    auu = np.empty(mdat.shape[0])   # M + cg G + cb K
    y = np.empty(R)
    yk = np.empty(R)
    for r in range(R):
        f = 2.0 * zd[3 * node_link[r // 3] + 2]
        s1 = 0.0
        for k in range(na):
            s1 += A_act[r, k] * tau[k]
        s2 = 0.0
        y1r = Y1[r]
        slr = Sl[r]
        for k in range(indptr[r], indptr[r + 1]):
            c = indices[k]
            m = mdat[k]
            g = f * wdat[k] + ddat[k]
            amg = m + cg * g
            auu[k] = amg + cb * kdat[k]
            scc = Sc[c]
            for i in range(nq):
                y1r[i] += m * scc[i]
                SA[i, c] += slr[i] * amg
            s1 -= m * sv[c] + g * pv[c]
            s2 += kdat[k] * px[c]
        y[r] = s1
        yk[r] = s2
    if geo[0].shape[0]:
        # geometric stiffness K_G(N(q, q_dot)) (eq. G5) into A (cb K_G) and K x~
        sdq = np.zeros(R)
        for r in range(R):
            for i in range(nq):
                sdq[r] += Sd[r, i] * qd[i]
        N = _axial_forces(geo, sdq, plv, pl_ptr, pl_row, tri, indptr, indices, mdat, kdat, nq,
                          A.shape[0])
        _geo_force(geo, N, px, yk, cb, auu)
    _triplets(tri, plv, auu, A)
    _dense_tn(Sl, Y1, A, 0, 0)
    _pl_t_rows(pl_ptr, pl_row, plv, Y1, A, nq, 0)
    _pl_cols(pl_ptr, pl_row, plv, SA, A, 0, nq)
    for i in range(nq):
        s = 0.0
        for r in range(R):
            s += Sl[r, i] * y[r]
        b[i] = s
    for jj in range(pl_ptr.shape[0] - 1):
        s = 0.0
        for e in range(pl_ptr[jj], pl_ptr[jj + 1]):
            s += plv[e] * (y[pl_row[e]] - yk[pl_row[e]])
        b[nq + jj] = s


@njit_internal
def _csr_vec(indptr, indices, data, x, y):
    """y += A @ x for A in CSR."""
    R = indptr.shape[0] - 1
    for r in range(R):
        s = 0.0
        for k in range(indptr[r], indptr[r + 1]):
            s += data[k] * x[indices[k]]
        y[r] += s


@njit_internal
def _accel(z, Z, LU, piv, x, xd, tau, kin, mod, geo):
    """x_ddot = M_bar^{-1} (F_bar tau - C_bar x_dot - K_bar x), without forming C_bar, K_bar;
    K_bar x includes the geometric stiffness K_G(N(q, q_dot)) u (eq. G5)."""
    tp, tl, ts, tg, const, dl, dr, node_link, node_s = kin
    (indptr, indices, mdat, kdat, wdat, ddat, pl_ptr, pl_row, pl_a, pl_b, pl_d, tri,
     A_act) = mod
    nq = Z.shape[1]
    nu = pl_ptr.shape[0] - 1
    n = nq + nu
    R = 3 * node_link.shape[0]
    nz = z.shape[0]
    cl, sl = _link_trig(z)
    Sl = _s_loc(Z, cl, sl, node_link, node_s)
    plv = _pl_values(cl, sl, node_link, pl_row, pl_a, pl_b, pl_d)
    ub = _pl_vec(pl_ptr, pl_row, plv, x[nq:], R)
    udb = _pl_vec(pl_ptr, pl_row, plv, xd[nq:], R)
    zd = _matvec(Z, xd[:nq])
    # S_dot q_dot in link axes: Gamma(q_dot, q_dot)
    zd2 = zd.reshape((nz, 1))
    zc = _gamma_cols(z, zd2, zd, tp, tl, ts, tg, LU, piv, cl, sl)
    sdq = _sdot_loc(zc, zd2, zd, cl, sl, node_link, node_s)[:, 0].copy()
    # nodal = M sdq + 2 thr (W udb) + D udb - A tau
    nodal = np.zeros(R)
    _csr_vec(indptr, indices, mdat, sdq, nodal)
    wu = np.zeros(R)
    _csr_vec(indptr, indices, wdat, udb, wu)
    for r in range(R):
        nodal[r] += 2.0 * zd[3 * node_link[r // 3] + 2] * wu[r]
    _csr_vec(indptr, indices, ddat, udb, nodal)
    for r in range(R):
        s = 0.0
        for k in range(A_act.shape[1]):
            s += A_act[r, k] * tau[k]
        nodal[r] -= s
    rhs = np.zeros(n)
    for i in range(nq):
        s = 0.0
        for r in range(R):
            s += Sl[r, i] * nodal[r]
        rhs[i] = -s
    ku = np.zeros(R)
    _csr_vec(indptr, indices, kdat, ub, ku)
    if geo[0].shape[0]:
        N = _axial_forces(geo, sdq, plv, pl_ptr, pl_row, tri, indptr, indices, mdat, kdat, nq, n)
        _geo_force(geo, N, ub, ku, 0.0, kdat)
    for jj in range(nu):
        s = 0.0
        for e in range(pl_ptr[jj], pl_ptr[jj + 1]):
            s += plv[e] * (nodal[pl_row[e]] + ku[pl_row[e]])
        rhs[nq + jj] = -s
    # M_bar
    M = np.zeros((n, n))
    Ys = _csr_right(indptr, indices, mdat, Sl)
    SA = _csr_left(indptr, indices, mdat, Sl)
    _dense_tn(Sl, Ys, M, 0, 0)
    _pl_cols(pl_ptr, pl_row, plv, SA, M, 0, nq)
    _pl_t_rows(pl_ptr, pl_row, plv, Ys, M, nq, 0)
    _triplets(tri, plv, mdat, M)
    pivn = np.empty(n, np.int64)
    info = lu_factor(M, pivn)
    if info == 0:
        lu_solve_vec(M, pivn, rhs)
    return rhs, info


@njit
def model_matrices(z, Z, Phi, qd, pi, pf, oi, of):
    """FullModel.matrices at a known kinematic state: (M_bar, C_bar, K_bar, F_bar)."""
    LU = Phi.copy()
    piv = np.empty(z.shape[0], np.int64)
    lu_factor(LU, piv)
    return _matrices(z, Z, LU, piv, qd, _kin(pi, pf, oi, of), _mod(pi, pf, oi, of),
                     _geo(pi, pf, oi, of))


@njit
def model_accel(z, Z, Phi, x, xd, tau, pi, pf, oi, of):
    """FullModel.accel at a known kinematic state: (x_ddot, info of the M_bar solve)."""
    LU = Phi.copy()
    piv = np.empty(z.shape[0], np.int64)
    lu_factor(LU, piv)
    return _accel(z, Z, LU, piv, x, xd, tau, _kin(pi, pf, oi, of), _mod(pi, pf, oi, of),
                  _geo(pi, pf, oi, of))


# ---------------------------------------------------------------------- Newmark
@njit_internal
def _newmark_one(x, v, a, tau, h, beta, gamma, iters, W, WP, tol, max_iter, kin, mod, A, pivn,
                 nq, geo):
    n = x.shape[0]
    c1 = (0.5 - beta) * h * h
    c2 = (1 - gamma) * h
    c3 = 0.5 * h * h
    cg = gamma * h
    cb = beta * h * h
    x_t = np.empty(n)
    v_t = np.empty(n)
    x_p = np.empty(n)
    v_p = np.empty(n)
    for i in range(n):
        x_t[i] = x[i] + h * v[i] + c1 * a[i]
        v_t[i] = v[i] + c2 * a[i]
        x_p[i] = x[i] + h * v[i] + c3 * a[i]
        v_p[i] = v[i] + h * a[i]
    a_new = np.zeros(n)
    res = 0.0
    qf = x_p[:nq].copy()
    for _ in range(iters + 1):
        z, Phi, LU, piv, Z, S, st, res, qf = _state(x_p[:nq], W, WP, x_p, False, tol, max_iter,
                                                    kin)
        if st != OK:
            return x_p, v_p, a_new, st, res, qf, 0
        _newmark_system(z, Z, LU, piv, v_p[:nq], tau, x_t, v_t, cg, cb, kin, mod, A, a_new, geo)
        if lu_factor(A, pivn) != 0:
            return x_p, v_p, a_new, OK, res, qf, 1
        lu_solve_vec(A, pivn, a_new)
        x_p = np.empty(n)
        v_p = np.empty(n)
        for i in range(n):
            x_p[i] = x_t[i] + cb * a_new[i]
            v_p[i] = v_t[i] + cg * a_new[i]
    for i in range(n):
        if not (math.isfinite(x_p[i]) and math.isfinite(v_p[i])):
            return x_p, v_p, a_new, OK, res, qf, 2
    return x_p, v_p, a_new, OK, res, qf, 0


@njit
def newmark_steps(x, v, a, tau, h, beta, gamma, iters, n_steps, W, WP, tol, max_iter,
                  pi, pf, oi, of):
    """n_steps steps of integrators.Newmark for the full model (tau held), in one call.

    Each step: x~ = x + h v + (1/2 - beta) h^2 a, v~ = v + (1 - gamma) h a; prediction
    x_p = x + h v + h^2/2 a, v_p = v + h a; then (1 + iters) times: matrices at (x_p, v_p),
    (M + gamma h C + beta h^2 K) a' = F tau - C v~ - K x~,  x_p = x~ + beta h^2 a',
    v_p = v~ + gamma h a'.  Returns (x, v, a, done, status, residual, q_failed, info): the
    state after the `done` steps that succeeded; if done < n_steps the next one failed with
    status (closure) or info 1 (singular iteration matrix) / 2 (non-finite state).
    Updates the closure warm start W, WP."""
    kin = _kin(pi, pf, oi, of)
    mod = _mod(pi, pf, oi, of)
    geo = _geo(pi, pf, oi, of)
    n = x.shape[0]
    nq = oi[3] - oi[2]
    A = np.empty((n, n))
    pivn = np.empty(n, np.int64)
    res = 0.0
    qf = x[:nq].copy()
    for k in range(n_steps):
        x1, v1, a1, st, res, qf, info = _newmark_one(x, v, a, tau, h, beta, gamma, iters, W, WP,
                                                     tol, max_iter, kin, mod, A, pivn, nq, geo)
        if st != OK or info != 0:
            return x, v, a, k, st, res, qf, info
        x, v, a = x1, v1, a1
    return x, v, a, n_steps, OK, res, qf, 0


# ---------------------------------------------------------------------- warm-up
def warmup(mechanism=None) -> float:
    """Compile (first run on a machine) or load from the cache every kernel the full model
    uses, so that a real-time loop never pays it; returns the seconds it took.  The plant
    node can call this at start-up; ``python -m flexobs_core.kernels.fast_kernels`` does it from a
    shell (e.g. in a setup step)."""
    import time

    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.integrators import Newmark

    t0 = time.perf_counter()
    fm = FullModel(mechanism, backend="numba")
    q = np.array(fm.mech.q_star, float)
    qd = np.full(fm.n_q, 0.1)
    x = np.r_[q, np.zeros(fm.n_u)]
    xd = np.r_[qd, np.zeros(fm.n_u)]
    tau = np.zeros(fm.A_act.shape[1])
    fm.matrices(q, qd)
    fm.matrices(q, qd)                    # cached-state path
    fm.accel(x + 1e-9, xd, tau)
    fm.accel(x + 1e-9, xd, tau)
    st = fm.kin.state(q + 1e-9)
    fm.kin.Sdot(st, qd)
    fm.kin.Sdot_qdot(st, qd)
    fm.kin.solve(q)
    fm.kin.solve(q, z_guess=st.z)
    integ = Newmark(fm, 1e-4, x0=x, v0=xd, tau0=tau)
    integ.step(tau)
    integ.advance(tau, 2)
    return time.perf_counter() - t0


if __name__ == "__main__":  # pragma: no cover
    if not HAVE_NUMBA:
        raise SystemExit("numba is not installed: nothing to compile (numpy backend)")
    print(f"flexobs_core.kernels.fast_kernels: kernels ready in {warmup():.2f} s")
