"""Numba kernel of the truth's time integration: n steps of ``integrators.Newmark`` (the
linearly implicit trapezoidal rule) on the full model, torques held, in one call."""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.kernels.fast_kernels import OK, _kin, _state
from flexobs_core.kernels.jit import njit, njit_internal
from flexobs_core.kernels.linalg import lu_factor, lu_solve_vec
from flexobs_core.kernels.model_kernels import _geo, _mod, _newmark_system


# ---------------------------------------------------------------------- Newmark
@njit_internal
def _newmark_one(x, v, a, tau, h, beta, gamma, iters, W, tol, max_iter, kin, mod, A, pivn,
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
        z, Phi, LU, piv, Z, S, st, res, qf = _state(x_p[:nq], W, x_p, False, tol, max_iter,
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
def newmark_steps(x, v, a, tau, h, beta, gamma, iters, n_steps, W, tol, max_iter,
                  pi, pf, oi, of):
    """n_steps steps of integrators.Newmark for the full model (tau held), in one call.

    Each step: x~ = x + h v + (1/2 - beta) h^2 a, v~ = v + (1 - gamma) h a; prediction
    x_p = x + h v + h^2/2 a, v_p = v + h a; then (1 + iters) times: matrices at (x_p, v_p),
    (M + gamma h C + beta h^2 K) a' = F tau - C v~ - K x~,  x_p = x~ + beta h^2 a',
    v_p = v~ + gamma h a'.  Returns (x, v, a, done, status, residual, q_failed, info): the
    state after the `done` steps that succeeded; if done < n_steps the next one failed with
    status (closure) or info 1 (singular iteration matrix) / 2 (non-finite state).
    Updates the closure warm start W (closure_kernels)."""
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
        x1, v1, a1, st, res, qf, info = _newmark_one(x, v, a, tau, h, beta, gamma, iters, W,
                                                     tol, max_iter, kin, mod, A, pivn, nq, geo)
        if st != OK or info != 0:
            return x, v, a, k, st, res, qf, info
        x, v, a = x1, v1, a1
    return x, v, a, n_steps, OK, res, qf, 0
