"""Numba kernels of the full model's eq. 2 (``FullModel(backend="numba")``) and of the Newmark
steps of the truth (``integrators.Newmark``): the projections X_loc^T A X_loc of the link
matrices, C_bar from S_dot, the accelerations, and n Newmark steps in one call.

The kinematics they stand on (packs, S, S_dot) is ``fast_kernels`` (the loop closure
``closure_kernels``, the LU ``linalg``); the numpy
reference is ``model/full_model.py`` (agreement: test_fast_backend.py).
"""
from __future__ import annotations

import numpy as np

from flexobs_core.kernels.fast_kernels import _gamma_cols, _kin, _link_trig, _matvec
from flexobs_core.kernels.jit import njit, njit_internal
from flexobs_core.kernels.linalg import lu_factor, lu_solve_vec


# ---------------------------------------------------------------------- structure and geometric stiffness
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
def _csr_times(indptr, indices, data, S, left):
    """A S (R x m) for A in CSR, or S^T A (m x R) when ``left``: one pass over A's entries."""
    R = indptr.shape[0] - 1
    m = S.shape[1]
    Y = np.zeros((m, R)) if left else np.zeros((R, m))
    for r in range(R):
        sr = S[r]
        for k in range(indptr[r], indptr[r + 1]):
            a = data[k]
            c = indices[k]
            if left:
                for i in range(m):
                    Y[i, c] += sr[i] * a
            else:
                yr = Y[r]
                sc = S[c]
                for j in range(m):
                    yr[j] += a * sc[j]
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
    """Gamma(Za[:, i], zb) at the nodes in link axes (3N x m), from zc[:, i] = Phi_z^{-1} c_i."""
    N = node_link.shape[0]
    m = Za.shape[1]
    Sd = np.empty((3 * N, m))
    for nd in range(N):
        ln = node_link[nd]
        c, s = cl[ln], sl[ln]
        sn = node_s[nd]
        wb = zb[3 * ln + 2]
        for i in range(m):
            zx, zy, zt = zc[3 * ln, i], zc[3 * ln + 1, i], zc[3 * ln + 2, i]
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
    node_link, node_s = kin[7], kin[8]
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
    Ys = _csr_times(indptr, indices, mdat, Sl, False)     # M S_l
    SA = _csr_times(indptr, indices, mdat, Sl, True)      # S_l^T M
    _dense_tn(Sl, Ys, M, 0, 0)
    _pl_cols(pl_ptr, pl_row, plv, SA, M, 0, nq)
    _pl_t_rows(pl_ptr, pl_row, plv, Ys, M, nq, 0)
    zc = _gamma_cols(z, Z, zd, kin, LU, piv)
    Sd = _sdot_loc(zc, Z, zd, cl, sl, node_link, node_s)
    Ysd = _csr_times(indptr, indices, mdat, Sd, False)    # M Sd_l
    _dense_tn(Sl, Ysd, C, 0, 0)
    _pl_t_rows(pl_ptr, pl_row, plv, Ysd, C, nq, 0)
    SG = _csr_times(indptr, indices, gdat, Sl, True)      # S_l^T G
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
    node_link, node_s = kin[7], kin[8]
    (indptr, indices, mdat, kdat, wdat, ddat, pl_ptr, pl_row, pl_a, pl_b, pl_d, tri,
     A_act) = mod
    nq = Z.shape[1]
    R = 3 * node_link.shape[0]
    na = A_act.shape[1]
    cl, sl = _link_trig(z)
    Sl = _s_loc(Z, cl, sl, node_link, node_s)
    plv = _pl_values(cl, sl, node_link, pl_row, pl_a, pl_b, pl_d)
    zd = _matvec(Z, qd)
    zc = _gamma_cols(z, Z, zd, kin, LU, piv)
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
    node_link, node_s = kin[7], kin[8]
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
    zc = _gamma_cols(z, zd2, zd, kin, LU, piv)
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
    Ys = _csr_times(indptr, indices, mdat, Sl, False)
    SA = _csr_times(indptr, indices, mdat, Sl, True)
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
