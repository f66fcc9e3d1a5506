"""The noise tuning's criteria besides the likelihood (:mod:`.tuning`): the prediction-error
method on the one-step and multi-step innovations, their weighted trace, and the whiteness
(Ljung-Box) of the whitened innovations.  Pure functions of the evaluation's records."""
from __future__ import annotations

import math

import numpy as np

#: the criteria an evaluation computes (its ``criteria``); the tuner minimises one of them
CRITERIA = ("likelihood", "pem", "pem_trace", "whiteness", "pem_ahead", "pem_ahead_trace")


WHITE_LAGS = 10     # lags of the whiteness statistic


def _other_criteria(used, ny: int, w_nominal: np.ndarray, infeasible: str) -> dict:
    """The prediction-error and whiteness criteria over the updates ``used`` (records of
    :meth:`Tuner.evaluate`: index 4 the whitened innovation, 6 the innovation, NaN where a row
    was not carried), each +inf when infeasible:

    * ``pem``: log det of the sample covariance (1/N) sum nu_k nu_k^T of the full-row
      innovations (the prediction-error criterion with an unknown innovation covariance,
      Ljung 1999 sec. 7.3): the one-step prediction error itself, whatever S the filter claims;
      unchanged when Q and R are scaled together (same gain), so one scale stays free;
    * ``pem_trace``: mean of nu_k^T W nu_k, W = diag(1/sigma_nominal^2) (the start's R);
    * ``whiteness``: N / (m L) sum_{l=1..L} sum_i rho_i(l)^2 of the whitened innovations
      (Ljung-Box; about 1 for white innovations, L = :data:`WHITE_LAGS`)."""
    inf = {"pem": math.inf, "pem_trace": math.inf, "whiteness": math.inf}
    if infeasible:
        return inf
    nu = np.array([r[6] for r in used if r[6] is not None and r[6].shape[0] == ny]).reshape(-1, ny)
    nu = nu[np.all(np.isfinite(nu), axis=1)]
    if nu.shape[0] <= ny:
        return inf
    C = nu.T @ nu / nu.shape[0]
    sign, logdet = np.linalg.slogdet(C)
    out = {"pem": float(logdet) if sign > 0 else math.inf,
           "pem_trace": float(np.mean(np.sum(nu * nu * w_nominal, axis=1)))}
    w = np.array([r[4] for r in used if r[4] is not None]).reshape(-1, ny)
    w = w[np.all(np.isfinite(w), axis=1)]
    n = w.shape[0]
    if n <= WHITE_LAGS + 1:
        out["whiteness"] = math.inf
        return out
    w = w - w.mean(axis=0)
    den = np.sum(w * w, axis=0)
    q = sum(float(np.sum((np.sum(w[lag:] * w[:n - lag], axis=0) / den) ** 2))
            for lag in range(1, WHITE_LAGS + 1))
    out["whiteness"] = n * q / (ny * WHITE_LAGS)
    return out


def _ahead_criteria(res, ny: int, w_nominal: np.ndarray, infeasible: str) -> dict:
    """``pem_ahead`` (log det of the sample covariance) and ``pem_ahead_trace`` (mean of
    r' W r) of the multi-step prediction errors r = y(t + h) - g(z(t + h | t)): the filtered
    state at t predicted ``horizon`` samples with the torques held, no update."""
    r = np.array([x for x in res if x.shape[0] == ny]).reshape(-1, ny)
    r = r[np.all(np.isfinite(r), axis=1)]
    if infeasible or r.shape[0] <= ny:
        return {"pem_ahead": math.inf, "pem_ahead_trace": math.inf}
    sign, logdet = np.linalg.slogdet(r.T @ r / r.shape[0])
    return {"pem_ahead": float(logdet) if sign > 0 else math.inf,
            "pem_ahead_trace": float(np.mean(np.sum(r * r * w_nominal, axis=1)))}


def _measurements_by_stamp(parts) -> dict:
    """stamp -> [angles; curvatures] of the stamps that have both."""
    ang, cur = {}, {}
    for kind, stamp, _names, vals in parts:
        if kind == "angles":
            ang[stamp] = vals
        elif kind == "curvatures":
            cur[stamp] = vals
    return {s: np.concatenate((a, cur[s])) for s, a in ang.items() if s in cur}


CRITERION_TEXT = {
    "likelihood": "J = mean_k(log det S_k + nu_k' S_k^-1 nu_k) over the updates after burn_in "
                  "(-2 log-likelihood of the innovations per update, without m log 2 pi)",
    "pem": "J = log det((1/N) sum_k nu_k nu_k') of the full-row innovations after burn_in "
           "(prediction-error method; the level then set by NIS = m)",
    "pem_trace": "J = mean_k nu_k' W nu_k, W = diag(1/sigma_nominal^2) (the level then set by NIS = m)",
    "whiteness": "J = Ljung-Box statistic of the whitened innovations, lags 1..10, / (m L) "
                 "(the level then set by NIS = m)",
    "pem_ahead": "J = log det of the sample covariance of the multi-step prediction errors "
                 "y(t+h) - g(z(t+h|t)) (the level then set by NIS = m)",
    "pem_ahead_trace": "J = mean of r' W r of the multi-step prediction errors (the level then set by NIS = m)",
    "als": "autocovariance least squares: Q and R parts fitted to the whitened innovation products "
           "nu_k+j nu_k' (lags 0..N) through the filter's time-varying linearisation, iterated "
           "(tuning_als); J of the iterates = the likelihood's",
}


#: criteria of the filter's gain alone (unchanged when Q and R are scaled together)
GAIN_ONLY = ("pem", "pem_trace", "whiteness", "pem_ahead", "pem_ahead_trace")
