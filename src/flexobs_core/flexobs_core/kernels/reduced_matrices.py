"""Numba kernels of the reduced matrices (eq. 7) and accelerations (eq. 9): ``evaluate`` (M~, C~
parts, K~, F~ and the curvature rows from the per-link superelement blocks), ``accel``,
``combine`` (C~ from its q_dot-linear parts), the curvatures of the sensors and an RK4 run.

Layout constants, small dense algebra, the loop closure and the boundary rotation are in
``reduction_kernels``; the numpy reference is ``reduction/reduced_model.py`` (agreement:
test_backend_agreement.py).
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels import reduced_geometric_kernels as rgk
from flexobs_core.kernels.jit import njit
from flexobs_core.kernels.jit import njit_internal as njit_in
from flexobs_core.kernels.linalg import spd_solve
from flexobs_core.kernels.reduction_kernels import (
    D_L,
    D_NACT,
    D_NB,
    D_NE,
    D_NMU,
    D_NQ,
    D_NS,
    D_NZ,
    F_AB,
    F_AH,
    F_CK,
    F_MG,
    F_MH,
    F_MJ,
    F_MKW,
    F_MWK,
    I_NBOFF,
    I_OFF,
    OK,
    WANT_C,
    WANT_CK,
    WANT_K,
    WANT_MF,
    _add,
    _coeff,
    _link_coeff,
    _rigid_dot,
    _state,
    _view,
    boundary,
    convective,
)


# ---------------------------------------------------------------------- matrices
@njit_in
def reduced_state(q, st, ff, fo, fi, io, dims):
    """The configuration-dependent state at q in fresh work arrays: (status, z, Z, LU, piv,
    theta, Y, bG, bP) of ``reduction_kernels._state`` (the loop closure, the rigid rows Y and
    the boundary rotation); status OK or the loop-closure failure."""
    L, nq, nmu, ne = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE]
    nb, nz = dims[D_NB], dims[D_NZ]
    z = np.empty(nz)
    Z = np.empty((nz, nq))
    LU = np.empty((nz, nz))
    piv = np.empty(nz, np.int64)
    th = np.empty(L)
    Y = np.empty((3 * L, nq))
    bG = np.empty((nb, nmu))
    bP = np.empty((nb, ne))
    status = _state(q, st, ff, fo, fi, io, dims, z, Z, LU, piv, th, Y, bG, bP)
    return status, z, Z, LU, piv, th, Y, bG, bP


@njit
def evaluate(q, flags, st, ff, fo, fi, io, dims, M, Cb, K, F, CK):
    """Reduced matrices at q into M, K, F, the curvature rows CK, and (WANT_C) the damping /
    Coriolis matrix in its exact linear form C~(q, q_dot) = Cb[0] + sum_j q_dot_j Cb[1 + j].

    Per link (kp basis columns, c = c_l dense kp x r): M~ += c^T M_l c, K~ += c^T K_l c,
    F~ += c^T A_l, C_kappa += Ck_l c, and d C~ / d q_dot_j += 2 (d theta_dot_l/d q_dot_j)
    c^T W_l c + c^T (M_G dY_dot/dq_dot_j + M_J (d theta_dot_l/d q_dot_j) Y_l) on the q
    columns (K_l, W_l, Ck_l have their rigid columns zeroed: they act on c_el)."""
    L, nq, nmu, ne = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE]
    nz, nact = dims[D_NZ], dims[D_NACT]
    r = nq + nmu + ne
    alpha = ff[fo[F_AB]]
    beta = ff[fo[F_AB] + 1]
    status, z, Z, LU, piv, th, Y, bG, bP = reduced_state(q, st, ff, fo, fi, io, dims)
    if status != OK:
        return status
    want_c = (flags & WANT_C) != 0
    want_mf = (flags & WANT_MF) != 0 or want_c
    want_k = (flags & WANT_K) != 0 or want_c
    want_ck = (flags & WANT_CK) != 0
    nqq = nq * nq
    Yd = np.zeros((3 * L, nqq))       # [dY_dot/dq_dot_j]_j
    if want_c:
        ZA = np.empty((nz, nqq))
        ZB = np.empty((nz, nqq))
        for j in range(nq):
            for i in range(nq):
                for a in range(nz):
                    ZA[a, j * nq + i] = Z[a, i]
                    ZB[a, j * nq + i] = Z[a, j]
        Zd = convective(z, LU, piv, ZA, ZB, ff, fo, fi, io, dims)
        thj = np.empty(L)
        Ydj = np.empty((3 * L, nq))
        for j in range(nq):
            for l in range(L):
                thj[l] = Z[3 * l + 2, j]
            _rigid_dot(z, Y, Zd[:, j * nq:(j + 1) * nq].copy(), thj, Ydj, L, nq)
            for a in range(3 * L):
                for i in range(nq):
                    Yd[a, j * nq + i] = Ydj[a, i]
        Cb[:, :, :] = 0.0
    if want_mf:
        M[:, :] = 0.0
        F[:, :] = 0.0
    if want_k:
        K[:, :] = 0.0
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    off = fi[io[I_OFF]:io[I_OFF + 1]].reshape((L + 1, 5))
    # rows of [M_l; K_l; W_l] c needed, and the columns of B = [M_l c | K_l c | W_l c | A_l |
    # MJ_l A1 + MG_l A2]: per link two BLAS products (X = [M; K; W] c, c^T B) instead of ten
    nblk = 3 if want_c else (2 if want_k else (1 if want_mf else 0))
    ncol = nblk * r + (nact if want_mf else 0) + (nqq if want_c else 0)
    A1 = np.empty((3, nqq))
    A2 = np.empty((3, nqq))
    for l in range(L):
        kp, c = _link_coeff(Y, l, bG, bP, nboff, nq, nmu, ne)
        if ncol > 0:
            X = np.dot(_view(ff, fo, F_MKW, 3 * off[l, 0], nblk * kp, kp), c)
            B = np.empty((kp, ncol))
            for a in range(kp):
                for k in range(nblk):
                    for j in range(r):
                        B[a, k * r + j] = X[k * kp + a, j]
            o = nblk * r
            if want_mf:
                Ah = _view(ff, fo, F_AH, off[l, 2], kp, nact)
                for a in range(kp):
                    for j in range(nact):
                        B[a, o + j] = Ah[a, j]
                o += nact
            if want_c:
                MJ = _view(ff, fo, F_MJ, off[l, 1], kp, 3)
                MG = _view(ff, fo, F_MG, off[l, 1], kp, 3)
                for g in range(3):
                    for j in range(nq):
                        d = Z[3 * l + 2, j]
                        for i in range(nq):
                            A1[g, j * nq + i] = d * Y[3 * l + g, i]
                            A2[g, j * nq + i] = Yd[3 * l + g, j * nq + i]
                for a in range(kp):
                    for m in range(nqq):
                        B[a, o + m] = (MJ[a, 0] * A1[0, m] + MJ[a, 1] * A1[1, m] + MJ[a, 2] * A1[2, m]
                                       + MG[a, 0] * A2[0, m] + MG[a, 1] * A2[1, m] + MG[a, 2] * A2[2, m])
            CB = np.dot(c.T, B)                  # r x ncol: c^T M_l c | c^T K_l c | ...
            if want_mf:
                for a in range(r):
                    for j in range(r):
                        M[a, j] += CB[a, j]
                    for j in range(nact):
                        F[a, j] += CB[a, nblk * r + j]
            if want_k:
                for a in range(r):
                    for j in range(r):
                        K[a, j] += CB[a, r + j]
            if want_c:
                o = 3 * r + nact
                for j in range(nq):
                    w2 = 2.0 * Z[3 * l + 2, j]
                    Cj = Cb[1 + j]
                    for a in range(r):
                        for i in range(nq):
                            Cj[a, i] += CB[a, o + j * nq + i]
                        for i in range(nq, r):
                            Cj[a, i] += w2 * CB[a, 2 * r + i]
    if want_c:
        for a in range(r):
            for i in range(nq, r):
                Cb[0, a, i] = alpha * M[a, i] + beta * K[a, i]
    if want_ck:
        curvature_rows(Y, bG, bP, ff, fo, fi, io, dims, CK)
    return OK


@njit_in
def curvature_rows(Y, bG, bP, ff, fo, fi, io, dims, CK):
    """C_kappa~ = sum_l Ck_l c_l (ns x r) from the state's Y, bG, bP (see evaluate)."""
    L, nq, nmu, ne, ns = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE], dims[D_NS]
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    off = fi[io[I_OFF]:io[I_OFF + 1]].reshape((L + 1, 5))
    CK[:, :] = 0.0
    for l in range(L):
        kp, c = _link_coeff(Y, l, bG, bP, nboff, nq, nmu, ne)
        _add(CK, np.dot(_view(ff, fo, F_CK, off[l, 3], ns, kp), c))


@njit
def curvature_at_angles(th, p, ff, fo, fi, io, dims, out):
    """C_kappa~(theta) p into out (ns): the curvatures depend on the configuration only
    through the link angles theta (L) of the boundary rotation Tb and Psi_J (boundary());
    Ck_l has zero rigid columns, so Y does not enter.  For the q columns of the measurement
    Jacobian by differences in theta (Observer backend numba)."""
    L, nq, nmu, ne, ns, nb = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE], dims[D_NS], dims[D_NB]
    m = nq + nmu
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    off = fi[io[I_OFF]:io[I_OFF + 1]].reshape((L + 1, 5))
    bG = np.empty((nb, nmu))
    bP = np.empty((nb, ne))
    boundary(th, ff, fo, fi, io, dims, bG, bP)
    for i in range(ns):
        out[i] = 0.0
    for l in range(L):
        b0 = nboff[l]
        nbl = nboff[l + 1] - b0
        kp = 3 + 2 * nbl + ne
        Ck = _view(ff, fo, F_CK, off[l, 3], ns, kp)
        for b in range(nbl):          # c_l p on the N and E rows, then the Phi rows
            vn = 0.0
            for j in range(nmu):
                vn += bG[b0 + b, j] * p[nq + j]
            ve = 0.0
            for j in range(ne):
                ve += bP[b0 + b, j] * p[m + j]
            for i in range(ns):
                out[i] += Ck[i, 3 + b] * vn + Ck[i, 3 + nbl + b] * ve
        for j in range(ne):
            for i in range(ns):
                out[i] += Ck[i, 3 + 2 * nbl + j] * p[m + j]


@njit
def combine(Cb, qd, C):
    """C = Cb[0] + sum_j qd_j Cb[1 + j]."""
    n = C.shape[0]
    m = C.shape[1]
    for i in range(n):
        for k in range(m):
            s = Cb[0, i, k]
            for j in range(qd.shape[0]):
                s += qd[j] * Cb[1 + j, i, k]
            C[i, k] = s


@njit_in
def _forces(MWK, u3, Ah, tau, MJ, s0, s1, s2, w):
    """w = A_l tau - [M_l | W_l | K_l] u3 - MJ_l s (the link's nodal forces, basis coordinates)."""
    kp = w.shape[0]
    n3 = MWK.shape[1]
    for a in range(kp):
        acc = 0.0
        for col in range(Ah.shape[1]):
            acc += Ah[a, col] * tau[col]
        acc -= MJ[a, 0] * s0 + MJ[a, 1] * s1 + MJ[a, 2] * s2
        t = 0.0
        for b in range(n3):
            t += MWK[a, b] * u3[b]
        w[a] = acc - t


@njit
def accel(p, pd, tau, st, ff, fo, fi, io, dims, out):
    """p_ddot of eq. 9 into out: M~ p_ddot = F~ tau - C~ p_dot - K~ p (vector forms)."""
    L, nq, nmu, ne = dims[D_L], dims[D_NQ], dims[D_NMU], dims[D_NE]
    nz, nact = dims[D_NZ], dims[D_NACT]
    r = nq + nmu + ne
    alpha = ff[fo[F_AB]]
    beta = ff[fo[F_AB] + 1]
    status, z, Z, LU, piv, th, Y, bG, bP = reduced_state(p[:nq].copy(), st, ff, fo, fi, io, dims)
    if status != OK:
        return status
    # convective: T S_dot q_dot needs z_qq[zd, zd]
    za = np.zeros((nz, 1))
    for i in range(nz):
        s = 0.0
        for j in range(nq):
            s += Z[i, j] * pd[j]
        za[i, 0] = s
    zc = convective(z, LU, piv, za, za, ff, fo, fi, io, dims)
    # geometric stiffness (issue #21, reduced_geometric_kernels): the axial forces N_e
    gN = rgk.axial_accel(th, Y, za[:, 0].copy(), zc[:, 0].copy(), pd[:nq].copy(), ff, fo, fi, io, dims)
    nboff = fi[io[I_NBOFF]:io[I_NBOFF + 1]]
    off = fi[io[I_OFF]:io[I_OFF + 1]].reshape((L + 1, 5))
    kmax = 0
    for l in range(L):
        kmax = max(kmax, 3 + 2 * (nboff[l + 1] - nboff[l]) + ne)
    M = np.zeros((r, r))
    f = np.zeros(r)
    wk = np.empty(kmax * r + 6 * kmax)
    for l in range(L):
        b0 = nboff[l]
        nbl = nboff[l + 1] - b0
        kp = 3 + 2 * nbl + ne
        c = wk[0:kp * r].reshape((kp, r))
        o = kmax * r
        vd = wk[o:o + kp]
        u3 = wk[o + kmax:o + kmax + 3 * kp]
        w = wk[o + 4 * kmax:o + 4 * kmax + kp]
        _coeff(Y, l, bG, bP, b0, nbl, nq, nmu, ne, c)
        Mh = _view(ff, fo, F_MH, off[l, 0], kp, kp)
        MJ = _view(ff, fo, F_MJ, off[l, 1], kp, 3)
        Ah = _view(ff, fo, F_AH, off[l, 2], kp, nact)
        MWK = _view(ff, fo, F_MWK, off[l, 4], kp, 3 * kp)
        _add(M, np.dot(c.T, np.dot(Mh, c)))
        # motion of the link in basis coordinates: u3 = [T S_dot q_dot + alpha v_el_dot;
        # 2 theta_dot v_el_dot; v + beta v_el_dot] (W, K have zero rigid columns)
        for a in range(kp):
            s1 = 0.0
            s2 = 0.0
            for j in range(r):
                s1 += c[a, j] * p[j]
                s2 += c[a, j] * pd[j]
            u3[2 * kp + a] = s1
            vd[a] = s2
        y0, y1, y2 = vd[0], vd[1], vd[2]         # Y_l q_dot (rigid rows)
        vd[0] = 0.0
        vd[1] = 0.0
        vd[2] = 0.0
        thd = za[3 * l + 2, 0]
        cth = math.cos(th[l])
        sth = math.sin(th[l])
        zx, zy = zc[3 * l, 0], zc[3 * l + 1, 0]
        w2 = 2.0 * thd
        for a in range(kp):
            u3[a] = alpha * vd[a]
            u3[kp + a] = w2 * vd[a]
            u3[2 * kp + a] += beta * vd[a]
        u3[0] += thd * y1 + cth * zx + sth * zy
        u3[1] += -thd * y0 - sth * zx + cth * zy
        u3[2] += zc[3 * l + 2, 0]
        _forces(MWK, u3, Ah, tau, MJ, thd * y0, thd * y1, thd * y2, w)
        rgk.link_force(l, gN, c, p, ff, fo, fi, io, w)      # - K~_G p (issue #21)
        for j in range(r):
            s = 0.0
            for a in range(kp):
                s += c[a, j] * w[a]
            f[j] += s
    sol = spd_solve(M, f)
    for i in range(r):
        out[i] = sol[i]
    return OK


@njit
def rk4_run(y0, taus, h, sample_every, st, ff, fo, fi, io, dims, out):
    """RK4 of eq. 9 (twin of ``discretisation.rk4_integrate`` on ``ReducedModel.rhs``), tau held per step (taus: n_steps x n_act); every sample_every steps the
    state is stored in out (row 0 = y0).  Returns the number of rows written (< 0: failure)."""
    r = y0.shape[0] // 2
    y = y0.copy()
    a = np.empty(r)
    k1 = np.empty(2 * r)
    k2 = np.empty(2 * r)
    k3 = np.empty(2 * r)
    k4 = np.empty(2 * r)
    isamp = 0
    out[0] = y
    for n in range(taus.shape[0]):
        tau = taus[n]
        for stage in range(4):
            if stage == 0:
                yt = y.copy()
            elif stage == 1:
                yt = y + 0.5 * h * k1
            elif stage == 2:
                yt = y + 0.5 * h * k2
            else:
                yt = y + h * k3
            if accel(yt[:r], yt[r:], tau, st, ff, fo, fi, io, dims, a) != OK:
                return -1 - n
            kk = k1 if stage == 0 else (k2 if stage == 1 else (k3 if stage == 2 else k4))
            kk[:r] = yt[r:]
            kk[r:] = a
        y += h / 6.0 * (2.0 * (k2 + k3) + k1 + k4)   # discretisation.rk4_integrate's order
        if (n + 1) % sample_every == 0 and isamp + 1 < out.shape[0]:
            isamp += 1
            out[isamp] = y
    return isamp + 1
