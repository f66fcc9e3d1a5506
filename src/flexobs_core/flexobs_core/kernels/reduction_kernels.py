"""Numba kernels of the reduced model: ``ReducedModel(backend="numba")`` (reduction.py).

The same mathematics as the numpy path of ``ReducedModel`` (results agree to round-off,
test_reduction.py), organised for small dense BLAS products:

- loop closure (eq. 1): the one compiled closure, ``closure_kernels``, on the packed closure
  fields (the warm start ``st`` is its W); one LU of Phi_z at the solution serves
  Z = dz/dq and the convective terms; small dense algebra: ``linalg``;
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

from flexobs_core.kernels import closure_kernels as ck
from flexobs_core.kernels.jit import HAVE_NUMBA, njit  # noqa: F401
from flexobs_core.kernels.jit import njit_internal as njit_in
from flexobs_core.kernels.linalg import lu_factor, lu_solve

# dims
(D_L, D_NQ, D_NMU, D_NE, D_NG, D_NJ, D_NB, D_NP, D_NZ, D_NT, D_NTB, D_NJP, D_NACT,
 D_NS) = range(14)
N_DIMS = 14
# float fields
(F_TS, F_TG, F_CONST, F_SB, F_THS, F_PJX, F_PJY, F_AB, F_MH, F_KH, F_WH, F_MJ, F_AH,
 F_CK, F_MWK, F_MG, F_MKW) = range(17)
N_FFIELDS = 17
# int fields: OFF = per-link offsets (L+1) x 5 into MH/KH/WH, MJ/MG, AH, CK, MWK = [M | W | K]
# (F_MKW = [M; K; W] stacked vertically, 3 kp x kp per link: at 3 x the MH offset)
(I_TL, I_TP, I_DRV, I_REF, I_NBOFF, I_TBR, I_TBC, I_TBL, I_TBK, I_JP, I_BLINK,
 I_OFF) = range(12)
N_IFIELDS = 12
# flags of evaluate()
WANT_MF, WANT_K, WANT_C, WANT_CK = 1, 2, 4, 8
OK, NOT_CONVERGED = ck.OK, ck.NOT_CONVERGED


def pack(fields: list[np.ndarray], dtype) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate arrays (flattened) into one; offsets[k]:offsets[k+1] is field k."""
    flat = [np.ascontiguousarray(a, dtype=dtype).ravel() for a in fields]
    off = np.zeros(len(flat) + 1, np.int64)
    off[1:] = np.cumsum([a.size for a in flat])
    return (np.concatenate(flat) if flat else np.zeros(0, dtype)), off


# ---------------------------------------------------------------------- closure
@njit_in
def _cs(ff, fo, fi, io):
    """The closure structure (closure_kernels' ``cs``) from the packed fields."""
    return (fi[io[I_TP]:io[I_TP + 1]], fi[io[I_TL]:io[I_TL + 1]], ff[fo[F_TS]:fo[F_TS + 1]],
            ff[fo[F_TG]:fo[F_TG + 1]], ff[fo[F_CONST]:fo[F_CONST + 1]],
            fi[io[I_DRV]:io[I_DRV + 1]], fi[io[I_REF]:io[I_REF + 1]])


@njit_in
def closure(q, st, ff, fo, fi, io, dims, z, Z, LU, piv):
    """Solve Phi(z, q) = 0 from the warm start st (closure_kernels' W, updated in place), by
    Newton only (no chord iterations, as ReducedModel's LoopClosure: module docstring there);
    fills z, Z = dz/dq and the LU factors (LU, piv) of Phi_z at the solution.  A failure
    (non-finite q included) returns NOT_CONVERGED and leaves st as it was."""
    zs, Phi, LUs, pivs, Zs, status, res, qf = ck.solve_state(q, st, z, False, 1e-12, 30, False,
                                                             _cs(ff, fo, fi, io))
    if status != ck.OK:
        return NOT_CONVERGED
    z[:] = zs
    Z[:, :] = Zs
    LU[:, :] = LUs
    piv[:] = pivs
    return OK


@njit_in
def convective(z, LU, piv, za, zb, ff, fo, fi, io, dims):
    """Phi_z^{-1} c(za, zb) for columns za, zb (n_z x k): z_qq[a, b] (closure_kernels)."""
    return ck.convective(z, LU, piv, za, zb, _cs(ff, fo, fi, io))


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
