"""Autocovariance least squares (ALS): the noise parameters from the innovations' autocovariances.

Odelson, Rajamani & Rawlings (2006, Automatica 42:303) for a linear time-invariant filter of
fixed gain; here the time-varying form (the EKF's own linearisation per step, as Rajamani &
Rawlings 2009 and Lima et al. 2013 use it for an EKF).  The filter is run once with a fixed
tuning; at every update k it has the transition Phi_k of the interval before it (eq. 12), the
measurement Jacobian D_k (eq. 13), the gain K_k (eq. 14), the innovation nu_k and its
covariance S_k.  With the *true* noise, Q_k (process, per interval) and R (measurements), the
prior error e_k = z_k - z_k|k-1 evolves, whatever the gain, as

    e_k+ = (I - K_k D_k) e_k - K_k v_k,            e_k+1 = Phi_k+1 e_k+ + w_k+1,
    nu_k = D_k e_k + v_k,

so its covariance Pi_k (Pi_k+1 = Phi (T_k Pi_k T_k^T + K_k R K_k^T) Phi^T + Q_k+1,
T_k = I - K_k D_k) and the innovations' autocovariances

    E[nu_k nu_k^T]     = D_k Pi_k D_k^T + R,
    E[nu_k+j nu_k^T]   = D_k+j Phi_k+j T_k+j-1 ... T_k+1 Phi_k+1 (T_k Pi_k D_k^T - K_k R),  j >= 1,

are *linear* in Q and R.  Parameterised as the tuner does (:mod:`.tuning`),

    Q_k = q_model Q_e + q_model_rigid Q_r + torque_sigma_scale^2 Q_T,k,
    R   = sigma_scale_angles^2 R_a + sigma_scale_curvatures^2 R_c,

(Q_e, Q_r: the model-error parts of observer.py per coordinate group; Q_T,k the measured torques'
G Sigma_T G^T at unit scale; R_a, R_c the mechanism file's sigma^2 of the angle / curvature
rows), every expectation is sum_i theta_i M_i,k,j + M_0,k,j (M_0: the parameters not tuned and
the initial covariance, propagated).  ALS fits theta to the sample products nu_k+j nu_k^T, j =
0..``lags``, after the burn-in, whitened by the filter's own S (w_k = L_k^-1 nu_k, S_k = L_k L_k^T:
every product then has about unit variance, so equal weights are near-optimal):

    min_theta  sum_k sum_j || L_k+j^-1 (nu_k+j nu_k^T - M_0 - sum_i theta_i M_i) L_k^-T ||_F^2,
    theta within the tuner's bounds (non-negative),

a linear least squares of a few unknowns: the normal equations are accumulated along the
recording and solved with ``scipy.optimize.lsq_linear`` (bounded; column-scaled).  The filter
is then re-run with the estimate (its gain changes, so the linearisation does) and the fit
repeated, until the parameters move by less than ``rtol`` (:func:`tune_als`).

The run is the tuner's (``EstimatorCore`` with an injected observer), on the numpy backend of
the observer (the compiled one does not return D_k); :class:`LoggingObserver` records Phi, the
torque part of Q, D, K, nu and S as the core drives it (re-filtering and predictions ahead roll
the record back with the state).  The estimate is a white-noise fit like the likelihood's:
the reduced model's own error (coloured, state-dependent) is explained as the Q that best
reproduces the innovations' covariance *and* their correlation over ``lags`` samples.
"""
from __future__ import annotations

import math
import time

import numpy as np

from flexobs_core.estimation.observer import Observer

#: the tuner's parameters entering Q (q_model*: as is; the torque scale: squared) and R (squared)
Q_PARTS = ("q_model", "q_model_rigid", "torque_sigma_scale")
R_PARTS = ("sigma_scale_angles", "sigma_scale_curvatures")
LAGS = 10          # autocovariance lags 0..LAGS
ITERATIONS = 4     # filter runs at most (each: one run logged + one evaluation)
RTOL = 0.05        # stop when no parameter moves by more than this (relative)


class ALSError(ValueError):
    """The ALS system cannot be built or solved (the message says why)."""


def to_variance(name: str, v: float) -> float:
    """The ALS unknown of a tuner parameter: q_model* as is, a sigma scale squared."""
    return float(v) if name.startswith("q_model") else float(v) ** 2


def from_variance(name: str, theta: float) -> float:
    return float(theta) if name.startswith("q_model") else math.sqrt(max(float(theta), 0.0))


class LoggingObserver(Observer):
    """The observer (numpy backend) recording its linearisation for ALS in ``als_log``:
    ``("reset", t, P0)``, ``("p", t0, t1, Phi, {part: Q unit matrix})`` per prediction and
    ``("u", t, rows, D, K, nu, S, accepted)`` per correction that reached the innovation.
    ``als_tau2``: the torque scale^2 its Sigma_T carries (Q_T at unit scale = Q_T / als_tau2)."""

    als_tau2 = 1.0

    def reset(self, t, q0, x0_full=None):
        super().reset(t, q0, x0_full)
        self.als_log = [("reset", self.t, self.ekf.P.copy())]

    def predict(self, dt, tau, hold=0.0):
        t0 = self.t
        super().predict(dt, tau, hold)
        log = self.als_log
        # a restored earlier state (re-filtering a late part, a prediction ahead): drop the rest
        while len(log) > 1 and log[-1][2 if log[-1][0] == "p" else 1] > t0 + 1e-12:
            log.pop()
        Qe, Qr = model_error_parts(self.r, self.n_q, dt)
        QT = self.ekf.Q - self.cfg.q_model * Qe - self.cfg.q_model_rigid * Qr
        log.append(("p", t0, t0 + dt, self.ekf.F.copy(),
                    {"q_model": Qe, "q_model_rigid": Qr, "torque_sigma_scale": QT / self.als_tau2}))

    def g_jac(self, z):
        D = super().g_jac(z)
        self._als_D = D
        return D

    def update(self, y, rows=None):
        self._als_D = None
        res = super().update(y, rows)
        D = self._als_D
        if D is not None and (res.accepted or math.isfinite(res.nis)):
            rr = np.arange(self.ny) if rows is None else np.asarray(rows, int)
            e = self.ekf
            self.als_log.append(("u", self.t, rr, D[rr].copy(), e.K.copy() if res.accepted else None,
                                 np.array(e.y, float), np.array(e.S, float), bool(res.accepted)))
        return res


def model_error_parts(r: int, n_q: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Q's model-error parts at unit q_model (elastic coordinates) and unit q_model_rigid (the
    ERLS ones), as observer.py adds them: diag(dt^3/3) on p, diag(dt) on p_dot."""
    out = []
    for sel in (slice(n_q, r), slice(0, n_q)):
        Q = np.zeros((2 * r, 2 * r))
        i = np.arange(2 * r // 2)[sel]
        Q[i, i] = dt ** 3 / 3.0
        Q[r + i, r + i] = dt
        out.append(Q)
    return out[0], out[1]


def normal_equations(log, unknown, fixed: dict, r_parts: dict, lags: int = LAGS,
                     t_min: float = -math.inf) -> dict:
    """The ALS normal equations G theta = h of the record ``log`` (:class:`LoggingObserver`'s
    format, from its last reset) for the variance components ``unknown`` (names of Q's parts
    in the predictions' dicts or of ``r_parts``: ny x ny unit matrices of R); ``fixed``: the
    value of every other component (known, into M_0).  Products of updates at t >= ``t_min``.
    Returns G, h, ss (sum of squared whitened residuals at theta = 0), n (scalars fitted)."""
    unknown = list(unknown)
    starts = [i for i, ev in enumerate(log) if ev[0] == "reset"]
    if not starts:
        raise ALSError("the record has no reset (the filter never started)")
    i0 = starts[-1]
    P0 = np.asarray(log[i0][2], float)
    nz, nb = P0.shape[0], len(unknown) + 1      # the last basis: the known part M_0
    Pi = np.zeros((nb, nz, nz))
    Pi[-1] = P0
    ny = None
    G = np.zeros((nb - 1, nb - 1))
    h = np.zeros(nb - 1)
    ss, n, n_lag0 = 0.0, 0, 0
    # the last ``lags`` data updates u: Y_u (nb, nz, ny) = (propagated) X_u L_u^-T, and w_u; the
    # rows an update did not carry are zero columns (they add nothing to G, h)
    Ys, Ws, ages = None, None, np.zeros(0, int)

    def add(M, O):
        nonlocal ss, n
        A = M[:-1].reshape(nb - 1, -1)
        res = (O - M[-1]).ravel()
        G[:] += A @ A.T
        h[:] += A @ res
        ss += float(res @ res)
        n += res.size

    eye = np.eye(nz)
    r_cache: dict = {}
    for ev in log[i0 + 1:]:
        if ev[0] == "p":
            Phi, parts = ev[3], ev[4]
            Pi = Phi @ Pi @ Phi.T
            for b, name in enumerate(unknown):
                if name in parts:
                    Pi[b] += parts[name]
            for name, Qu in parts.items():
                if name not in unknown:
                    Pi[-1] += fixed[name] * Qu
            if Ys is not None:
                Ys = Phi @ Ys
            continue
        _, t, rows, D, K, nu, S, acc = ev
        if not acc:
            continue
        if ny is None:
            ny = next(iter(r_parts.values())).shape[0]
        key = rows.tobytes()
        if key not in r_cache:          # R's basis on these rows (the same rows every update, mostly)
            R_b = np.zeros((nb,) + (len(rows),) * 2)
            ix = np.ix_(rows, rows)
            for b, name in enumerate(unknown):
                if name in r_parts:
                    R_b[b] = r_parts[name][ix]
            for name, Ru in r_parts.items():
                if name not in unknown:
                    R_b[-1] += fixed[name] * Ru[ix]
            r_cache[key] = (R_b, np.triu_indices(len(rows)))
        R_b, iu = r_cache[key]
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise ALSError(f"innovation covariance not positive definite at t={t:.4f} s") from None
        Li = np.linalg.inv(L)
        w = Li @ nu
        data = t >= t_min
        LD = Li @ D
        if data:
            if Ys is not None and len(ages):
                M = LD @ Ys                                   # (L, nb, m, ny)
                add(np.moveaxis(M, 1, 0), w[None, :, None] * Ws[:, None, :])
            M0 = LD @ Pi @ LD.T + Li @ R_b @ Li.T
            add(M0[:, iu[0], iu[1]], np.outer(w, w)[iu])
            n_lag0 += 1
        T = eye - K @ D
        X = T @ Pi @ D.T - K @ R_b                     # (nb, nz, m)
        Pi = T @ Pi @ T.T + K @ R_b @ K.T
        Pi = 0.5 * (Pi + np.swapaxes(Pi, 1, 2))
        if Ys is not None and len(ages):
            Ys = T @ Ys
            ages = ages + 1
            keep = ages < lags
            Ys, Ws, ages = Ys[keep], Ws[keep], ages[keep]
        if data and lags > 0:
            Y = np.zeros((1, nb, nz, ny))
            Y[0][:, :, rows] = X @ Li.T
            W = np.zeros((1, ny))
            W[0, rows] = w
            Ys = Y if Ys is None else np.concatenate((Ys, Y))
            Ws = W if Ws is None else np.concatenate((Ws, W))
            ages = np.r_[ages, 0]
    if n_lag0 == 0:
        raise ALSError("no accepted update after the burn-in")
    return {"G": G, "h": h, "ss": ss, "n": n, "updates": n_lag0, "unknown": unknown}


def solve(G: np.ndarray, h: np.ndarray, lo, hi) -> tuple[np.ndarray, dict]:
    """min theta^T G theta - 2 h^T theta within [lo, hi] (``lsq_linear`` on the columns scaled
    to unit diagonal; directions of G below 1e-12 of its largest eigenvalue are left out).
    Returns theta and the fit's numbers (eigenvalues of the scaled G: its conditioning)."""
    from scipy.optimize import lsq_linear
    d = np.sqrt(np.diag(G))
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise ALSError("a parameter does not enter the innovations' autocovariances (G singular)")
    Gn = G / np.outer(d, d)
    lam, V = np.linalg.eigh(Gn)
    keep = lam > lam[-1] * 1e-12
    A = np.sqrt(lam[keep])[:, None] * V[:, keep].T
    b = (V[:, keep].T @ (h / d)) / np.sqrt(lam[keep])
    res = lsq_linear(A, b, bounds=(np.asarray(lo) * d, np.asarray(hi) * d), method="bvls")
    theta = res.x / d
    unc = np.linalg.lstsq(A, b, rcond=None)[0] / d
    return theta, {"eigenvalues": [float(x) for x in lam], "unconstrained": [float(x) for x in unc],
                   "active_bounds": [int(x) for x in res.active_mask]}


def logged_run(tuner, values: dict) -> list:
    """Run the tuner's estimator core over its recording with these parameter values on a
    :class:`LoggingObserver`; returns the record (``als_log``) of the last (re-)initialisation."""
    from flexobs_core.estimation.estimator import EstimatorCore
    from flexobs_core.studies.tuning import _outputs
    full = {**tuner.start, **values}
    o = tuner.observer(full, cls=LoggingObserver, backend="python")
    o.als_tau2 = float(full["torque_sigma_scale"]) ** 2
    o.als_log = []
    core = EstimatorCore(tuner.cfg, observer=o)
    for _ in _outputs(core, tuner.parts):
        pass
    return core.obs.als_log


def als_step(tuner, values: dict, params, lags: int = LAGS) -> dict:
    """One ALS fit: the filter of ``values`` run and logged, the normal equations over the updates
    after the tuner's burn-in, solved for ``params`` (the others fixed at ``values``)."""
    from flexobs_core.studies.tuning import BOUNDS
    full = {**tuner.start, **values}
    t0 = time.perf_counter()
    log = logged_run(tuner, full)
    t_run = time.perf_counter() - t0
    resets = [ev for ev in log if ev[0] == "reset"]
    if not resets:
        raise ALSError("the filter never started on the recording")
    R0 = tuner._R0 / float(tuner.cfg.sigma_scale_R) ** 2
    na = tuner.n_angles
    ra, rc = np.zeros_like(R0), np.zeros_like(R0)
    ra[:na, :na], rc[na:, na:] = R0[:na, :na], R0[na:, na:]
    var = {k: to_variance(k, v) for k, v in full.items()}
    ne = normal_equations(log, params, var, {"sigma_scale_angles": ra, "sigma_scale_curvatures": rc},
                          lags, resets[-1][1] + tuner.burn_in)
    lo = [to_variance(p, BOUNDS[p][0]) for p in params]
    hi = [to_variance(p, BOUNDS[p][1]) for p in params]
    theta, fit = solve(ne["G"], ne["h"], lo, hi)
    J = float(ne["ss"] - 2 * ne["h"] @ theta + theta @ ne["G"] @ theta)
    est = {**full, **{p: from_variance(p, th) for p, th in zip(params, theta, strict=True)}}
    return {"values": est, "theta": {p: float(x) for p, x in zip(params, theta, strict=True)},
            "residual_per_scalar": J / ne["n"], "residual_at_zero": ne["ss"] / ne["n"],
            "scalars": ne["n"], "updates": ne["updates"], "lags": lags,
            "run_seconds": t_run, "seconds": time.perf_counter() - t0, **fit}


def tune_als(tuner, params=None, iterations: int = ITERATIONS, lags: int = LAGS,
             rtol: float = RTOL, progress=None):
    """ALS (module docstring) from the tuner's start values, iterated: each fit re-runs the
    filter with the previous estimate; stops when no parameter moves by more than ``rtol`` or
    after ``iterations`` fits.  Each iterate is evaluated as the likelihood search's points are
    (``Tuner.evaluate``: J, NIS, the report's arrays).  Returns a :class:`~.tuning.Search`
    (``criterion`` "als", ``als``: every fit's numbers)."""
    from flexobs_core.studies.tuning import PARAMS, Search, TuningError
    params = tuple(PARAMS if params is None else params)
    bad = [p for p in params if p not in PARAMS]
    if bad or not params or len(set(params)) != len(params):
        raise TuningError(f"parameters to tune must be distinct names of {', '.join(PARAMS)}; got {list(params)}")
    if int(iterations) < 1 or int(lags) < 0:
        raise TuningError("ALS needs iterations >= 1 and lags >= 0")
    t0 = time.perf_counter()
    start = tuner.evaluate({}, keep=True)
    if not math.isfinite(start.criterion):
        raise TuningError(f"the filter fails with the starting parameters: {start.infeasible}")
    history, fits = [start], []
    values, best, converged = dict(start.values), start, False
    for _ in range(int(iterations)):
        try:
            fit = als_step(tuner, values, params, lags)
        except ALSError as exc:
            raise TuningError(f"ALS: {exc}") from None
        ev = tuner.evaluate(fit["values"], keep=True)
        fit["criterion"], fit["nis_over_m"] = ev.criterion, ev.nis_mean / ev.meas_dim
        fit["infeasible"] = ev.infeasible
        fits.append(fit)
        history.append(ev)
        if progress is not None:
            progress(len(history), ev)
        if not math.isfinite(ev.criterion):
            break                       # keep the last feasible iterate
        best = ev
        moved = max(abs(fit["values"][p] / values[p] - 1.0) for p in params)
        values = dict(fit["values"])
        if moved <= rtol:
            converged = True
            break
    s = Search(start, best, history, params, 2 * int(iterations), time.perf_counter() - t0,
               tuner.setup_seconds, converged, "als")
    s.als = {"lags": int(lags), "iterations": len(fits), "rtol": rtol, "fits": fits,
             "passes": 1 + 2 * len(fits)}
    return s
