"""Numba kernels of the reduced-order EKF interval: ``Observer`` backend ``"numba"``.

The same mathematics as the numpy path of :class:`flexobs_core.estimation.observer.Observer` (its
``predict`` with the ``"rk4"`` predictor and ``ekf.update`` with ``g``/``g_jac``), in two
compiled calls per measurement interval (and one per estimate) instead of ~150 small numpy
calls:

- :func:`predict` (eqs. 10-12): frozen matrices of eq. 7 at the interval start from one
  :func:`reduced_matrices.evaluate` call (M~, K~, F~ and the exact linear form of C~ in
  q_dot), the frozen affine system and its RK4 transition over ``n`` substeps (eq. 10:
  :func:`rk4_affine`, :func:`rk4_transition_matrix`, twins of ``estimation/discretisation``), the Jacobian
  A (exact p, p_dot and q_dot columns; q columns by forward differences of the vector form
  ``reduction_kernels.accel`` from the frozen-matrix accelerations when asked, else the
  caller's cached ones), Q_d = s G Sigma_T G^T + diag(q_m) terms, P <- Phi P Phi^T + Q_d;
- :func:`update` (eqs. 13-15): g(z) = [q_angles; C_kappa~(q) p], D (the q columns by
  central differences of the link angles along d theta/dq when asked, else cached), S,
  Cholesky, NIS, gate, gain, the Joseph form; every result checked finite (NONFINITE);
- :func:`tip` (Observer.estimate): the tip position and its covariance J P J^T.

The bookkeeping (counters, divergence: a NONFINITE result is handed to the EKF's own
checks, which raise) stays in :class:`flexobs_core.estimation.kalman.ExtendedKalmanFilter`; the refresh schedule of the q columns stays
in the Observer.  The two backends agree to the loop-closure tolerance (test_backend_agreement.py).
"""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels import reduced_geometric_kernels as rgk
from flexobs_core.kernels import reduced_matrices as rm
from flexobs_core.kernels import reduction_kernels as rk
from flexobs_core.kernels.jit import njit
from flexobs_core.kernels.jit import njit_internal as njit_in
from flexobs_core.kernels.linalg import lu_factor, lu_solve
from flexobs_core.kernels.reduced_matrices import evaluate
from flexobs_core.kernels.reduction_kernels import D_NACT, D_NQ, D_NS

HAVE_NUMBA = rk.HAVE_NUMBA
OK = rk.OK                      # 0; rk.NOT_CONVERGED (1): the loop closure failed
GATED, SINGULAR = 10, 11        # update() outcomes besides OK (= accepted)
NONFINITE = 12                  # predict()/update(): a non-finite result (the filter diverged)
BAD_Y = 13                      # update(): a non-finite measurement (nothing computed)
FD_Q = 1e-7                     # relative forward step of the A q-columns (as Observer.jacobian)
FD_D = 1e-6                     # central step of the D q-columns (as Observer.g_jac)


# ---------------------------------------------------------------------- eq. 10 (RK4)
# twins of estimation/discretisation.py (the numpy reference): what RK4 does to a linear system

@njit
def rk4_step_transition(A, h):
    """I + Ah + (Ah)^2/2 + (Ah)^3/6 + (Ah)^4/24 (Horner), Ah = A h: one RK4 step of x' = A x
    (twin of ``discretisation.rk4_step_transition``)."""
    n = A.shape[0]
    Ah = A * h
    T = Ah / 4.0
    for i in range(n):
        T[i, i] += 1.0
    for k in (3.0, 2.0, 1.0):
        T = np.dot(Ah, T)
        for i in range(n):
            for j in range(n):
                T[i, j] /= k
            T[i, i] += 1.0
    return T


@njit_in
def _mpow(A, n):
    """A^n (n >= 1) by binary powering."""
    result = np.eye(A.shape[0])
    first = True
    base = A.copy()
    while n > 0:
        if n & 1:
            if first:
                result = base.copy()
                first = False
            else:
                result = np.dot(result, base)
        n >>= 1
        if n:
            base = np.dot(base, base)
    return result


@njit
def rk4_transition_matrix(A, h, n):
    """(rk4_step_transition(A, h))^n: n RK4 steps of x' = A x (twin of
    ``discretisation.rk4_transition_matrix``)."""
    return _mpow(rk4_step_transition(A, h), n)


@njit
def rk4_affine(A, b, x, h, n):
    """n RK4 steps of x' = A x + b (A, b constant): the step transition of the linear system
    on [x; 1], applied n times (twin of ``discretisation.rk4_affine``)."""
    nz = x.shape[0]
    Aa = np.zeros((nz + 1, nz + 1))
    Aa[:nz, :nz] = A
    Aa[:nz, nz] = b
    xa = np.empty(nz + 1)
    xa[:nz] = x
    xa[nz] = 1.0
    Ta = rk4_step_transition(Aa, h)
    for _ in range(n):              # n mat-vec products: cheaper than forming Ta^n
        xa = np.dot(Ta, xa)
    return xa[:nz].copy()


# ---------------------------------------------------------------------- small algebra
@njit_in
def _chol(A, L):
    """Lower Cholesky factor of a symmetric A into L; False if A is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j):
            L[i, j] = 0.0
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return True


@njit_in
def _chol_solve(L, B):
    """X = (L L^T)^{-1} B (B: n x k), a new array."""
    n, k = B.shape
    X = B.copy()
    for c in range(k):
        for i in range(n):
            t = X[i, c]
            for j in range(i):
                t -= L[i, j] * X[j, c]
            X[i, c] = t / L[i, i]
        for i in range(n - 1, -1, -1):
            t = X[i, c]
            for j in range(i + 1, n):
                t -= L[j, i] * X[j, c]
            X[i, c] = t / L[i, i]
    return X


@njit_in
def _frozen(q, qd, p, pd, nq, r, nact, st, ff, fo, fi, io, dims):
    """Matrices at (q, q_dot) and X = M~^-1 [K~ | C~ | F~ | Cb_1 p_dot + dG_1 .. ]: the last
    n_q columns are d(C~ p_dot + K~ p)/d q_dot_k (C~ is linear in q_dot; K~ = K~_0(q) +
    K~_G(q, q_dot) with the geometric stiffness, dG_k = d(K~_G p)/d q_dot_k exact:
    reduced_geometric_kernels.geometric)."""
    M = np.empty((r, r))
    Cb = np.empty((nq + 1, r, r))
    K = np.empty((r, r))
    F = np.empty((r, nact))
    CK = np.empty((0, r))
    status = evaluate(q, rk.WANT_MF | rk.WANT_K | rk.WANT_C, st, ff, fo, fi, io, dims,
                      M, Cb, K, F, CK)
    X = np.empty((r, 2 * r + nact + nq))
    if status != OK:
        return status, X
    KG = np.empty((r, r))
    DG = np.empty((r, nq))
    status = rgk.geometric(q, qd, p, st, ff, fo, fi, io, dims, KG, DG)     # issue #21
    if status != OK:
        return status, X
    K += KG
    C = np.empty((r, r))
    rm.combine(Cb, qd, C)
    X[:, :r] = K
    X[:, r:2 * r] = C
    X[:, 2 * r:2 * r + nact] = F
    for k in range(nq):
        X[:, 2 * r + nact + k] = np.dot(Cb[1 + k], pd) + DG[:, k]
    piv = np.empty(r, np.int64)
    lu_factor(M, piv)
    lu_solve(M, piv, X)
    return OK, X


@njit
def predict(z, P, tau, par, n_sub, refresh_q, Aq, Sigma_T, qm, st, ff, fo, fi, io, dims,
            z_new, P_new, Phi, Qd):
    """One interval of eqs. 11-12 into z_new, P_new, Phi, Qd (and Aq when ``refresh_q``).

    par = [dt, h, torque_noise_scale, hold]; qm: model-error spectral densities (r) on the
    accelerations; ``hold`` as ``Observer.torque_noise`` (0: the interval is one torque
    sample's hold).  Returns OK or the loop-closure failure status."""
    nz = z.shape[0]
    r = nz // 2
    nq, nact = dims[D_NQ], dims[D_NACT]
    dt, h, scale = par[0], par[1], par[2]
    q = z[:nq].copy()
    qd = z[r:r + nq].copy()
    pd = z[r:].copy()
    status, X = _frozen(q, qd, z[:r].copy(), pd, nq, r, nact, st, ff, fo, fi, io, dims)
    if status != OK:
        return status
    MF = X[:, 2 * r:2 * r + nact].copy()
    Mtau = np.dot(MF, tau)
    A = np.zeros((nz, nz))
    for i in range(r):
        A[i, r + i] = 1.0
        for j in range(r):
            A[r + i, j] = -X[i, j]
            A[r + i, r + j] = -X[i, r + j]
    f0 = np.dot(A, z)
    f0[r:] += Mtau
    # state: the frozen affine system z' = A z + [0; M~^-1 F~ tau], n RK4 substeps
    b = np.zeros(nz)
    b[r:] = Mtau
    z_new[:] = rk4_affine(A, b, z, h, n_sub)
    # Jacobian A = df/dz: exact q_dot columns, q columns by forward differences (or cached)
    for k in range(nq):
        for i in range(r):
            A[r + i, r + k] -= X[i, 2 * r + nact + k]
    if refresh_q:
        # d f / d q_c by forward differences: the perturbed accelerations from the vector
        # form of eq. 9 (rk.accel: without forming the matrices), the base point's from the
        # frozen matrices (f0, as Observer.jacobian does); p_dot rows are exactly zero
        p = z[:r].copy()
        a0 = f0[r:].copy()
        a1 = np.empty(r)
        for c in range(nq):
            hc = FD_Q * max(1.0, abs(z[c]))
            pp = p.copy()
            pp[c] += hc
            status = rm.accel(pp, pd, tau, st, ff, fo, fi, io, dims, a1)
            if status != OK:
                return status
            for i in range(r):
                Aq[i, c] = 0.0
                Aq[r + i, c] = (a1[i] - a0[i]) / hc
    A[:, :nq] = Aq
    Phi[:, :] = rk4_transition_matrix(A, h, n_sub)
    # Q_d = s G Sigma_T G^T + model-error terms, G = [dt^2/2; dt] M~^-1 F~ (one held torque
    # sample over the interval); hold > 0: its white-noise equivalent (Observer.torque_noise)
    hold = par[3]
    if hold > 0.0:
        S = np.dot(np.dot(MF, Sigma_T), MF.T)
        Q = np.empty((nz, nz))
        Q[:r, :r] = (scale * hold * dt ** 3 / 3.0) * S
        Q[:r, r:] = (scale * hold * dt * dt / 2.0) * S
        Q[r:, :r] = (scale * hold * dt * dt / 2.0) * S
        Q[r:, r:] = (scale * hold * dt) * S
    else:
        G = np.empty((nz, nact))
        G[:r] = 0.5 * dt * dt * MF
        G[r:] = dt * MF
        Q = scale * np.dot(np.dot(G, Sigma_T), G.T)
    for i in range(r):
        Q[r + i, r + i] += qm[i] * dt
        Q[i, i] += qm[i] * dt ** 3 / 3.0
    Qd[:, :] = 0.5 * (Q + Q.T)
    Pn = np.dot(np.dot(Phi, P), Phi.T) + Qd
    P_new[:, :] = 0.5 * (Pn + Pn.T)
    return _finite_status(z_new, P_new)


@njit_in
def _finite_status(x, P):
    """OK if every entry of x and P is finite, else NONFINITE (the caller's divergence check
    then needs no second pass over the arrays)."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return NONFINITE
    for i in range(P.shape[0]):
        for j in range(P.shape[1]):
            if not math.isfinite(P[i, j]):
                return NONFINITE
    return OK


@njit_in
def _curvature(q, r, nq, ns, st, ff, fo, fi, io, dims, CK, th, Zth):
    """C_kappa~(q) into CK, the link angles theta(q) into th and d theta / dq into Zth."""
    L = dims[rk.D_L]
    status, z, Z, LU, piv, th_q, Y, bG, bP = rm.reduced_state(q, st, ff, fo, fi, io, dims)
    if status != OK:
        return status
    th[:] = th_q
    rm.curvature_rows(Y, bG, bP, ff, fo, fi, io, dims, CK)
    for l in range(L):
        for k in range(nq):
            Zth[l, k] = Z[3 * l + 2, k]
    return OK


@njit
def update(x, P, ymeas, rows, angle_idx, R, gate, refresh_d, Dq, st, ff, fo, fi, io, dims,
           x_new, P_new, innov, S, K, cdiag, nis):
    """Correction of eqs. 13-15 with the rows ``rows`` (increasing indices into y = [angles;
    curvatures]; all of them for a full sample, a subset for one sensor's message: the
    measurement model restricted to the rows the message carries) into x_new, P_new (and
    innov, S, K, cdiag = diag(chol S), nis[0], all of len(rows); Dq when ``refresh_d``).
    ``ymeas`` has all ny entries (only ``rows`` are read).  Without a curvature row the loop
    closure is not evaluated (angles are states) and Dq is untouched.  Returns OK (accepted),
    GATED (nis > gate, K = 0), SINGULAR (S not positive definite), BAD_Y (a non-finite
    measurement: nothing computed), NONFINITE (the corrected x or P is not finite) or the
    loop-closure failure status."""
    nz = x.shape[0]
    r = nz // 2
    nq, ns = dims[D_NQ], dims[D_NS]
    na = angle_idx.shape[0]
    ny = na + ns
    m = rows.shape[0]
    for i in range(m):
        if not math.isfinite(ymeas[rows[i]]):
            return BAD_Y
    has_curv = m > 0 and rows[m - 1] >= na
    p = x[:r].copy()
    q = p[:nq].copy()
    iy = np.zeros(ny)
    D = np.zeros((ny, nz))
    for i in range(na):
        iy[i] = ymeas[i] - x[angle_idx[i]]
        D[i, angle_idx[i]] = 1.0
    if has_curv:
        status = _update_curvature_rows(x, p, q, ymeas, na, refresh_d, Dq, st, ff, fo, fi, io,
                                        dims, iy, D)
        if status != OK:
            return status
    # the rows of this message (all of them: the same values, the same products)
    Dm = np.empty((m, nz))
    Rm = np.empty((m, m))
    for i in range(m):
        innov[i] = iy[rows[i]]
        Dm[i, :] = D[rows[i], :]
        for j in range(m):
            Rm[i, j] = R[rows[i], rows[j]]
    return _correct(x, P, Dm, Rm, gate, x_new, P_new, innov, S, K, cdiag, nis)


@njit_in
def _update_curvature_rows(x, p, q, ymeas, na, refresh_d, Dq, st, ff, fo, fi, io, dims, iy, D):
    """The curvature rows of the innovation iy and of D (eq. 20), Dq when ``refresh_d``."""
    nz = x.shape[0]
    r = nz // 2
    nq, ns = dims[D_NQ], dims[D_NS]
    L = dims[rk.D_L]
    CK = np.empty((ns, r))
    th = np.empty(L)
    Zth = np.empty((L, nq))
    status = _curvature(q, r, nq, ns, st, ff, fo, fi, io, dims, CK, th, Zth)
    if status != OK:
        return status
    kap = np.dot(CK, p)
    for i in range(ns):
        iy[na + i] = ymeas[na + i] - kap[i]
        for j in range(r):
            D[na + i, j] = CK[i, j]
    if refresh_d:
        # d (C_kappa~ p) / d q_c by central differences; C_kappa~ depends on q only through
        # the link angles (rk.curvature_at_angles), stepped along d theta / d q_c: the same
        # O(FD_D^2) accuracy as stepping q (theta(q +- h e_c) = theta +- h Zth e_c + O(h^2),
        # the O(h^2) terms cancel in the difference), without two loop-closure solves a column
        thp = np.empty(L)
        thm = np.empty(L)
        kp = np.empty(ns)
        km = np.empty(ns)
        for c in range(nq):
            for l in range(L):
                thp[l] = th[l] + FD_D * Zth[l, c]
                thm[l] = th[l] - FD_D * Zth[l, c]
            rm.curvature_at_angles(thp, p, ff, fo, fi, io, dims, kp)
            rm.curvature_at_angles(thm, p, ff, fo, fi, io, dims, km)
            for i in range(ns):
                Dq[i, c] = (kp[i] - km[i]) / (2.0 * FD_D)
    for i in range(ns):
        for c in range(nq):
            D[na + i, c] = Dq[i, c]
    return OK


@njit_in
def _correct(x, P, D, R, gate, x_new, P_new, innov, S, K, cdiag, nis):
    """Eqs. 13-15 for the linearised rows D (m x nz), their noise R and innovation ``innov``."""
    nz = x.shape[0]
    ny = D.shape[0]
    PDt = np.dot(P, D.T)
    Sn = np.dot(D, PDt) + R
    S[:, :] = 0.5 * (Sn + Sn.T)
    L = np.zeros((ny, ny))
    if not _chol(S, L):
        return SINGULAR
    for i in range(ny):
        cdiag[i] = L[i, i]
    iv = np.empty((ny, 1))
    iv[:, 0] = innov
    Siy = _chol_solve(L, iv)
    s = 0.0
    for i in range(ny):
        s += innov[i] * Siy[i, 0]
    nis[0] = s
    if not s <= gate:
        K[:, :] = 0.0
        return GATED
    Kt = _chol_solve(L, PDt.T.copy())
    K[:, :] = Kt.T
    x_new[:] = x + np.dot(K, innov)
    IKD = np.eye(nz) - np.dot(K, D)
    Pn = np.dot(np.dot(IKD, P), IKD.T) + np.dot(np.dot(K, R), Kt)
    P_new[:, :] = 0.5 * (Pn + Pn.T)
    return _finite_status(x_new, P_new)


@njit
def tip(x, P, tip_k, tip_s, tip_idx, st, ff, fo, fi, io, dims, pos, cov):
    """Tip position and its covariance at the state x (``Observer.estimate``): the loop
    closure at q = x[:n_q] gives the rigid tip point b(z) of link ``tip_k // 3`` at abscissa
    ``tip_s`` and J_q = d b / dz Z; pos = b + u_tip, cov = J P J^T with J = [J_q, e_tip]
    (u_tip = x[tip_idx]).  Returns OK or the loop-closure failure status."""
    nz, nq = dims[rk.D_NZ], dims[D_NQ]
    n = x.shape[0]
    q = x[:nq].copy()
    z = np.empty(nz)
    Z = np.empty((nz, nq))
    LU = np.empty((nz, nz))
    piv = np.empty(nz, np.int64)
    status = rk.closure(q, st, ff, fo, fi, io, dims, z, Z, LU, piv)
    if status != OK:
        return status
    th = z[tip_k + 2]
    c, s = math.cos(th), math.sin(th)
    pos[0] = z[tip_k] + tip_s * c + x[tip_idx[0]]
    pos[1] = z[tip_k + 1] + tip_s * s + x[tip_idx[1]]
    J = np.zeros((2, n))
    for k in range(nq):
        J[0, k] = Z[tip_k, k] - tip_s * s * Z[tip_k + 2, k]
        J[1, k] = Z[tip_k + 1, k] + tip_s * c * Z[tip_k + 2, k]
    J[0, tip_idx[0]] += 1.0
    J[1, tip_idx[1]] += 1.0
    JP = np.dot(J, P)
    for a in range(2):
        for b in range(2):
            v = 0.0
            for k in range(n):
                v += JP[a, k] * J[b, k]
            cov[a, b] = v
    return OK
