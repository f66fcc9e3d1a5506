"""Offline estimation study (paper sec. 4.2, Figs. 3-10): truth + sensors + observer.

``run_study`` simulates the semicircle with the full model as the real mechanism
(payload x ``payload_factor`` in the plant only), feeds the noisy quantised measurements and
the measured torques to the observer (nominal model), and returns the time histories and
the error metrics: RMS errors per estimated quantity, the signal RMS of the true tip elastic
displacement, mean NIS, the FFT peak of the tip elastic displacement (truth vs estimate), and
the observer's step timing.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .full_model import FullModel
from .observer import Observer, ObserverConfig
from .plant import Plant
from .sensors import TABLE3_SIGMA
from .trajectory import ReferenceMotion


@dataclass
class StudyResult:
    t: np.ndarray
    truth: dict            # q, q_dot, tip_elastic, tip_elastic_velocity, tip, curvatures
    est: dict              # same keys, estimated
    meas: dict             # angles, curvatures, torques (measured)
    nis: np.ndarray
    step_ms: np.ndarray
    metrics: dict = field(default_factory=dict)


def make_observer(kind: str = "reduced", mechanism=None, config: ObserverConfig | None = None,
                  reduced_kwargs: dict | None = None) -> Observer:
    """The observer on the *nominal* model: 'reduced' (modified CB, eq. 9) or 'full' (60 states)."""
    nominal = FullModel(mechanism)
    if kind == "full":
        return Observer(nominal, config)
    if kind != "reduced":
        raise ValueError(f"filter must be 'reduced' or 'full', got {kind!r}")
    from .reduction import ReducedModel
    return Observer(ReducedModel(nominal, **(reduced_kwargs or {})), config)


def run_study(observer: Observer, payload_factor: float = 1.0, seed: int = 0, duration: float = 3.0,
              settle: float = 0.5, mechanism=None, ref: ReferenceMotion | None = None,
              noise: bool = True) -> StudyResult:
    """Simulate truth + sensors and run the observer over the motion (+ settle time)."""
    truth_model = FullModel(mechanism, payload_factor=payload_factor)
    ref = ref or ReferenceMotion(FullModel(mechanism), duration=duration)
    plant = Plant(truth_model, ref, sample_dt=observer.cfg.dt, seed=seed, noise=noise)
    n = int(round((duration + settle) / plant.sample_dt)) + 1
    s0 = plant.measure()
    observer.reset(s0.t, s0.angles)  # start from the measured angles, at rest
    keys = ("q", "q_dot", "tip_elastic", "tip_elastic_velocity", "tip", "curvatures")
    T, TR, ES, ME = [], {k: [] for k in keys}, {k: [] for k in keys}, {"angles": [], "curvatures": [],
                                                                           "torques": []}
    nis, step_ms = [], []
    nq = truth_model.n_q
    held = s0.torques
    s = s0
    for k in range(n):
        if k > 0:
            plant.advance()
            s = plant.measure()
            t0 = time.perf_counter()
            res = observer.step(s.t, s.angles, s.curvatures, held)
            step_ms.append(1e3 * (time.perf_counter() - t0))
            nis.append(res["nis"])
            held = s.torques
        e = observer.estimate()
        T.append(s.t)
        for dct, vals in ((TR, (s.x[:nq], s.v[:nq], s.tip_elastic, s.tip_elastic_velocity, s.tip,
                                s.true_curvatures)),
                          (ES, (e["q"], e["q_dot"], e["tip_elastic"], e["tip_elastic_velocity"],
                                e["tip_position"], observer.g(observer.ekf.x)[len(observer.angle_idx):]))):
            for key, v in zip(keys, vals, strict=True):
                dct[key].append(np.array(v, float))
        ME["angles"].append(s.angles)
        ME["curvatures"].append(s.curvatures)
        ME["torques"].append(s.torques)
    res = StudyResult(np.array(T), {k: np.array(v) for k, v in TR.items()},
                      {k: np.array(v) for k, v in ES.items()}, {k: np.array(v) for k, v in ME.items()},
                      np.array(nis), np.array(step_ms))
    res.metrics = metrics(res, observer)
    res.metrics["payload_factor"] = payload_factor
    res.metrics["seed"] = seed
    return res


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
        "filter": observer.filter_type, "predictor": observer.predictor, "state_dim": observer.nz,
        "rms_error": rms, "rms_true_tip_elastic": sig,
        "sigma": {k: TABLE3_SIGMA[k] for k in observer.torque_names + observer.y_names},
        "nis_mean": float(np.mean(nis)) if nis.size else float("nan"), "measurement_dim": observer.ny,
        "fft_peaks": peaks,
        "ekf_step_ms": {"median": float(np.median(sm)), "p99": float(np.percentile(sm, 99))},
        "diverged": bool(observer.ekf.diverged or not np.all(np.isfinite(res.est["q"]))),
        "rejected": {"nan": observer.ekf.n_rejected_nan, "gated": observer.ekf.n_rejected_gated},
    }
