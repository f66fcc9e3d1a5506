"""Numba kernels of the reduced model: ``ReducedModel(backend="numba")`` (reduction.py).

The same mathematics as the numpy path of ``ReducedModel`` (results agree to round-off,
test_reduction.py), organised for small dense BLAS products:

- loop closure: Newton on Phi(z, q) = 0 (the equations of kinematics.py), warm-started from
  the last solution by z + Z dq, with sub-steps of at most 0.2 rad; one LU of Phi_z at the
  solution serves Z = dz/dq and the convective terms;
- the boundary rotation Tb(q) as an entry list (<= 2 nonzeros per row), the condensed
  boundary stiffness K_g = Tb^T S_b Tb and the junction Guyan solve B_J = -K_JJ^-1 K_Jm;
- per link l the constant basis [G | N | E | Phi] (k_l = 3 + 2 nb_l + n_eta columns) with
  constant link matrices M_l, K_l, W_l; the link's coefficients are Y_l (rigid, q columns)
  and a dense k_l x (r - n_q) block c_l (bG on N rows, bP on E rows, I on Phi rows), and
  M~ += [Y_l; c_l]^T M_l [Y_l; c_l] etc. are np.dot (BLAS) products;
- J G (the turned rigid modes of T S_dot) enters only through M_l's coupling to them (MJ).

All constants live in two flat arrays (floats ``ff``, ints ``fi``) with offset tables
(``fo``, ``io``) and a ``dims`` vector: a call carries few arguments (numba's dispatch cost
grows with their count).  Every kernel is ``@njit(cache=True)``; compiled once per machine
into __pycache__.  Without numba the module imports (``HAVE_NUMBA`` False) and
ReducedModel uses its numpy path.
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels.jit import HAVE_NUMBA, njit  # noqa: F401
from flexobs_core.kernels.jit import njit_internal as njit_in

# dims
(D_L, D_NQ, D_NMU, D_NE, D_NG, D_NJ, D_NB, D_NP, D_NZ, D_NT, D_NTB, D_NJP, D_NACT,
 D_NS) = range(14)
N_DIMS = 14
# float fields
(F_TS, F_TG, F_CONST, F_J0, F_SB, F_THS, F_PJX, F_PJY, F_AB, F_MH, F_KH, F_WH, F_MJ, F_AH,
 F_CK, F_MWK, F_MG, F_MKW) = range(18)
N_FFIELDS = 18
# int fields: OFF = per-link offsets (L+1) x 5 into MH/KH/WH, MJ/MG, AH, CK, MWK = [M | W | K]
# (F_MKW = [M; K; W] stacked vertically, 3 kp x kp per link: at 3 x the MH offset)
(I_TL, I_TP, I_DRV, I_REF, I_NBOFF, I_TBR, I_TBC, I_TBL, I_TBK, I_JP, I_BLINK,
 I_OFF) = range(12)
N_IFIELDS = 12
# flags of evaluate()
WANT_MF, WANT_K, WANT_C, WANT_CK = 1, 2, 4, 8
OK, NOT_CONVERGED = 0, 1


def pack(fields: list[np.ndarray], dtype) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate arrays (flattened) into one; offsets[k]:offsets[k+1] is field k."""
    flat = [np.ascontiguousarray(a, dtype=dtype).ravel() for a in fields]
    off = np.zeros(len(flat) + 1, np.int64)
    off[1:] = np.cumsum([a.size for a in flat])
    return (np.concatenate(flat) if flat else np.zeros(0, dtype)), off


# ---------------------------------------------------------------------- small dense algebra
@njit_in
def lu_factor(a, piv):
    """In-place LU with partial pivoting of a small matrix (a = P L U)."""
    n = a.shape[0]
    for c in range(n):
        p = c
        amax = abs(a[c, c])
        for i in range(c + 1, n):
            if abs(a[i, c]) > amax:
                amax = abs(a[i, c])
                p = i
        piv[c] = p
        if p != c:
            for j in range(n):
                t = a[c, j]
                a[c, j] = a[p, j]
                a[p, j] = t
        d = 1.0 / a[c, c]
        for i in range(c + 1, n):
            a[i, c] *= d
            f = a[i, c]
            if f != 0.0:
                for j in range(c + 1, n):
                    a[i, j] -= f * a[c, j]


@njit_in
def lu_solve(a, piv, x):
    """Solve in place a_LU X = x (x: n x k) with the factors of lu_factor."""
    n, k = x.shape
    for c in range(n):
        p = piv[c]
        if p != c:
            for j in range(k):
                t = x[c, j]
                x[c, j] = x[p, j]
                x[p, j] = t
    for c in range(n):
        for i in range(c + 1, n):
            f = a[i, c]
            if f != 0.0:
                for j in range(k):
                    x[i, j] -= f * x[c, j]
    for c in range(n - 1, -1, -1):
        d = 1.0 / a[c, c]
        for j in range(k):
            x[c, j] *= d
        for i in range(c):
            f = a[i, c]
            if f != 0.0:
                for j in range(k):
                    x[i, j] -= f * x[c, j]


@njit_in
def solve(A, B):
    """X = A^{-1} B (B: n x k) for small A (copies; see lu_factor)."""
    a = A.copy()
    piv = np.empty(a.shape[0], np.int64)
    lu_factor(a, piv)
    x = B.copy()
    lu_solve(a, piv, x)
    return x


@njit_in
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


# ---------------------------------------------------------------------- closure
@njit_in
def _residual(z, q, tl, tp, ts, tg, const, drv, ref, npair, nq, r):
    for i in range(r.shape[0]):
        r[i] = 0.0
    for t in range(tl.shape[0]):
        l = tl[t]
        p = tp[t]
        th = z[3 * l + 2]
        r[2 * p] += tg[t] * (z[3 * l] + ts[t] * math.cos(th))
        r[2 * p + 1] += tg[t] * (z[3 * l + 1] + ts[t] * math.sin(th))
    for p in range(npair):
        r[2 * p] += const[2 * p]
        r[2 * p + 1] += const[2 * p + 1]
    for k in range(nq):
        v = z[3 * drv[k] + 2] - q[k]
        if ref[k] >= 0:
            v -= z[3 * ref[k] + 2]
        r[2 * npair + k] = v
    rmax = 0.0
    for i in range(r.shape[0]):
        if abs(r[i]) > rmax:
            rmax = abs(r[i])
    return rmax


@njit_in
def _jacobian(z, tl, tp, ts, tg, J0, J):
    J[:, :] = J0
    for t in range(tl.shape[0]):
        l = tl[t]
        p = tp[t]
        th = z[3 * l + 2]
        J[2 * p, 3 * l + 2] += -tg[t] * ts[t] * math.sin(th)
        J[2 * p + 1, 3 * l + 2] += tg[t] * ts[t] * math.cos(th)


@njit_in
def closure(q, st, ff, fo, fi, io, dims, z, Z, LU, piv):
    """Solve Phi(z, q) = 0 warm-started from st = [z, q, Z, valid]; fills z, Z and the LU
    factors (LU, piv) of Phi_z at the solution."""
    nz, nq, npair = dims[D_NZ], dims[D_NQ], dims[D_NP]
    ts = ff[fo[F_TS]:fo[F_TS + 1]]
    tg = ff[fo[F_TG]:fo[F_TG + 1]]
    const = ff[fo[F_CONST]:fo[F_CONST + 1]]
    J0 = ff[fo[F_J0]:fo[F_J0 + 1]].reshape((nz, nz))
    tl = fi[io[I_TL]:io[I_TL + 1]]
    tp = fi[io[I_TP]:io[I_TP + 1]]
    drv = fi[io[I_DRV]:io[I_DRV + 1]]
    ref = fi[io[I_REF]:io[I_REF + 1]]
    zl = st[0:nz]
    ql = st[nz:nz + nq]
    Zl = st[nz + nq:nz + nq + nz * nq].reshape((nz, nq))
    valid = st[nz + nq + nz * nq] > 0.5
    r = np.empty(nz)
    dmax = 0.0
    for k in range(nq):
        if not math.isfinite(q[k]):
            return NOT_CONVERGED      # and the warm start stays as it was
        dmax = max(dmax, abs(q[k] - ql[k]))
    nsub = max(1, int(math.ceil(dmax / 0.2)))
    q0 = ql.copy()
    qk = np.empty(nq)
    for sstep in range(1, nsub + 1):
        for k in range(nq):
            qk[k] = q0[k] + (q[k] - q0[k]) * sstep / nsub
        for i in range(nz):
            v = zl[i]
            if valid:
                for k in range(nq):
                    v += Zl[i, k] * (qk[k] - ql[k])
            z[i] = v
        conv = False
        for _ in range(30):
            if _residual(z, qk, tl, tp, ts, tg, const, drv, ref, npair, nq, r) < 1e-12:
                conv = True
                break
            _jacobian(z, tl, tp, ts, tg, J0, LU)
            lu_factor(LU, piv)
            rr = r.reshape((nz, 1))
            lu_solve(LU, piv, rr)
            for i in range(nz):
                z[i] -= r[i]
        if not conv:
            if not _residual(z, qk, tl, tp, ts, tg, const, drv, ref, npair, nq, r) < 1e-9:
                return NOT_CONVERGED  # (NaN included)
        _jacobian(z, tl, tp, ts, tg, J0, LU)
        lu_factor(LU, piv)
        for i in range(nz):
            for k in range(nq):
                Z[i, k] = 0.0
        for k in range(nq):
            Z[2 * npair + k, k] = 1.0
        lu_solve(LU, piv, Z)
        for i in range(nz):
            zl[i] = z[i]
            for k in range(nq):
                Zl[i, k] = Z[i, k]
        for k in range(nq):
            ql[k] = qk[k]
        valid = True
        st[nz + nq + nz * nq] = 1.0
    return OK


@njit_in
def convective(z, LU, piv, za, zb, ff, fo, fi, io, dims):
    """Phi_z^{-1} c(za, zb) for columns za, zb (n_z x k): z_qq[a, b]."""
    nz = dims[D_NZ]
    ts = ff[fo[F_TS]:fo[F_TS + 1]]
    tg = ff[fo[F_TG]:fo[F_TG + 1]]
    tl = fi[io[I_TL]:io[I_TL + 1]]
    tp = fi[io[I_TP]:io[I_TP + 1]]
    ncol = za.shape[1]
    c = np.zeros((nz, ncol))
    for t in range(tl.shape[0]):
        l = tl[t]
        p = tp[t]
        th = z[3 * l + 2]
        a = tg[t] * ts[t] * math.cos(th)
        b = tg[t] * ts[t] * math.sin(th)
        for j in range(ncol):
            w = za[3 * l + 2, j] * zb[3 * l + 2, j]
            c[2 * p, j] += a * w
            c[2 * p + 1, j] += b * w
    lu_solve(LU, piv, c)
    return c


# ---------------------------------------------------------------------- boundary
@njit_in
def boundary(th, ff, fo, fi, io, dims, bG, bP):
    """Tb(q) applied to the Guyan boundary values gG = [I; B_J] and to Psi_J: fills bG, bP."""
    nmu, ne, ng, nj, nb = dims[D_NMU], dims[D_NE], dims[D_NG], dims[D_NJ], dims[D_NB]
    Sb = ff[fo[F_SB]:fo[F_SB + 1]].reshape((nb, nb))
    ths = ff[fo[F_THS]:fo[F_THS + 1]]
    njp = dims[D_NJP]
    PJx = ff[fo[F_PJX]:fo[F_PJX + 1]].reshape((njp, ne))
    PJy = ff[fo[F_PJY]:fo[F_PJY + 1]].reshape((njp, ne))
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    tr = fi[io[I_TBR]:io[I_TBR + 1]]
    tc = fi[io[I_TBC]:io[I_TBC + 1]]
    tlk = fi[io[I_TBL]:io[I_TBL + 1]]
    tk = fi[io[I_TBK]:io[I_TBK + 1]]
    jp = fi[io[I_JP]:io[I_JP + 1]].reshape((njp, 5))
    blink = fi[io[I_BLINK]:io[I_BLINK + 1]]
    nt = tr.shape[0]
    L = th.shape[0]
    cs = np.empty((L, 4))
    for l in range(L):
        cs[l, 0] = math.cos(th[l])
        cs[l, 1] = math.sin(th[l])
        cs[l, 2] = -cs[l, 1]
        cs[l, 3] = 1.0
    val = np.empty(nt)
    for e in range(nt):
        val[e] = cs[tlk[e], tk[e]]
    gG = np.zeros((ng, nmu))
    for i in range(nmu):
        gG[i, i] = 1.0
    if nj > 0:
        T1 = np.zeros((nb, ng))      # S_b Tb
        for e in range(nt):
            b = tr[e]
            l = blink[b]
            for a in range(nboff[l], nboff[l + 1]):
                T1[a, tc[e]] += Sb[a, b] * val[e]
        Kg = np.zeros((ng, ng))      # Tb^T S_b Tb
        for e in range(nt):
            i = tc[e]
            for j in range(ng):
                Kg[i, j] += val[e] * T1[tr[e], j]
        KJJ = Kg[nmu:, nmu:].copy()
        BJ = np.empty((nj, nmu))
        for i in range(nj):
            for j in range(nmu):
                BJ[i, j] = -Kg[nmu + i, j]
        piv = np.empty(nj, np.int64)
        lu_factor(KJJ, piv)
        lu_solve(KJJ, piv, BJ)
        for i in range(nj):
            for j in range(nmu):
                gG[nmu + i, j] = BJ[i, j]
    bG[:, :] = 0.0
    bP[:, :] = 0.0
    for e in range(nt):
        for j in range(nmu):
            bG[tr[e], j] += val[e] * gG[tc[e], j]
    if ne > 0 and njp > 0:
        gP = np.zeros((ng, ne))
        for k in range(njp):
            ow = jp[k, 4]
            a = th[ow] - ths[ow]
            ca, sa = math.cos(a), math.sin(a)
            for j in range(ne):
                gP[jp[k, 0], j] = ca * PJx[k, j] - sa * PJy[k, j]
                gP[jp[k, 1], j] = sa * PJx[k, j] + ca * PJy[k, j]
        for e in range(nt):
            for j in range(ne):
                bP[tr[e], j] += val[e] * gP[tc[e], j]
    return gG


# ---------------------------------------------------------------------- per link
@njit_in
def _rigid(z, Z, Y, L, nq):
    for l in range(L):
        c = math.cos(z[3 * l + 2])
        s = math.sin(z[3 * l + 2])
        for j in range(nq):
            zx, zy = Z[3 * l, j], Z[3 * l + 1, j]
            Y[3 * l, j] = c * zx + s * zy
            Y[3 * l + 1, j] = -s * zx + c * zy
            Y[3 * l + 2, j] = Z[3 * l + 2, j]


@njit_in
def _rigid_dot(z, Y, Zd, thd, Yd, L, nq):
    for l in range(L):
        c = math.cos(z[3 * l + 2])
        s = math.sin(z[3 * l + 2])
        for j in range(nq):
            zx, zy = Zd[3 * l, j], Zd[3 * l + 1, j]
            Yd[3 * l, j] = thd[l] * Y[3 * l + 1, j] + c * zx + s * zy
            Yd[3 * l + 1, j] = -thd[l] * Y[3 * l, j] - s * zx + c * zy
            Yd[3 * l + 2, j] = Zd[3 * l + 2, j]


@njit_in
def _state(q, st, ff, fo, fi, io, dims, z, Z, LU, piv, th, Y, bG, bP):
    L, nq = dims[D_L], dims[D_NQ]
    status = closure(q, st, ff, fo, fi, io, dims, z, Z, LU, piv)
    if status != OK:
        return status
    for l in range(L):
        th[l] = z[3 * l + 2]
    _rigid(z, Z, Y, L, nq)
    boundary(th, ff, fo, fi, io, dims, bG, bP)
    return OK


@njit_in
def _coeff(Y, l, bG, bP, b0, nbl, nq, nmu, ne, c):
    """The link's dense coefficient c_l (kp x r): Y_l on the G rows (q columns), bG on the
    N rows (master columns), bP on the E rows and I on the Phi rows (eta columns)."""
    m = nq + nmu
    c[:, :] = 0.0
    for g in range(3):
        for j in range(nq):
            c[g, j] = Y[3 * l + g, j]
    for b in range(nbl):
        for j in range(nmu):
            c[3 + b, nq + j] = bG[b0 + b, j]
        for j in range(ne):
            c[3 + nbl + b, m + j] = bP[b0 + b, j]
    for j in range(ne):
        c[3 + 2 * nbl + j, m + j] = 1.0


@njit_in
def _link_coeff(Y, l, bG, bP, nboff, nq, nmu, ne):
    """(k_l, c_l) of link l: its basis size and dense coefficient (see _coeff)."""
    b0 = nboff[l]
    nbl = nboff[l + 1] - b0
    kp = 3 + 2 * nbl + ne
    c = np.empty((kp, nq + nmu + ne))
    _coeff(Y, l, bG, bP, b0, nbl, nq, nmu, ne, c)
    return kp, c


@njit_in
def _view(ff, fo, field, off, n, m):
    o = fo[field] + off
    return ff[o:o + n * m].reshape((n, m))


@njit_in
def _add(A, B):
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            A[i, j] += B[i, j]
