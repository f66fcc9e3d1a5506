"""Numba kernels of the reduced model: ``ReducedModel(backend="numba")`` (reduction.py).

The same mathematics as the numpy path of ``ReducedModel`` (results agree to round-off,
test_reduction.py), as loops over the per-link structure:

- loop closure: Newton on Phi(z, q) = 0 (kinematics.py equations), warm-started from the
  last solution by z + Z dq, with sub-steps of at most 0.2 rad;
- the boundary rotation Tb(q) as an entry list (<= 2 nonzeros per row), the condensed
  boundary stiffness K_g = Tb^T S_b Tb, the junction Guyan solve;
- per link l the coefficient c_l(q) of W = Basis_l c_l has a fixed sparsity (rigid rows:
  q columns; boundary-shape rows: master columns; boundary-unit rows: eta columns;
  mode rows: identity on eta), so c_l^T A_l c_l is formed from the nonzero rows only.

All constants live in two flat arrays (floats ``ff``, ints ``fi``) with offset tables
(``fo``, ``io``) and a ``dims`` vector: one call carries few arguments (numba's dispatch
cost grows with the argument count).  Every kernel is ``@njit(cache=True)``.  Without numba
the module imports (``HAVE_NUMBA`` False) and ReducedModel uses numpy.
"""
from __future__ import annotations

import math

import numpy as np

try:  # pragma: no cover - depends on the environment
    import numba

    HAVE_NUMBA = True
    njit = numba.njit(cache=True, nogil=True)
    njit_fm = numba.njit(cache=True, nogil=True, fastmath=True)
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(f):
        return f

    njit_fm = njit

# dims
(D_L, D_NQ, D_NMU, D_NE, D_NG, D_NJ, D_NB, D_NP, D_NZ, D_NT, D_NTB, D_NJP, D_NACT,
 D_NS) = range(14)
N_DIMS = 14
# float fields
(F_TS, F_TG, F_CONST, F_J0, F_SB, F_THS, F_PJX, F_PJY, F_MH, F_KH, F_AB, F_WH, F_AH,
 F_CK) = range(14)
# int fields
(I_TL, I_TP, I_DRV, I_REF, I_NBOFF, I_TBR, I_TBC, I_TBL, I_TBK, I_JP, I_KO, I_KA,
 I_KC) = range(13)
# flags of evaluate()
WANT_MF, WANT_K, WANT_C, WANT_CK = 1, 2, 4, 8
OK, NOT_CONVERGED = 0, 1


def pack(fields: list[np.ndarray], dtype) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate arrays (flattened) into one; offsets[k]:offsets[k+1] is field k."""
    flat = [np.ascontiguousarray(a, dtype=dtype).ravel() for a in fields]
    off = np.zeros(len(flat) + 1, np.int64)
    off[1:] = np.cumsum([a.size for a in flat])
    return (np.concatenate(flat) if flat else np.zeros(0, dtype)), off


# ---------------------------------------------------------------------- small dense solve
@njit_fm
def solve(A, B):
    """X = A^{-1} B (B: n x k) by Gaussian elimination with partial pivoting.

    For the tiny systems here (n <= ~20) this is several times faster than numba's LAPACK
    binding (which copies, checks and allocates work space).  A singular pivot gives inf/nan,
    which the callers' finiteness checks catch.
    """
    n = A.shape[0]
    a = A.copy()
    x = B.copy()
    k = x.shape[1]
    for c in range(n):
        p = c
        amax = abs(a[c, c])
        for i in range(c + 1, n):
            if abs(a[i, c]) > amax:
                amax = abs(a[i, c])
                p = i
        if p != c:
            for j in range(n):
                t = a[c, j]
                a[c, j] = a[p, j]
                a[p, j] = t
            for j in range(k):
                t = x[c, j]
                x[c, j] = x[p, j]
                x[p, j] = t
        d = 1.0 / a[c, c]
        for i in range(c + 1, n):
            f = a[i, c] * d
            if f != 0.0:
                for j in range(c + 1, n):
                    a[i, j] -= f * a[c, j]
                for j in range(k):
                    x[i, j] -= f * x[c, j]
    for c in range(n - 1, -1, -1):
        d = 1.0 / a[c, c]
        for j in range(k):
            s = x[c, j]
            for i in range(c + 1, n):
                s -= a[c, i] * x[i, j]
            x[c, j] = s * d
    return x


@njit
def solve1(A, b):
    """solve() for a vector right-hand side."""
    return solve(A, np.ascontiguousarray(b).reshape((b.shape[0], 1)))[:, 0]


# ---------------------------------------------------------------------- closure
@njit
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


@njit
def _jacobian(z, tl, tp, ts, tg, J0, J):
    J[:, :] = J0
    for t in range(tl.shape[0]):
        l = tl[t]
        p = tp[t]
        th = z[3 * l + 2]
        J[2 * p, 3 * l + 2] += -tg[t] * ts[t] * math.sin(th)
        J[2 * p + 1, 3 * l + 2] += tg[t] * ts[t] * math.cos(th)


@njit
def closure(q, st, ff, fo, fi, io, dims, z, Z, J):
    """Solve Phi(z, q) = 0 warm-started from st = [z, q, Z, valid]; fills z, Z, J = Phi_z."""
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
        dmax = max(dmax, abs(q[k] - ql[k]))
    nsub = max(1, int(math.ceil(dmax / 0.2)))
    q0 = ql.copy()
    qk = np.empty(nq)
    E = np.zeros((nz, nq))
    for k in range(nq):
        E[2 * npair + k, k] = 1.0
    status = OK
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
            _jacobian(z, tl, tp, ts, tg, J0, J)
            dz = solve1(J, r)
            for i in range(nz):
                z[i] -= dz[i]
        if not conv:
            if _residual(z, qk, tl, tp, ts, tg, const, drv, ref, npair, nq, r) >= 1e-9:
                status = NOT_CONVERGED
                break
        _jacobian(z, tl, tp, ts, tg, J0, J)
        Zk = solve(J, E)
        for i in range(nz):
            zl[i] = z[i]
            for k in range(nq):
                Zl[i, k] = Zk[i, k]
                Z[i, k] = Zk[i, k]
        for k in range(nq):
            ql[k] = qk[k]
        valid = True
        st[nz + nq + nz * nq] = 1.0
    return status


@njit
def convective(z, J, za, zb, ff, fo, fi, io, dims):
    """Phi_z^{-1} c(za, zb) for columns za, zb (n_z x k)."""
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
    return solve(J, c)


# ---------------------------------------------------------------------- boundary
@njit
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
    nt = tr.shape[0]
    val = np.empty(nt)
    for e in range(nt):
        kd = tk[e]
        a = th[tlk[e]]
        if kd == 0:
            val[e] = math.cos(a)
        elif kd == 1:
            val[e] = math.sin(a)
        elif kd == 2:
            val[e] = -math.sin(a)
        else:
            val[e] = 1.0
    # link of each boundary row
    blink = np.empty(nb, np.int64)
    for l in range(nboff.shape[0] - 1):
        for a in range(nboff[l], nboff[l + 1]):
            blink[a] = l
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
        KJm = np.empty((nj, nmu))
        for i in range(nj):
            for j in range(nmu):
                KJm[i, j] = -Kg[nmu + i, j]
        BJ = solve(KJJ, KJm)
        for i in range(nj):
            for j in range(nmu):
                gG[nmu + i, j] = BJ[i, j]
    for i in range(nb):
        for j in range(nmu):
            bG[i, j] = 0.0
        for j in range(ne):
            bP[i, j] = 0.0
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


# ---------------------------------------------------------------------- sparse c products
# Per-link basis layout (k = 3 + 2 nb + ne + 3 columns, kp = k - 3 without J G):
#   [G (3) | N (nb) | E (nb) | Phi (ne) | J G (3)]
# coefficient c_l (k x r): G rows: Y_l on the q columns; N rows: bG_l on the master columns;
# E rows: bP_l on the eta columns; Phi rows: identity on the eta columns; J G rows: 0.
@njit_fm
def _cT_A(A, kcols, Yl, bGl, bPl, nq, nmu, ne, nb, U, with_q):
    """U[:, :kcols] = c_l^T A[:, :kcols] (r x kcols), from the nonzero rows of c_l only."""
    m = nq + nmu
    r = m + ne
    for i in range(r):
        for col in range(kcols):
            U[i, col] = 0.0
    if with_q:
        for j in range(nq):
            for a in range(3):
                v = Yl[a, j]
                for col in range(kcols):
                    U[j, col] += v * A[a, col]
    for j in range(nmu):
        for b in range(nb):
            v = bGl[b, j]
            if v != 0.0:
                for col in range(kcols):
                    U[nq + j, col] += v * A[3 + b, col]
    for j in range(ne):
        ph = 3 + 2 * nb + j
        for col in range(kcols):
            U[m + j, col] = A[ph, col]
        for b in range(nb):
            v = bPl[b, j]
            if v != 0.0:
                for col in range(kcols):
                    U[m + j, col] += v * A[3 + nb + b, col]


@njit_fm
def _U_c(U, Yl, bGl, bPl, nq, nmu, ne, nb, out, with_q, sym, row0):
    """out[i, j] += (U c_l)[i, j] for rows i >= row0 (j >= i if sym); q columns if with_q."""
    m = nq + nmu
    for i in range(row0, U.shape[0]):
        if with_q:
            for j in range(i if sym else 0, nq):
                s = 0.0
                for a in range(3):
                    s += U[i, a] * Yl[a, j]
                out[i, j] += s
        for j in range(max(i - nq, 0) if sym else 0, nmu):
            s = 0.0
            for b in range(nb):
                s += U[i, 3 + b] * bGl[b, j]
            out[i, nq + j] += s
        for j in range(max(i - m, 0) if sym else 0, ne):
            s = U[i, 3 + 2 * nb + j]
            for b in range(nb):
                s += U[i, 3 + nb + b] * bPl[b, j]
            out[i, m + j] += s


@njit_fm
def _c_v_el(bGl, bPl, nq, nmu, ne, nb, p, v):
    """v = c_el p (kp): basis coefficients of the elastic part of the motion p."""
    m = nq + nmu
    for a in range(3):
        v[a] = 0.0
    for b in range(nb):
        s = 0.0
        for j in range(nmu):
            s += bGl[b, j] * p[nq + j]
        v[3 + b] = s
        s = 0.0
        for j in range(ne):
            s += bPl[b, j] * p[m + j]
        v[3 + nb + b] = s
    for j in range(ne):
        v[3 + 2 * nb + j] = p[m + j]


@njit_fm
def _cT_w(Yl, bGl, bPl, nq, nmu, ne, nb, w, out):
    """out += c_l^T w (w on the first kp basis rows)."""
    m = nq + nmu
    for j in range(nq):
        s = 0.0
        for a in range(3):
            s += Yl[a, j] * w[a]
        out[j] += s
    for j in range(nmu):
        s = 0.0
        for b in range(nb):
            s += bGl[b, j] * w[3 + b]
        out[nq + j] += s
    for j in range(ne):
        s = w[3 + 2 * nb + j]
        for b in range(nb):
            s += bPl[b, j] * w[3 + nb + b]
        out[m + j] += s


@njit
def _mirror(A):
    n = A.shape[0]
    for i in range(n):
        for j in range(i):
            A[i, j] = A[j, i]


@njit
def _rigid(z, Z, Y, L, nq):
    for l in range(L):
        c = math.cos(z[3 * l + 2])
        s = math.sin(z[3 * l + 2])
        for j in range(nq):
            zx, zy = Z[3 * l, j], Z[3 * l + 1, j]
            Y[3 * l, j] = c * zx + s * zy
            Y[3 * l + 1, j] = -s * zx + c * zy
            Y[3 * l + 2, j] = Z[3 * l + 2, j]


@njit
def _rigid_dot(z, Y, Zd, thd, Yd, L, nq):
    for l in range(L):
        c = math.cos(z[3 * l + 2])
        s = math.sin(z[3 * l + 2])
        for j in range(nq):
            zx, zy = Zd[3 * l, j], Zd[3 * l + 1, j]
            Yd[3 * l, j] = thd[l] * Y[3 * l + 1, j] + c * zx + s * zy
            Yd[3 * l + 1, j] = -thd[l] * Y[3 * l, j] - s * zx + c * zy
            Yd[3 * l + 2, j] = Zd[3 * l + 2, j]


@njit
def _kinematic_state(q, st, ff, fo, fi, io, dims, z, Z, J, th, Y, bG, bP):
    L, nq = dims[D_L], dims[D_NQ]
    status = closure(q, st, ff, fo, fi, io, dims, z, Z, J)
    if status != OK:
        return status
    for l in range(L):
        th[l] = z[3 * l + 2]
    _rigid(z, Z, Y, L, nq)
    boundary(th, ff, fo, fi, io, dims, bG, bP)
    return OK


# ---------------------------------------------------------------------- matrices
@njit
def evaluate(q, qd, flags, st, ff, fo, fi, io, dims, M, C, K, F, CK):
    """Reduced matrices at (q, q_dot) into M, C, K, F (and CK = curvature rows) per flags."""
    L, nq, nmu, ne = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE]
    nb, nz, nact, ns = dims[D_NB], dims[D_NZ], dims[D_NACT], dims[D_NS]
    m = nq + nmu
    r = m + ne
    alpha = ff[fo[F_AB]]
    beta = ff[fo[F_AB] + 1]
    z = np.empty(nz)
    Z = np.empty((nz, nq))
    J = np.empty((nz, nz))
    th = np.empty(L)
    Y = np.empty((3 * L, nq))
    bG = np.empty((nb, nmu))
    bP = np.empty((nb, ne))
    status = _kinematic_state(q, st, ff, fo, fi, io, dims, z, Z, J, th, Y, bG, bP)
    if status != OK:
        return status
    want_mf = (flags & WANT_MF) != 0
    want_k = (flags & WANT_K) != 0
    want_c = (flags & WANT_C) != 0
    want_ck = (flags & WANT_CK) != 0
    thd = np.zeros(L)
    Yd = np.zeros((3 * L, nq))
    if want_c:
        zd = Z @ qd
        for l in range(L):
            thd[l] = zd[3 * l + 2]
        zb = np.empty((nz, nq))
        for i in range(nz):
            for j in range(nq):
                zb[i, j] = zd[i]
        Zd = convective(z, J, Z, zb, ff, fo, fi, io, dims)
        _rigid_dot(z, Y, Zd, thd, Yd, L, nq)
        C[:, :] = 0.0
    if want_mf or want_c:
        M[:, :] = 0.0
        F[:, :] = 0.0
    if want_k or want_c:
        K[:, :] = 0.0
    if want_ck:
        CK[:, :] = 0.0
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    ko = fi[io[I_KO]:io[I_KO + 1]]
    ka = fi[io[I_KA]:io[I_KA + 1]]
    kc = fi[io[I_KC]:io[I_KC + 1]]
    kmax = 0
    for l in range(L):
        kmax = max(kmax, 6 + 2 * (nboff[l + 1] - nboff[l]) + ne)
    UM = np.empty((r, kmax))
    UK = np.empty((r, kmax))
    UW = np.empty((r, kmax))
    UF = np.empty((r, nact))
    for l in range(L):
        b0, b1 = nboff[l], nboff[l + 1]
        nbl = b1 - b0
        kp = 3 + 2 * nbl + ne
        k = kp + 3
        Yl = Y[3 * l:3 * l + 3]
        bGl = bG[b0:b1]
        bPl = bP[b0:b1]
        if want_mf or want_c:
            Mh = ff[fo[F_MH] + ko[l]:fo[F_MH] + ko[l] + k * k].reshape((k, k))
            _cT_A(Mh, k if want_c else kp, Yl, bGl, bPl, nq, nmu, ne, nbl, UM, True)
            _U_c(UM, Yl, bGl, bPl, nq, nmu, ne, nbl, M, True, True, 0)
            Ah = ff[fo[F_AH] + ka[l]:fo[F_AH] + ka[l] + k * nact].reshape((k, nact))
            _cT_A(Ah, nact, Yl, bGl, bPl, nq, nmu, ne, nbl, UF, True)
            for i in range(r):
                for j in range(nact):
                    F[i, j] += UF[i, j]
        if want_k or want_c:
            Kh = ff[fo[F_KH] + ko[l]:fo[F_KH] + ko[l] + k * k].reshape((k, k))
            _cT_A(Kh, kp, Yl, bGl, bPl, nq, nmu, ne, nbl, UK, False)
            _U_c(UK, Yl, bGl, bPl, nq, nmu, ne, nbl, K, False, True, nq)
        if want_c:
            # q columns: U_M (G Yd + theta_dot J G Y)
            for i in range(r):
                for j in range(nq):
                    s = 0.0
                    for a in range(3):
                        s += UM[i, a] * Yd[3 * l + a, j] + UM[i, kp + a] * thd[l] * Y[3 * l + a, j]
                    C[i, j] += s
            # elastic columns: c^T (2 theta_dot W + alpha M + beta K) c_el
            Wh = ff[fo[F_WH] + ko[l]:fo[F_WH] + ko[l] + k * k].reshape((k, k))
            _cT_A(Wh, kp, Yl, bGl, bPl, nq, nmu, ne, nbl, UW, True)
            w2 = 2.0 * thd[l]
            for i in range(r):
                for col in range(kp):
                    UW[i, col] = w2 * UW[i, col] + alpha * UM[i, col] + beta * UK[i, col]
            _U_c(UW, Yl, bGl, bPl, nq, nmu, ne, nbl, C, False, False, 0)
        if want_ck:
            Ck = ff[fo[F_CK] + kc[l]:fo[F_CK] + kc[l] + ns * k].reshape((ns, k))
            _U_c(Ck, Yl, bGl, bPl, nq, nmu, ne, nbl, CK, False, False, 0)
    if want_mf or want_c:
        _mirror(M)
    if want_k or want_c:
        _mirror(K)
    return OK


@njit
def accel(p, pd, tau, st, ff, fo, fi, io, dims, out):
    """p_ddot of eq. 9 into out: M~ p_ddot = F~ tau - C~ p_dot - K~ p (vector forms)."""
    L, nq, nmu, ne = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE]
    nb, nz, nact = dims[D_NB], dims[D_NZ], dims[D_NACT]
    m = nq + nmu
    r = m + ne
    alpha = ff[fo[F_AB]]
    beta = ff[fo[F_AB] + 1]
    q = p[:nq].copy()
    qd = pd[:nq].copy()
    z = np.empty(nz)
    Z = np.empty((nz, nq))
    J = np.empty((nz, nz))
    th = np.empty(L)
    Y = np.empty((3 * L, nq))
    bG = np.empty((nb, nmu))
    bP = np.empty((nb, ne))
    status = _kinematic_state(q, st, ff, fo, fi, io, dims, z, Z, J, th, Y, bG, bP)
    if status != OK:
        return status
    # convective: T S_dot q_dot needs z_qq[zd, zd]
    zd = Z @ qd
    za = np.empty((nz, 1))
    for i in range(nz):
        za[i, 0] = zd[i]
    zc = convective(z, J, za, za, ff, fo, fi, io, dims)
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    ko = fi[io[I_KO]:io[I_KO + 1]]
    ka = fi[io[I_KA]:io[I_KA + 1]]
    kmax = 0
    for l in range(L):
        kmax = max(kmax, 6 + 2 * (nboff[l + 1] - nboff[l]) + ne)
    M = np.zeros((r, r))
    f = np.zeros(r)
    U = np.empty((r, kmax))
    vp = np.empty(kmax)
    vd = np.empty(kmax)
    w = np.empty(kmax)
    for l in range(L):
        b0, b1 = nboff[l], nboff[l + 1]
        nbl = b1 - b0
        kp = 3 + 2 * nbl + ne
        k = kp + 3
        Yl = Y[3 * l:3 * l + 3]
        bGl = bG[b0:b1]
        bPl = bP[b0:b1]
        o = ko[l]
        Mh = ff[fo[F_MH] + o:fo[F_MH] + o + k * k].reshape((k, k))
        Kh = ff[fo[F_KH] + o:fo[F_KH] + o + k * k].reshape((k, k))
        Wh = ff[fo[F_WH] + o:fo[F_WH] + o + k * k].reshape((k, k))
        Ah = ff[fo[F_AH] + ka[l]:fo[F_AH] + ka[l] + k * nact].reshape((k, nact))
        _cT_A(Mh, kp, Yl, bGl, bPl, nq, nmu, ne, nbl, U, True)
        _U_c(U, Yl, bGl, bPl, nq, nmu, ne, nbl, M, True, True, 0)
        thd = zd[3 * l + 2]
        _c_v_el(bGl, bPl, nq, nmu, ne, nbl, p, vp)
        _c_v_el(bGl, bPl, nq, nmu, ne, nbl, pd, vd)
        # T S_dot q_dot in basis coordinates: G rows and J G rows
        c = math.cos(th[l])
        s = math.sin(th[l])
        zx, zy = zc[3 * l, 0], zc[3 * l + 1, 0]
        y0 = 0.0
        y1 = 0.0
        y2 = 0.0
        for j in range(nq):
            y0 += Yl[0, j] * qd[j]
            y1 += Yl[1, j] * qd[j]
            y2 += Yl[2, j] * qd[j]
        s0 = thd * y1 + c * zx + s * zy
        s1 = -thd * y0 - s * zx + c * zy
        s2 = zc[3 * l + 2, 0]
        j0, j1, j2 = thd * y0, thd * y1, thd * y2
        w2 = 2.0 * thd
        for a in range(kp):
            acc = 0.0
            for col in range(nact):
                acc += Ah[a, col] * tau[col]
            acc -= (Mh[a, 0] * s0 + Mh[a, 1] * s1 + Mh[a, 2] * s2
                    + Mh[a, kp] * j0 + Mh[a, kp + 1] * j1 + Mh[a, kp + 2] * j2)
            for b in range(3, kp):
                acc -= ((alpha * Mh[a, b] + w2 * Wh[a, b]) * vd[b]
                        + Kh[a, b] * (vp[b] + beta * vd[b]))
            w[a] = acc
        _cT_w(Yl, bGl, bPl, nq, nmu, ne, nbl, w, f)
    _mirror(M)
    sol = solve1(M, f)
    for i in range(r):
        out[i] = sol[i]
    return OK


@njit
def rk4_run(y0, taus, h, n_steps, sample_every, st, ff, fo, fi, io, dims, out):
    """RK4 of eq. 9 over n_steps with tau held per step (taus: n_steps x n_act); samples into out."""
    r = y0.shape[0] // 2
    y = y0.copy()
    a = np.empty(r)
    k1 = np.empty(2 * r)
    k2 = np.empty(2 * r)
    k3 = np.empty(2 * r)
    k4 = np.empty(2 * r)
    yt = np.empty(2 * r)
    isamp = 0
    for i in range(out.shape[1]):
        out[0, i] = y[i]
    for n in range(n_steps):
        tau = taus[n]
        for stage in range(4):
            if stage == 0:
                yt[:] = y
            elif stage == 1:
                yt[:] = y + 0.5 * h * k1
            elif stage == 2:
                yt[:] = y + 0.5 * h * k2
            else:
                yt[:] = y + h * k3
            status = accel(yt[:r], yt[r:], tau, st, ff, fo, fi, io, dims, a)
            if status != OK:
                return -1 - n
            kk = k1 if stage == 0 else (k2 if stage == 1 else (k3 if stage == 2 else k4))
            kk[:r] = yt[r:]
            kk[r:] = a
        y += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if (n + 1) % sample_every == 0:
            isamp += 1
            for i in range(out.shape[1]):
                out[isamp, i] = y[i]
    return isamp + 1
