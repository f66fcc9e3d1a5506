"""Noise tuning from measurements alone: maximum likelihood of the innovation sequence.

The EKF of the observer (paper eqs. 11-15) is run by :class:`~flexobs_core.estimation.estimator.EstimatorCore`
(the node's and the bag re-estimation's fusion path) over a recording, a list of measurement
*parts* ``(kind, stamp_ns, names, values)`` in arrival order (kind: angles | curvatures |
torques).  No truth is needed.  The parameters tuned (:data:`PARAMS`) are

* ``q_model``       model-error spectral density on the elastic accelerations (Q, observer.py),
* ``q_model_rigid`` the same on the ERLS (rigid) accelerations,
* ``sigma_scale_angles``, ``sigma_scale_curvatures``: scale of the mechanism file's sigma of every
  angle / curvature channel in R (R = diag((scale sigma)^2), eq. 13),
* ``torque_sigma_scale``: scale of the torque channels' sigma_T in Q (Q_d = G Sigma_T G^T + ...).

Criterion (prediction-error decomposition of the Gaussian likelihood, Schweppe 1965; Mehra
1970): with the innovation nu_k = y_k - g(z_k|k-1) (eq. 13) and its covariance
S_k = D_k P_k|k-1 D_k^T + R (eq. 14) of the m_k rows of update k,

    -2 log L(theta) = sum_k [ log det S_k + nu_k^T S_k^-1 nu_k + m_k log 2 pi ],

and :func:`evaluate` returns its per-update mean without the constant,

    J(theta) = (1/N) sum_{k in K} [ log det S_k(theta) + NIS_k(theta) ],

over the updates K after ``burn_in`` seconds from the filter's initialisation (its start-up
transient from the rest state is not noise).  For a correct model the minimum of J makes the
innovations white with covariance S_k, so mean NIS -> m (the measurement dimension).  An
evaluation whose filter re-initialised (divergence, gate or plausibility resets) or left more
than 1 % of the samples without an update is infeasible (J = +inf).

Other criteria (``Tuner(criterion=...)``, every evaluation computes all of :data:`CRITERIA`):
``pem`` (log det of the innovations' sample covariance: the prediction-error method),
``pem_trace`` (their mean squared size in nominal sigmas), ``whiteness`` (Ljung-Box statistic
of the whitened innovations), ``pem_ahead`` / ``pem_ahead_trace`` (the same for the errors of
predictions ``horizon`` samples ahead, ``EstimatorCore.predict_to``).  They depend on the gain
alone (:data:`GAIN_ONLY`: Q and R scaled together leave them unchanged), so :func:`tune`
keeps the angle scale at its start value while searching and then scales Q and R to NIS = m
(:func:`rescale`).  docs/tuning.md compares them against the truth.

Search (:func:`tune`): Nelder-Mead (scipy) in log10 space, bounded (:data:`BOUNDS`), from the
starting configuration, at most ``budget`` evaluations (each one pass of the filter over the
recording); every evaluation is kept (``Search.history``) and its cost reported.

What it cannot identify (docs/tuning.md): a bias (the innovations' mean) or a model error that
is not white noise on the accelerations (a payload mismatch) is absorbed into Q; Q's two parts
and the torque noise all enter Q through the accelerations and are only separated by how they
enter (M^-1 F for the torques, identity per coordinate for q_model), weakly on short recordings.

Implementation: an evaluation builds a fresh :class:`~flexobs_core.estimation.observer.Observer` on a copy
of one nominal model (the model build, ~3 s, is paid once), sets its R and Sigma_T (public
attributes, read by both backends) and injects it into an ``EstimatorCore`` of the same
configuration (``EstimatorCore(cfg, observer=...)``); the innovation nu_k and its covariance
S_k of each update are the core's outputs (``innovation``, ``innovation_cov``).  The result
is expressed as estimator parameters (q_model, q_model_rigid, sigma_scale_R = 1,
applied_torque_sigma_scale with ``torque_input: applied``) and, for the sigma scales, a copy of
the mechanism file with the scaled sigmas (:func:`tuned_mechanism`): the node builds exactly
this R and Q from them.
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from flexobs_core.estimation.config import EstimatorConfig, make_core_observer
from flexobs_core.estimation.estimator import EstimatorCore
from flexobs_core.studies.tuning_criteria import (
    CRITERIA,
    GAIN_ONLY,
    _ahead_criteria,
    _measurements_by_stamp,
    _other_criteria,
)

#: the tuned parameters, in search order
PARAMS = ("q_model", "q_model_rigid", "sigma_scale_angles", "sigma_scale_curvatures",
          "torque_sigma_scale")
#: bounds of every parameter (the search clips to them)
BOUNDS = {"q_model": (1e-14, 1e2), "q_model_rigid": (1e-14, 1e2),
          "sigma_scale_angles": (0.02, 50.0), "sigma_scale_curvatures": (0.02, 50.0),
          "torque_sigma_scale": (1e-3, 50.0)}
#: initial simplex step of each parameter [decades]
STEPS = {"q_model": 1.0, "q_model_rigid": 1.0, "sigma_scale_angles": 0.3,
         "sigma_scale_curvatures": 0.3, "torque_sigma_scale": 0.5}
MAX_MISSING = 0.01      # fraction of samples after burn-in allowed without an update


class TuningError(ValueError):
    """Bad input to the tuning (the message says what)."""


@dataclass
class Evaluation:
    """One pass of the filter over the recording with one parameter set."""

    values: dict                   # the PARAMS values
    criterion: float               # J: mean of log det S_k + NIS_k after burn-in (inf: infeasible)
    nis_mean: float                # mean NIS after burn-in
    meas_dim: float                # mean rows per update (m)
    n_updates: int                 # updates in the criterion
    n_samples: int                 # samples estimated (all)
    infeasible: str = ""           # why J = inf ("" when feasible)
    seconds: float = 0.0           # wall time of the pass
    criteria: dict = field(default_factory=dict)   # every criterion of CRITERIA (criterion: the tuner's)
    # filled with keep=True
    stamps: np.ndarray | None = None       # [ns] of the estimates
    nis: np.ndarray | None = None          # per estimate (nan: no update)
    white: np.ndarray | None = None        # whitened innovations L_k^-1 nu_k (rows: estimates)
    q: np.ndarray | None = None            # estimated coordinates q per estimate
    tip_elastic: np.ndarray | None = None  # estimated tip elastic displacement per estimate

    def summary(self) -> dict:
        return {"values": dict(self.values), "criterion": self.criterion, "nis_mean": self.nis_mean,
                "meas_dim": self.meas_dim, "nis_ratio": self.nis_mean / self.meas_dim
                if self.meas_dim else math.nan, "n_updates": self.n_updates,
                "n_samples": self.n_samples, "infeasible": self.infeasible, "seconds": self.seconds,
                "criteria": dict(self.criteria)}


@dataclass
class Search:
    """The result of :func:`tune`."""

    start: Evaluation
    best: Evaluation
    history: list[Evaluation] = field(default_factory=list)
    tuned: tuple[str, ...] = PARAMS
    budget: int = 0
    seconds: float = 0.0
    setup_seconds: float = 0.0
    converged: bool = False
    criterion: str = "likelihood"     # the one minimised (CRITERIA), or "als" (tuning_als)
    als: dict | None = None           # the ALS fits (tuning_als.tune_als)

    def params(self, cfg: EstimatorConfig) -> dict:
        """Estimator parameters of the best set (see :func:`estimator_params`)."""
        return estimator_params(cfg, self.best.values)


class Tuner:
    """Evaluates parameter sets over one recording (the nominal model built once)."""

    def __init__(self, parts, config: EstimatorConfig | dict | None = None, burn_in: float = 0.1,
                 criterion: str = "likelihood", horizon: int = 0, stride: int = 5):
        cfg = config if isinstance(config, EstimatorConfig) else EstimatorConfig.from_dict(config)
        if criterion not in CRITERIA:
            raise TuningError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
        self.criterion = criterion
        self.horizon = int(horizon)        # samples ahead of the multi-step prediction error
        self.stride = max(1, int(stride))  # every stride-th update predicted from
        cfg.validate()
        if not (math.isfinite(burn_in) and burn_in >= 0):
            raise TuningError(f"burn_in must be a finite number >= 0, got {burn_in!r}")
        self.parts = check_parts(parts)
        self._y_at = _measurements_by_stamp(self.parts)
        st = np.array(sorted(self._y_at), np.int64)
        self._dt_ns = int(np.median(np.diff(st))) if st.size > 1 else 0
        self.cfg, self.burn_in = cfg, float(burn_in)
        t0 = time.perf_counter()
        base = make_core_observer(cfg)
        self.setup_seconds = time.perf_counter() - t0
        self._model = base.model
        self._R0, self._ST0 = base.R.copy(), base.Sigma_T.copy()
        self._sigma0 = dict(base.sigma)
        self.n_angles = len(base.angle_idx)
        self.angle_names = list(base.y_names[:self.n_angles])
        self.curvature_names = list(base.curv_names)
        self.torque_names = list(base.torque_names)
        applied = cfg.torque_input == "applied"
        # starting values: the configuration's own (R's scale on both kinds, the torque scale)
        self.start = {"q_model": float(cfg.q_model), "q_model_rigid": float(cfg.q_model_rigid),
                      "sigma_scale_angles": float(cfg.sigma_scale_R),
                      "sigma_scale_curvatures": float(cfg.sigma_scale_R),
                      "torque_sigma_scale": float(cfg.applied_torque_sigma_scale) if applied else 1.0}
        self._st_base = float(cfg.applied_torque_sigma_scale) if applied else 1.0
        self.n_evals = 0

    def observer(self, values: dict, cls=None, backend: str | None = None):
        """A fresh observer on a copy of the nominal model with these PARAMS values; ``cls``:
        an Observer subclass (tuning_als.LoggingObserver), ``backend``: instead of the
        configuration's."""
        cfg = replace(self.cfg, q_model=float(values["q_model"]),
                      q_model_rigid=float(values["q_model_rigid"]), sigma_scale_R=1.0)
        from flexobs_core.estimation.observer import Observer
        oc = cfg.observer_config()
        if backend is not None:
            oc = replace(oc, backend=backend)
        o = (cls or Observer)(copy.deepcopy(self._model), oc)
        # R0 was built with the configuration's sigma_scale_R; the scales here are absolute
        s0 = float(self.cfg.sigma_scale_R)
        s = np.r_[np.full(self.n_angles, values["sigma_scale_angles"]),
                  np.full(len(self.curvature_names), values["sigma_scale_curvatures"])] / s0
        o.R = self._R0 * np.outer(s, s)
        o.ekf.R = o.R
        ts = float(values["torque_sigma_scale"]) / self._st_base
        o.Sigma_T = self._ST0 * ts * ts
        sig = dict(self._sigma0)
        for n in self.angle_names:
            sig[n] = self._sigma0[n] * values["sigma_scale_angles"]
        for n in self.curvature_names:
            sig[n] = self._sigma0[n] * values["sigma_scale_curvatures"]
        if self.cfg.torque_input != "applied":
            for n in self.torque_names:
                sig[n] = self._sigma0[n] * values["torque_sigma_scale"]
        o.sigma = sig
        return o

    def evaluate(self, values: dict, keep: bool = False, core: EstimatorCore | None = None) -> Evaluation:
        """J(values) (module docstring) over the recording; ``keep``: the per-sample arrays.
        ``core``: run this estimator instead (e.g. one built from written parameter files)."""
        full = {**self.start, **values}
        for k, v in full.items():
            lo, hi = BOUNDS[k]
            if not (math.isfinite(v) and v > 0):
                raise TuningError(f"{k} must be a finite number > 0, got {v!r}")
            full[k] = float(min(max(v, lo), hi))
        t0 = time.perf_counter()
        self.n_evals += 1
        if core is None:
            core = EstimatorCore(self.cfg, observer=self.observer(full))
        # one record per stamp: an event re-fused after a late part (EstimatorCore's lag_window)
        # is output again, and its last output is the one of the final fusion order
        recs: dict[int, tuple] = {}
        t_init = None
        burn_ns = int(round(self.burn_in * 1e9))
        n_out = 0
        infeasible = ""
        ny = core.obs.ny
        nan_row = np.full(ny, math.nan)
        ahead = []          # (stamp, y(stamp + horizon) - its prediction from stamp)
        h_ns = self.horizon * self._dt_ns
        n_acc = 0
        for outs in _outputs(core, self.parts):
            if h_ns and outs and outs[-1]["accepted"] and not outs[-1]["initialized"]:
                n_acc += 1
                s_k = int(outs[-1]["stamp_ns"])
                y_h = self._y_at.get(s_k + h_ns)
                if n_acc % self.stride == 0 and y_h is not None:
                    pr = core.predict_to(s_k + h_ns)
                    if pr is not None:
                        e = pr["estimate"]
                        z = np.concatenate((np.asarray(e["p"], float), np.asarray(e["p_dot"], float)))
                        ahead.append((s_k, y_h - np.asarray(core.obs.g(z), float)))
            for out in outs:
                n_out += 1
                stamp = int(out["stamp_ns"])
                if out["initialized"]:
                    if t_init is not None:
                        infeasible = infeasible or f"re-initialised at t={out['t']:.3f} s ({out['reason']})"
                    t_init = stamp
                    recs = {k: v for k, v in recs.items() if k < stamp}
                    continue
                if t_init is None:
                    continue
                nis = float(out["nis"])
                term, m, w, nu_full = None, 0, None, None
                if out["accepted"] and math.isfinite(nis):
                    # nu and S of this update, the rows it carried (the others NaN)
                    nu_full = out["innovation"]
                    sel = np.isfinite(nu_full)
                    nu = nu_full[sel]
                    S = out["innovation_cov"][np.ix_(sel, sel)]
                    try:
                        L = None if S is None else np.linalg.cholesky(S)
                    except np.linalg.LinAlgError:
                        L = None
                    if L is not None and nu.shape[0] == L.shape[0]:
                        term, m = 2.0 * float(np.sum(np.log(np.diag(L)))) + nis, L.shape[0]
                        w = nan_row.copy()
                        w[:m] = np.linalg.solve(L, nu)
                e = out["estimate"] if keep else None
                recs[stamp] = (stamp - t_init >= burn_ns, term, nis if out["accepted"] else math.nan, m, w,
                               None if e is None else (np.array(e["q"], float),
                                                       np.array(e["tip_elastic"], float)),
                               nu_full)
        order = sorted(recs)
        used = [recs[k] for k in order if recs[k][0] and recs[k][1] is not None]
        missing = sum(1 for k in order if recs[k][0] and recs[k][1] is None)
        terms = [r[1] for r in used]
        nis_used = [r[2] for r in used]
        rows_used = [r[3] for r in used]
        c = core.counter_values()
        if c["divergences"] or c["step_errors"]:
            infeasible = infeasible or f"{c['divergences']} divergence(s), {c['step_errors']} step error(s)"
        n = len(terms)
        if n == 0:
            infeasible = infeasible or "no update after the burn-in"
        elif missing > MAX_MISSING * (n + missing):
            infeasible = infeasible or f"{missing} of {n + missing} samples without an update (gated or rejected)"
        crits = {"likelihood": math.inf if infeasible else float(np.mean(terms))}
        crits.update(_other_criteria(used, ny, 1.0 / np.diag(self._R0), infeasible))
        if h_ns:
            ah = [r for s_k, r in ahead if t_init is not None and s_k - t_init >= burn_ns]
            crits.update(_ahead_criteria(ah, ny, 1.0 / np.diag(self._R0), infeasible))
        crit = crits[self.criterion]
        ev = Evaluation(full, crit, float(np.mean(nis_used)) if n else math.nan,
                        float(np.mean(rows_used)) if n else math.nan, n, n_out, infeasible,
                        time.perf_counter() - t0, criteria=crits)
        if keep:
            ev.stamps = np.array(order, np.int64)
            ev.nis = np.array([recs[k][2] for k in order])
            ev.white = np.array([recs[k][4] if recs[k][4] is not None else nan_row
                                 for k in order]).reshape(-1, ny)
            ev.q = np.array([recs[k][5][0] for k in order])
            ev.tip_elastic = np.array([recs[k][5][1] for k in order])
        return ev


def _outputs(core: EstimatorCore, parts):
    """The outputs of every ``add`` (a list per part), then those of ``flush`` (the parts still
    waiting at the end, as the bag re-estimation does)."""
    for kind, stamp, names, vals in parts:
        yield core.add(kind, stamp, names, vals)
    flush = getattr(core, "flush", None)
    if flush is not None:
        yield flush()


def check_parts(parts) -> list:
    """The recording as a list of (kind, stamp_ns, names, values) with float arrays."""
    out = []
    kinds = set()
    for i, p in enumerate(parts):
        try:
            kind, stamp, names, vals = p
        except (TypeError, ValueError):
            raise TuningError(f"part {i}: expected (kind, stamp_ns, names, values), got {p!r:.80}") from None
        if kind not in ("angles", "curvatures", "torques"):
            raise TuningError(f"part {i}: unknown kind {kind!r} (angles | curvatures | torques)")
        kinds.add(kind)
        out.append((kind, int(stamp), list(names or []), np.asarray(vals, float)))
    missing = {"angles", "curvatures", "torques"} - kinds
    if missing:
        raise TuningError(f"the recording has no {', '.join(sorted(missing))} measurements")
    return out


def tune(tuner: Tuner, params=PARAMS, budget: int = 150, xatol: float = 0.02,
         fatol: float | None = None, progress=None) -> Search:
    """Minimise J over ``params`` (a subset of :data:`PARAMS`; the others stay at their start
    values) by bounded Nelder-Mead in log10 space, at most ``budget`` evaluations.  Converged:
    the simplex within ``xatol`` decades and ``fatol`` of J (scipy's test); ``fatol`` None:
    1/N for N updates, i.e. half a unit of log-likelihood over the recording (a difference
    no test could tell from noise)."""
    from scipy.optimize import minimize
    params = tuple(params)
    bad = [p for p in params if p not in PARAMS]
    if bad or not params or len(set(params)) != len(params):
        raise TuningError(f"parameters to tune must be distinct names of {', '.join(PARAMS)}; got {list(params)}")
    if int(budget) < len(params) + 2:
        raise TuningError(f"budget must be >= {len(params) + 2} evaluations for {len(params)} parameters")
    t0 = time.perf_counter()
    # a criterion of the gain alone (GAIN_ONLY) cannot see Q and R scaled together: the angle
    # scale stays at its start while searching; the consistency scale (rescale) sets the level
    level = None
    if tuner.criterion in GAIN_ONLY and "sigma_scale_angles" in params and len(params) > 1:
        params = tuple(p for p in params if p != "sigma_scale_angles")
        level = "sigma_scale_angles"
    start = tuner.evaluate({}, keep=True)
    if not math.isfinite(start.criterion):
        # try the usual nominal values before giving up
        start_alt = tuner.evaluate({p: _nominal(p) for p in params}, keep=True)
        if math.isfinite(start_alt.criterion):
            start = start_alt
    if not math.isfinite(start.criterion):
        raise TuningError(f"the filter fails with the starting parameters: {start.infeasible}")
    history = [start]
    if fatol is None:
        fatol = 1.0 / max(1, start.n_updates)
    memo = {}
    x0 = np.array([math.log10(start.values[p]) for p in params])
    lo = np.array([math.log10(BOUNDS[p][0]) for p in params])
    hi = np.array([math.log10(BOUNDS[p][1]) for p in params])
    steps = np.array([STEPS[p] for p in params])

    def f(x):
        x = np.clip(x, lo, hi)
        key = tuple(np.round(x, 9))
        if key in memo:
            return memo[key]
        if len(history) >= budget:
            raise _Budget
        ev = tuner.evaluate({**start.values, **{p: 10.0 ** v for p, v in zip(params, x, strict=True)}})
        history.append(ev)
        if progress is not None:
            progress(len(history), ev)
        memo[key] = ev.criterion if math.isfinite(ev.criterion) else 1e300
        return memo[key]

    memo[tuple(np.round(x0, 9))] = start.criterion
    simplex = [x0] + [np.clip(x0 + np.eye(len(params))[i] * steps[i], lo, hi)
                      if x0[i] + steps[i] <= hi[i] else x0 - np.eye(len(params))[i] * steps[i]
                      for i in range(len(params))]
    converged = False
    try:
        res = minimize(f, x0, method="Nelder-Mead", bounds=list(zip(lo, hi, strict=True)),
                       options={"initial_simplex": np.array(simplex), "xatol": xatol,
                                "fatol": fatol, "maxfev": 10 * budget})
        converged = bool(res.success)
    except _Budget:
        pass
    best = min(history, key=lambda e: e.criterion)
    best = tuner.evaluate(best.values, keep=True)
    if level is not None:
        # Q and R x c leave the gain (and the criterion) unchanged and divide S's NIS by c
        c = best.nis_mean / best.meas_dim
        if math.isfinite(c) and c > 0:
            scaled = tuner.evaluate(rescale(best.values, c), keep=True)
            history.append(scaled)
            if math.isfinite(scaled.criterion):
                best = scaled
        params = (level,) + params
    return Search(start, best, history, params, int(budget), time.perf_counter() - t0,
                  tuner.setup_seconds, converged, tuner.criterion)


def rescale(values: dict, c: float) -> dict:
    """Q and R x c: q_model* x c, the sigma scales (R's and Sigma_T's) x sqrt(c), clipped to
    :data:`BOUNDS`.  In a linear filter (and after the start-up here) P and S scale by c, the
    gain and the innovations stay: NIS / c."""
    out = {}
    for k, v in values.items():
        f = c if k.startswith("q_model") else math.sqrt(c)
        lo, hi = BOUNDS[k]
        out[k] = float(min(max(v * f, lo), hi))
    return out


class _Budget(Exception):
    pass


def _nominal(p: str) -> float:
    return 1e-6 if p.startswith("q_model") else 1.0


# ---------------------------------------------------------------------------- outputs
def estimator_params(cfg: EstimatorConfig, values: dict, mechanism_file: str | None = None) -> dict:
    """The estimator parameters giving the filter of ``values``: the configuration with the
    tuned q_model, q_model_rigid, sigma_scale_R = 1 (the scales are in the mechanism file
    ``mechanism_file``, :func:`tuned_mechanism`), and with ``torque_input: applied``,
    applied_torque_sigma_scale = the tuned torque scale."""
    from dataclasses import asdict
    d = asdict(cfg)
    d["q_model"] = float(values["q_model"])
    d["q_model_rigid"] = float(values["q_model_rigid"])
    if mechanism_file is not None:
        d["mechanism"] = str(mechanism_file)
        d["sigma_scale_R"] = 1.0
    if cfg.torque_input == "applied":
        d["applied_torque_sigma_scale"] = float(values["torque_sigma_scale"])
    return d


def tuned_mechanism(cfg: EstimatorConfig, tuner: Tuner, values: dict) -> dict:
    """The mechanism file of ``cfg`` (parsed YAML) with every sensor's and (measured torques)
    actuator's ``sigma`` = its tuned value: scale x the file's sigma (or its default rule's)."""
    import yaml

    from flexobs_core.model.mechanism import DEFAULT_MECHANISM
    path = Path(cfg.mechanism) if cfg.mechanism else DEFAULT_MECHANISM
    data = yaml.safe_load(path.read_text())
    sig = tuner.observer(values).sigma
    for s in data.get("sensors", []):
        s["sigma"] = float(sig[s["name"]])
    if cfg.torque_input != "applied":
        for a in data.get("actuators", []):
            a["sigma"] = float(sig[a["name"]])
    desc = str(data.get("description", "")).strip()
    data["description"] = (desc + " | " if desc else "") + "sensor sigma tuned by `flexobs tune` " + \
        ", ".join(f"{k} x{values[k]:.3g}" for k in ("sigma_scale_angles", "sigma_scale_curvatures",
                                                      "torque_sigma_scale"))
    return data


# ---------------------------------------------------------------------------- recordings
@dataclass
class Recording:
    """Measurement parts of a simulated run, and its truth (for evaluation only)."""

    parts: list
    stamps: np.ndarray          # [ns] per sample
    q: np.ndarray               # true coordinates per sample
    tip_elastic: np.ndarray     # true tip elastic displacement per sample


def simulate_recording(mechanism=None, duration: float | None = None, settle: float = 0.5,
                       noise_scale: float = 1.0, payload_factor: float = 1.0, seed: int = 0,
                       sample_dt: float = 2e-3) -> Recording:
    """A recording of the plant (``plant.Plant``: full model + Newmark + sensors) along the
    mechanism's motion: every channel's noise sigma x ``noise_scale`` (torques included), the
    truth's payload x ``payload_factor``; one part per stream and sample, one stamp each."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.model.mechanism import load_mechanism
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.sensors import noise_sigma
    from flexobs_core.simulation.trajectory import ReferenceMotion
    mech = mechanism if mechanism is not None and not isinstance(mechanism, (str, Path)) \
        else load_mechanism(mechanism)
    nominal = FullModel(mech)
    ref = ReferenceMotion(nominal, duration=duration)
    sigma = {k: v * noise_scale for k, v in noise_sigma(mech, nominal).items()}
    truth = nominal if payload_factor == 1.0 else FullModel(mech, payload_factor=payload_factor)
    plant = Plant(truth, ref, sample_dt=sample_dt, seed=seed, sigma=sigma)
    n = int(round((ref.duration + settle) / sample_dt)) + 1
    parts, stamps, qs, tips = [], [], [], []
    nq = truth.n_q
    for k in range(n):
        if k:
            plant.advance()
        s = plant.measure()
        st = int(round(s.t * 1e9))
        parts += [("angles", st, (), s.angles), ("curvatures", st, (), s.curvatures),
                  ("torques", st, (), s.torques)]
        stamps.append(st)
        qs.append(s.x[:nq].copy())
        tips.append(np.array(s.tip_elastic, float))
    return Recording(parts, np.array(stamps, np.int64), np.array(qs), np.array(tips))


def truth_errors(ev: Evaluation, rec: Recording, skip: float = 0.0) -> dict:
    """RMS errors of a kept evaluation against the recording's truth (same stamps): joint
    (all coordinates q, rad) and tip elastic (norm of the 2-D displacement, m); estimates within
    ``skip`` s of the first are left out."""
    idx = {int(s): i for i, s in enumerate(rec.stamps)}
    sel = [(j, idx[int(s)]) for j, s in enumerate(ev.stamps) if int(s) in idx
           and s - ev.stamps[0] >= skip * 1e9]
    if not sel:
        raise TuningError("no estimate shares a stamp with the truth")
    je, ti = np.array(sel).T
    dq = ev.q[je] - rec.q[ti]
    dt = ev.tip_elastic[je] - rec.tip_elastic[ti]
    return {"joint_rms": float(np.sqrt(np.mean(dq ** 2))),
            "tip_elastic_rms": float(np.sqrt(np.mean(np.sum(dt ** 2, axis=1)))),
            "tip_elastic_signal_rms": float(np.sqrt(np.mean(np.sum(rec.tip_elastic[ti] ** 2, axis=1))))}
