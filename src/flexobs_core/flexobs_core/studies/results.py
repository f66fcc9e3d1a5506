"""The result of an offline estimation study and its error metrics (shared by ``study`` on the
uniform schedule and ``profile_study`` on a sensor profile): RMS errors per estimated
quantity, the signal RMS of the true tip elastic displacement, mean NIS, FFT peaks."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flexobs_core.estimation.observer import Observer


@dataclass
class StudyResult:
    t: np.ndarray
    truth: dict            # q, q_dot, tip_elastic, tip_elastic_velocity, tip, curvatures
    est: dict              # same keys, estimated
    meas: dict             # angles, curvatures, torques (measured)
    nis: np.ndarray
    step_ms: np.ndarray
    metrics: dict = field(default_factory=dict)


def _rms(a, axis=0):
    return np.sqrt(np.mean(np.asarray(a) ** 2, axis=axis))


def fft_peak(t, sig, fmin=1.0, fmax=180.0):
    """Frequency [Hz] of the largest FFT peak of sig in [fmin, fmax] (mean removed)."""
    dt = t[1] - t[0]
    x = sig - np.mean(sig)
    F = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    f = np.fft.rfftfreq(len(x), dt)
    m = (f >= fmin) & (f <= fmax)
    return float(f[m][np.argmax(F[m])])


def metrics(res: StudyResult, observer: Observer) -> dict:
    tr, es = res.truth, res.est
    err = {k: es[k] - tr[k] for k in tr}
    qn = observer.full.mech.q_names
    rms = {}
    for i, n in enumerate(qn):
        rms[f"{n}"] = float(_rms(err["q"][:, i]))
        rms[f"{n}_dot"] = float(_rms(err["q_dot"][:, i]))
    for i, a in enumerate("xy"):
        rms[f"tip_{a}"] = float(_rms(err["tip_elastic"][:, i]))
        rms[f"tip_{a}_dot"] = float(_rms(err["tip_elastic_velocity"][:, i]))
    rms["tip_position"] = float(_rms(np.linalg.norm(err["tip"], axis=1)))
    sig = {f"tip_{a}": float(_rms(tr["tip_elastic"][:, i])) for i, a in enumerate("xy")}
    sig.update({f"tip_{a}_dot": float(_rms(tr["tip_elastic_velocity"][:, i])) for i, a in enumerate("xy")})
    peaks = {f"tip_{a}": {"truth_hz": fft_peak(res.t, tr["tip_elastic"][:, i]),
                          "estimate_hz": fft_peak(res.t, es["tip_elastic"][:, i])} for i, a in enumerate("xy")}
    nis = res.nis[np.isfinite(res.nis)]
    sm = res.step_ms
    return {
        "filter": observer.filter_type, "predictor": observer.predictor,
        "predictor_detail": observer.predictor_detail, "state_dim": observer.nz,
        "rms_error": rms, "rms_true_tip_elastic": sig,
        "sigma": {k: observer.sigma[k] for k in observer.torque_names + observer.y_names},
        "nis_mean": float(np.mean(nis)) if nis.size else float("nan"), "measurement_dim": observer.ny,
        "fft_peaks": peaks,
        "ekf_step_ms": {"median": float(np.median(sm)), "p99": float(np.percentile(sm, 99))},
        "diverged": bool(observer.ekf.diverged or not np.all(np.isfinite(res.est["q"]))),
        "rejected": {"nan": observer.ekf.n_rejected_nan, "gated": observer.ekf.n_rejected_gated},
    }
