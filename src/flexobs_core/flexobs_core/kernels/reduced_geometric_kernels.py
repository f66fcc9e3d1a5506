"""Numba kernels of the reduced model's geometric stiffness (issue #21): ``reduced_geometric``.

The same equations as ``reduced_geometric.ReducedGeometric`` (R1: K~_G = sum_l c_l^T (sum_e
N_e Ghat_e) c_l; R2: the axial forces of the rigid motion's velocity loading by the per-link
static condensation and one boundary solve), on the constants appended to the reduction
kernels' flat arrays (fields ``GF_*`` / ``GI_*`` after ``reduction_kernels``' own):

- :func:`axial_accel` + :func:`link_force`: the hooks of ``reduction_kernels.accel`` (the
  vector form of eq. 9, used by the RK4 simulation and the EKF's q-column differences);
- :func:`geometric`: K~_G(q, q_dot) and the exact q_dot derivatives d(K~_G p)/d q_dot_k
  (N is linear in the rigid accelerations a_l, which are a quadratic form in q_dot:
  da_l/dq_dot_k = 2 B_l(q_dot, e_k)) for ``ReducedModel.matrices`` and the EKF's ``predict``.

Off (``GI_ON`` 0: the mechanism's ``geometric_stiffness`` false, or no elements) every kernel
returns at once.
"""
from __future__ import annotations

import math

import numpy as np

from . import reduction_kernels as rk
from .reduction_kernels import (
    D_L,
    D_NB,
    D_NE,
    D_NG,
    D_NMU,
    D_NQ,
    D_NZ,
    lu_factor,
    lu_solve,
    njit,
    njit_in,
)

# fields appended after reduction_kernels' (ReducedGeometric.float_fields / int_fields)
GF_LB, GF_NB, GF_NA, GF_GH = (rk.N_FFIELDS + k for k in range(4))
GI_ON, GI_EOFF, GI_NBOFF, GI_GHOFF = (rk.N_IFIELDS + k for k in range(4))


@njit_in
def active(fi, io):
    """True when the geometric fields are there and switched on."""
    return io.shape[0] > GI_GHOFF + 1 and fi[io[GI_ON]] != 0


@njit_in
def rigid_acc(l, th, Y, za, zb, qa, qb, zc, out, scale):
    """out = scale B_l(qa, qb): the symmetric bilinear form of link l's rigid acceleration
    coefficients a_l = [Y_dot_l q_dot; theta_dot_l Y_l q_dot] (a_l = B_l(q_dot, q_dot)).
    za = Z qa, zb = Z qb, zc = Phi_z^-1 c(za, zb) (reduction_kernels.convective)."""
    nq = Y.shape[1]
    tha, thb = 0.5 * za[3 * l + 2], 0.5 * zb[3 * l + 2]
    for g in range(3):
        ya = 0.0
        yb = 0.0
        for j in range(nq):
            ya += Y[3 * l + g, j] * qa[j]
            yb += Y[3 * l + g, j] * qb[j]
        out[3 + g] = tha * yb + thb * ya          # theta_dot Y q_dot (symmetrised)
    c, s = math.cos(th[l]), math.sin(th[l])
    zx, zy = zc[3 * l], zc[3 * l + 1]
    out[0] = scale * (out[4] + c * zx + s * zy)
    out[1] = scale * (-out[3] - s * zx + c * zy)
    out[2] = scale * zc[3 * l + 2]
    for g in range(3):
        out[3 + g] *= scale


@njit_in
def axial(th, A, ff, fo, fi, io, dims, N):
    """Eq. R2 for ncol right-hand sides: A (L x 6 x ncol) rigid acceleration coefficients,
    N (n_elements x ncol) the axial forces (linear in A).  Tb(q) as its entry list
    (<= 2 per row, reduction_kernels.boundary), K_g = Tb^T S_b Tb over entry pairs of a link."""
    L, nb, ng = dims[D_L], dims[D_NB], dims[D_NG]
    ncol = A.shape[2]
    nboff = fi[io[rk.I_NBOFF]:io[rk.I_NBOFF + 1]]
    eoff = fi[io[GI_EOFF]:io[GI_EOFF + 1]]
    nboffg = fi[io[GI_NBOFF]:io[GI_NBOFF + 1]]
    tr = fi[io[rk.I_TBR]:io[rk.I_TBR + 1]]
    tc = fi[io[rk.I_TBC]:io[rk.I_TBC + 1]]
    tlk = fi[io[rk.I_TBL]:io[rk.I_TBL + 1]]
    tk = fi[io[rk.I_TBK]:io[rk.I_TBK + 1]]
    Sb = ff[fo[rk.F_SB]:fo[rk.F_SB + 1]].reshape((nb, nb))
    Lb = ff[fo[GF_LB]:fo[GF_LB + 1]]
    NB = ff[fo[GF_NB]:fo[GF_NB + 1]]
    NA = ff[fo[GF_NA]:fo[GF_NA + 1]]
    nt = tr.shape[0]
    val = np.empty(nt)
    for e in range(nt):
        kind = tk[e]                  # 0: cos, 1: sin, 2: -sin, 3: 1 (reduction._setup_fast)
        ang = th[tlk[e]]
        val[e] = math.cos(ang) if kind == 0 else (math.sin(ang) if kind == 1 else
                                                  (-math.sin(ang) if kind == 2 else 1.0))
    # link-axes boundary loads fb = L_l a_l, global ones Tb^T fb, K_g = Tb^T S_b Tb
    fb = np.zeros((nb, ncol))
    for l in range(L):
        for b in range(nboff[l], nboff[l + 1]):
            for k in range(6):
                v = Lb[6 * b + k]
                for j in range(ncol):
                    fb[b, j] += v * A[l, k, j]
    ug = np.zeros((ng, ncol))
    Kg = np.zeros((ng, ng))
    for e in range(nt):
        for j in range(ncol):
            ug[tc[e], j] += val[e] * fb[tr[e], j]
        for f in range(nt):
            if tlk[f] == tlk[e]:
                Kg[tc[e], tc[f]] += val[e] * val[f] * Sb[tr[e], tr[f]]
    piv = np.empty(ng, np.int64)
    lu_factor(Kg, piv)
    lu_solve(Kg, piv, ug)
    ub = np.zeros((nb, ncol))
    for e in range(nt):
        for j in range(ncol):
            ub[tr[e], j] += val[e] * ug[tc[e], j]
    for l in range(L):
        b0 = nboff[l]
        nbl = nboff[l + 1] - b0
        for e in range(eoff[l], eoff[l + 1]):
            o = nboffg[l] + (e - eoff[l]) * nbl
            for j in range(ncol):
                s = 0.0
                for b in range(nbl):
                    s += NB[o + b] * ub[b0 + b, j]
                for k in range(6):
                    s += NA[6 * e + k] * A[l, k, j]
                N[e, j] = s


@njit_in
def axial_accel(th, Y, za, zc, qd, ff, fo, fi, io, dims):
    """N_e (n_elements) at the state of ``reduction_kernels.accel`` (za = Z q_dot,
    zc = z_qq[za, za] there); empty when off."""
    if not active(fi, io):
        return np.zeros(0)
    L = dims[D_L]
    eoff = fi[io[GI_EOFF]:io[GI_EOFF + 1]]
    A = np.empty((L, 6, 1))
    a6 = np.empty(6)
    for l in range(L):
        rigid_acc(l, th, Y, za, za, qd, qd, zc, a6, 1.0)
        for k in range(6):
            A[l, k, 0] = a6[k]
    N = np.empty((eoff[L], 1))
    axial(th, A, ff, fo, fi, io, dims, N)
    return N[:, 0]


@njit_in
def _ghat(ff, fo, fi, io, l, e, kp):
    ghoff = fi[io[GI_GHOFF]:io[GI_GHOFF + 1]]
    eoff = fi[io[GI_EOFF]:io[GI_EOFF + 1]]
    o = fo[GF_GH] + ghoff[l] + (e - eoff[l]) * kp * kp
    return ff[o:o + kp * kp].reshape((kp, kp))


@njit_in
def link_force(l, N, c, p, ff, fo, fi, io, w):
    """w -= sum_e N_e Ghat_e (c_l p): link l's geometric force in its basis coordinates
    (eq. R1 in vector form; the hook of ``reduction_kernels.accel``)."""
    if N.shape[0] == 0:
        return
    eoff = fi[io[GI_EOFF]:io[GI_EOFF + 1]]
    if eoff[l + 1] == eoff[l]:
        return
    kp, r = c.shape
    v = np.zeros(kp)
    for a in range(3, kp):            # Ghat has zero rigid rows and columns
        for j in range(r):
            v[a] += c[a, j] * p[j]
    for e in range(eoff[l], eoff[l + 1]):
        Gh = _ghat(ff, fo, fi, io, l, e, kp)
        n = N[e]
        for a in range(3, kp):
            t = 0.0
            for b in range(3, kp):
                t += Gh[a, b] * v[b]
            w[a] -= n * t


@njit_in
def _add_projected(c, G0, T, nq, KG, DG):
    """KG += c^T G0 c, DG += c^T T over the elastic rows of c (rows >= 3; their q columns are
    zero): explicit loops, cheaper than BLAS calls at these sizes (k_l <= ~20)."""
    kp, r = c.shape
    tmp = np.zeros((kp, r))
    for a in range(3, kp):
        for b in range(3, kp):
            g = G0[a, b]
            if g != 0.0:
                for j in range(nq, r):
                    tmp[a, j] += g * c[b, j]
    for a in range(3, kp):
        for i in range(nq, r):
            ca = c[a, i]
            if ca != 0.0:
                for j in range(nq, r):
                    KG[i, j] += ca * tmp[a, j]
                for k in range(nq):
                    DG[i, k] += ca * T[a, k]


@njit
def geometric(q, qd, p, st, ff, fo, fi, io, dims, KG, DG):
    """K~_G(q, q_dot) (r x r) into KG and DG[:, k] = d(K~_G p)/d q_dot_k (r x n_q), exact:
    N(q, q_dot) is linear in a_l = B_l(q_dot, q_dot), so dN/dq_dot_k = N(2 B(q_dot, e_k)).
    Zeros when off.  Returns OK or the loop-closure failure status."""
    KG[:, :] = 0.0
    DG[:, :] = 0.0
    if not active(fi, io):
        return rk.OK
    L, nq, nmu, ne, nb, nz = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE], dims[D_NB], dims[D_NZ]
    z, th = np.empty(nz), np.empty(L)                 # the state of reduction_kernels._state
    Z, Y = np.empty((nz, nq)), np.empty((3 * L, nq))
    LU, piv = np.empty((nz, nz)), np.empty(nz, np.int64)
    bG, bP = np.empty((nb, nmu)), np.empty((nb, ne))
    status = rk._state(q, st, ff, fo, fi, io, dims, z, Z, LU, piv, th, Y, bG, bP)
    if status != rk.OK:
        return status
    ncol = nq + 1
    ZA = np.empty((nz, ncol))
    ZB = np.empty((nz, ncol))
    za = np.dot(Z, qd)
    for i in range(nz):
        for j in range(ncol):
            ZA[i, j] = za[i]
        ZB[i, 0] = za[i]
        for k in range(nq):
            ZB[i, 1 + k] = Z[i, k]
    zc = rk.convective(z, LU, piv, ZA, ZB, ff, fo, fi, io, dims)
    A = np.empty((L, 6, ncol))
    a6 = np.empty(6)
    ek = np.zeros(nq)
    for j in range(ncol):
        zcj = zc[:, j].copy()
        zbj = ZB[:, j].copy()
        if j > 0:
            ek[:] = 0.0
            ek[j - 1] = 1.0
        for l in range(L):
            if j == 0:
                rigid_acc(l, th, Y, za, za, qd, qd, zcj, a6, 1.0)
            else:
                rigid_acc(l, th, Y, za, zbj, qd, ek, zcj, a6, 2.0)
            for k in range(6):
                A[l, k, j] = a6[k]
    eoff = fi[io[GI_EOFF]:io[GI_EOFF + 1]]
    N = np.empty((eoff[L], ncol))
    axial(th, A, ff, fo, fi, io, dims, N)
    nboff = fi[io[rk.I_NBOFF]:io[rk.I_NBOFF + 1]]
    for l in range(L):
        if eoff[l + 1] == eoff[l]:
            continue
        kp, c = rk._link_coeff(Y, l, bG, bP, nboff, nq, nmu, ne)
        r = c.shape[1]
        G0 = np.zeros((kp, kp))
        v = np.zeros(kp)
        for a in range(3, kp):
            for j in range(r):
                v[a] += c[a, j] * p[j]
        T = np.zeros((kp, nq))
        for e in range(eoff[l], eoff[l + 1]):
            Gh = _ghat(ff, fo, fi, io, l, e, kp)
            n0 = N[e, 0]
            for a in range(3, kp):
                gv = 0.0
                for b in range(3, kp):
                    G0[a, b] += n0 * Gh[a, b]
                    gv += Gh[a, b] * v[b]
                for k in range(nq):
                    T[a, k] += N[e, 1 + k] * gv
        _add_projected(c, G0, T, nq, KG, DG)
    return rk.OK
