"""The estimator core's parameters (:class:`EstimatorConfig`, validated; the node's
parameters of the same names), the observer they build (:func:`make_core_observer`) and the
one list of its counters (:data:`COUNTERS`)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from flexobs_core.estimation.observer import Observer, ObserverConfig, make_observer

KINDS = ("angles", "curvatures", "torques")
_F8 = np.dtype(float)

_OC = ObserverConfig()


class ConfigError(ValueError):
    """A bad estimator parameter; ``name`` is the parameter's name."""

    def __init__(self, name: str, why: str):
        super().__init__(f"parameter '{name}': {why}")
        self.name = name


@dataclass
class EstimatorConfig:
    """Parameters of the estimator (the ROS parameters of the estimator node, same names)."""

    filter: str = "reduced"            # "reduced" (modified Craig-Bampton) | "full" (baseline)
    mechanism: str = ""                # mechanism YAML path; "" = the packaged six-bar
    sample_dt: float = _OC.dt          # nominal measurement period [s]
    n_substeps: int = _OC.n_substeps   # RK4 substeps per period
    predictor: str = _OC.predictor     # "rk4" | "ll" | "auto"
    backend: str = _OC.backend         # "numba" | "python" | "auto": EKF interval kernels
    q_model: float = _OC.q_model
    q_model_rigid: float = _OC.q_model_rigid
    sigma_scale_R: float = _OC.sigma_scale_R
    p0_q: float = _OC.p0_q
    p0_u: float = _OC.p0_u
    p0_rate: float = _OC.p0_rate
    gate: float = 1000.0               # NIS (chi-square, dof 6) gate on updates; 0 = off.  The
    #                                    six-bar's clean NIS peaks at 27 (1501 samples, seed 0);
    #                                    P(chi2_6 > 1000) ~ 1e-200: no clean sample is ever gated
    max_joint_rate: float = 50.0       # [rad/s] angle plausibility: |angle - q| over one period
    #                                    <= this x dt + angle_gate_sigma x sqrt(P_qq + R_qq); 0 = off.
    #                                    The six-bar's semicircle moves < 3 rad/s: >15x margin
    angle_gate_sigma: float = 10.0     # k of that k-sigma term (P of the estimate + R of the sensor)
    max_torque: float = 20.0           # [N m] torque plausibility bound of an actuator whose
    #                                    mechanism entry has no torque_limit (with one: that limit
    #                                    + 6 Table-3 sigma_T); a torque part beyond its bound is not
    #                                    taken (the last good torque stays held); 0 = no bound there
    max_rejections: int = 10           # consecutive rejected samples (gate or plausibility) after
    #                                    which the filter re-initialises from the measurement (20 ms:
    #                                    the mechanism really is elsewhere)
    max_gap: float = _OC.max_gap       # [s] longer gap between samples: re-initialise
    torque_filter_hz: float = getattr(_OC, "torque_filter_hz", 0.0)  # torque low-pass, 0 = off
    torque_input: str = "measured"     # "measured" (the torque sensors, paper) | "applied" (the
    #                                    torque the plant applied = the command, in closed loop)
    applied_torque_sigma_scale: float = 0.05   # torque_input "applied": Sigma_T = (this x Table 3
    #                                    sigma_T)^2, the drive's error on the command (5 %: 0.01 N m
    #                                    on T1; 0-0.2 give the same closed loop within the seeds' spread)
    max_pending: int = 250             # incomplete samples kept waiting for their parts (0.5 s:
    #                                    delivery of the three topics can be skewed that much
    #                                    on a loaded machine)
    reset_on_divergence: bool = True
    time_jump_parts: int = 30          # consecutive parts out of the accepted time range (older
    #                                    than lag_window, or future_tolerance ahead), their stamps
    #                                    not decreasing among themselves (a new timeline: a bag
    #                                    replayed, a clock stepped) that mean "time jumped": reset
    sensor_sigma: str = ""             # "name=sigma, ...": noise std of these channels (angles,
    #                                    curvatures, torques by name) instead of the mechanism
    #                                    file's: your sensors' (observer.parse_sensor_sigma)
    # asynchronous multirate fusion (issue #17): every part is an event at its own stamp
    fusion_window: float = 0.01        # [s] of stamp time a part waits for the parts of the same
    #                                    stamp from streams that usually share its stamps (the
    #                                    simulated plant: all three) and have not moved past it; a
    #                                    stream whose last part had a stamp of its own is not
    #                                    waited for.  5 periods at 500 Hz: beyond it a part is
    #                                    fused late (lag_window), so this bounds latency, not accuracy
    wait_for_late_streams: bool = False  # a stream delivered more than fusion_window behind the
    #                                    newest stamp is waited for that long (at most lag_window)
    #                                    while it stays behind (StreamFusion._delivery): no
    #                                    re-filtering per sample under a sustained skew.  Off: with
    #                                    it on, the sample bag replayed into a live node fused most
    #                                    samples incomplete (late parts, torques alone; cause open)
    lag_window: float = 0.05           # [s] a part older than the newest fused event but within
    #                                    this of the newest stamp is fused in order by re-filtering
    #                                    from the state saved before it (refiltered_parts); older:
    #                                    late_parts.  0 = no re-filtering
    max_history: int = 100             # fused events kept for re-filtering (bounds memory and the
    #                                    CPU of one late part: <= this many events re-fused)
    sensor_timeout: float = 0.05       # [s] a stream without a part for this long (stamp time of
    #                                    the newest part) is silent: reported, not waited for
    torque_timeout: float = 0.02       # [s] torques older than this are stale: the last one stays
    #                                    held (zero-order hold) but Q takes torque_stale_sigma for it
    torque_stale_sigma: float = 0.0    # [N m] std of the unknown torque change while torques are
    #                                    stale, if above the channel's own sigma_T; 0 = the last
    #                                    torque held with its own sigma_T.  Measured (six-bar,
    #                                    torque_stale_growth 0,
    #                                    torques lost 0.4 s mid-motion, 4 noise draws): 0 gives
    #                                    2.3 mrad / 0.43 mm in the gap and 2.0 mrad 0.1-0.3 s after;
    #                                    1 N m gave 3.6 mrad in the gap and 15 mrad after: a large
    #                                    Q through M~^-1 F~ drives the estimate off (one sigma
    #                                    for every channel: 1000 x T3's own 1 mN m)
    torque_stale_growth: float = 100.0  # [1/s] stale torques' variance grows as a random walk:
    #                                    sigma_i^2 (1 + this x (t - stamp of the held torque)) per
    #                                    channel (its sigma_T, or torque_stale_sigma); 0 = constant.
    #                                    Measured (six-bar, torques lost 0.4 s mid-motion, 4 noise
    #                                    draws): 0 gives 2.3 mrad in the gap and 2.0 mrad 0.1-0.3 s
    #                                    after (nominal 1.24 / 1.43); 100 gives 1.26 / 1.42; 30 /
    #                                    300 trade the gap against the recovery (docs/fusion.md)
    future_tolerance: float = 10.0     # [s] a part stamped more than this after the newest
    #                                    accepted stamp is rejected (future_parts), not obeyed (a
    #                                    pause of every stream longer than this costs
    #                                    time_jump_parts parts, then re-initialises)
    converged_window: int = 250        # accepted updates in the convergence NIS window
    converged_nis_factor: float = 2.0  # converged: window mean NIS < factor * dim(y)
    timing_window: int = 1000          # step times kept for the median/p99

    @classmethod
    def from_dict(cls, d: dict | None) -> EstimatorConfig:
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(unknown[0], f"unknown estimator parameter(s): {', '.join(unknown)}")
        return cls(**d)

    def validate(self) -> None:
        """Raise ValueError naming the first bad parameter."""
        def bad(name, why):
            raise ConfigError(name, f"{getattr(self, name)!r} {why}")
        if self.filter not in ("reduced", "full"):
            bad("filter", "must be 'reduced' or 'full'")
        if self.predictor not in ("rk4", "ll", "auto"):
            bad("predictor", "must be 'rk4', 'll' or 'auto'")
        if self.backend not in ("numba", "python", "auto"):
            bad("backend", "must be 'numba', 'python' or 'auto'")
        for name in ("sample_dt", "q_model", "q_model_rigid", "sigma_scale_R", "p0_q", "p0_u",
                     "p0_rate", "max_gap", "converged_nis_factor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be a finite number > 0")
        for name in ("fusion_window", "lag_window", "sensor_timeout", "torque_timeout",
                     "torque_stale_sigma", "torque_stale_growth", "future_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, "must be a finite number >= 0")
        if not isinstance(self.wait_for_late_streams, bool):
            bad("wait_for_late_streams", "must be true or false")
        if self.torque_input not in ("measured", "applied"):
            bad("torque_input", "must be 'measured' or 'applied'")
        for name in ("gate", "torque_filter_hz", "applied_torque_sigma_scale", "max_joint_rate",
                     "angle_gate_sigma", "max_torque"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, "must be a finite number >= 0 (0 = off)")
        for name, lo in (("n_substeps", 1), ("max_pending", 1), ("time_jump_parts", 1), ("max_rejections", 1),
                         ("converged_window", 1), ("timing_window", 1), ("max_history", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                bad(name, f"must be an integer >= {lo}")
        if self.max_gap < self.sample_dt:
            bad("max_gap", f"must be >= sample_dt ({self.sample_dt})")

    def observer_config(self) -> ObserverConfig:
        kw = dict(dt=self.sample_dt, n_substeps=self.n_substeps, predictor=self.predictor,
                  q_model=self.q_model, q_model_rigid=self.q_model_rigid,
                  sigma_scale_R=self.sigma_scale_R, p0_q=self.p0_q, p0_u=self.p0_u,
                  p0_rate=self.p0_rate, gate=self.gate if self.gate > 0 else None,
                  max_gap=self.max_gap, backend=self.backend,
                  torque_sigma_scale=self.applied_torque_sigma_scale if self.torque_input == "applied" else 1.0,
                  sensor_sigma=self.sensor_sigma)
        if self.torque_filter_hz:
            kw["torque_filter_hz"] = self.torque_filter_hz
        return ObserverConfig(**kw)


def make_core_observer(cfg: EstimatorConfig) -> Observer:
    """The observer named by ``cfg.filter`` on the nominal model of ``cfg.mechanism``.

    Raises :class:`ConfigError` naming the parameter at fault."""
    from flexobs_core.model.mechanism import load_mechanism
    try:
        mech = load_mechanism(cfg.mechanism or None)
    except Exception as e:  # noqa: BLE001 - any load/validation error is the file's fault
        raise ConfigError("mechanism", f"{cfg.mechanism or 'six-bar'!r}: {e}") from e
    if cfg.filter == "reduced":
        try:
            from flexobs_core.reduction import reduced_model as reduction  # noqa: F401
        except ImportError as e:
            raise ConfigError("filter", "'reduced' needs flexobs_core.reduction.reduced_model, not available "
                              f"({e}): use 'full'") from e
    try:
        return make_observer(cfg.filter, mech, cfg.observer_config())
    except ValueError as e:
        name = next((n for n in ("sensor_sigma", "backend", "predictor") if n in str(e)), "filter")
        raise ConfigError(name, str(e)) from e


# The estimator's counters, the one list (name: meaning).  status() holds every one, each
# EstimatorStatus message carries each as a uint64 field of the same name, /diagnostics as a
# key of the same name, `./flexobs reestimate --json` under "status"; the estimator YAML
# repeats the meanings.  All count from construction or the last reset() (~/reset).
COUNTERS: dict[str, str] = {
    # stream bookkeeping (parts are the per-topic messages of one stamp)
    "parts_received": "measurement parts received (every kind, decodable or not)",
    "parts_accepted": "parts taken into a pending sample",
    "samples_complete": "samples whose three parts all arrived",
    "samples_estimated": "samples (distinct stamps) that produced an estimate, in stamp order; "
                         "events re-fused by a re-filtering are not counted again",
    "incomplete_dropped": "samples fused without a part that streams sharing their stamp usually "
                          "carry (lost, damaged, or waited for longer than fusion_window): fused "
                          "with the rows that arrived (the name is kept; before #17 they were dropped); "
                          "one whose part came later and was re-filtered in is counted no more",
    "late_parts": "parts older than lag_window, or of a kind already fused at their stamp (skipped)",
    "duplicate_parts": "a second part of one kind for a pending stamp (skipped)",
    "nonfinite_parts": "parts holding NaN/Inf (skipped: the sample stays incomplete)",
    "bad_size_parts": "parts with the wrong number of values or unreadable values/stamp",
    "bad_name_parts": "parts whose names do not match the mechanism's",
    "bad_kind_parts": "parts of an unknown kind",
    "undecodable_parts": "messages whose bytes could not be decoded",
    # gating: a rejected sample never touches the filter state (the filter predicts through it)
    "rejected_implausible": "samples whose angles moved more than max_joint_rate x dt + "
                            "angle_gate_sigma x sigma from the estimate (predicted through), or "
                            "an initialisation refused (an angle > 100 rad from q*)",
    "rejected_torque": "torque parts beyond an actuator's bound (its torque_limit + 6 sigma_T, or "
                       "max_torque): the last good torque stays held",
    "rejected_gated": "updates rejected by the NIS gate `gate` (predicted through)",
    "rejected_nan": "updates the EKF rejected as non-finite (the core drops such parts first)",
    "rejected_singular": "updates rejected for a singular innovation covariance",
    "cov_repaired": "covariances that failed the covariance promise (Cholesky) and were repaired "
                    "on their correlation matrix (flexobs_core.estimation.kalman; 0 expected)",
    # re-initialisations: each restores the observer and the model (warm starts, caches,
    # kernel work arrays) to their state at construction, then starts at rest at the angles
    "initializations": "filter (re-)initialisations, the first included",
    "stale_resets": "re-initialisations after a gap > max_gap",
    "divergences": "steps where the filter diverged (non-finite state); re-initialises",
    "step_errors": "steps that failed otherwise (e.g. loop closure); re-initialises",
    "time_jump_resets": "resets after time_jump_parts consecutive late parts (time went back)",
    "rejection_resets": "re-initialisations from the measurement after max_rejections "
                        "consecutive rejected samples (or a rejection right after an initialisation)",
    # filter
    "updates": "measurement updates applied",
    "predictions": "prediction (time-propagation) steps kept",
    "out_of_order": "samples the observer refused as not newer than its time",
    "ahead_predictions": "predictions made ahead of the next sample (predict_ahead)",
    "ahead_undone": "predictions ahead undone (the next sample had another stamp)",
    "resets": "reset() calls (~/reset) since construction (not zeroed by reset)",
    # sums kept for EstimatorStatus's earlier fields
    "rejected_stale": "late_parts + duplicate_parts",
    "incomplete_samples": "= incomplete_dropped",
}
# The counters of the asynchronous fusion (issue #17), part of COUNTERS (below): EstimatorStatus
# fields, /diagnostics, `reestimate --json`
FUSION_COUNTERS: dict[str, str] = {
    "events_fused": "events fused: groups of parts of one stamp (a full sample or any subset)",
    "partial_updates": "measurement updates with a subset of the rows (one sensor's message)",
    "torque_events": "torque parts fused alone (an input change at their own stamp, no update)",
    "refiltered_parts": "late parts within lag_window fused in order by re-filtering",
    "refiltered_events": "events re-fused for those re-filterings",
    "future_parts": "parts stamped more than future_tolerance after the newest stamp (skipped)",
    "pending_overflow": "waiting stamps released early because max_pending were waiting",
    "stream_silences": "times a stream fell silent (no part for sensor_timeout)",
    "torque_stale_predictions": "predictions on torques older than torque_timeout (torque_stale_sigma)",
    "clock_rejected_parts": "parts stamped farther than the caller's clock tolerance from its clock "
                            "(the node's clock_tolerance; skipped)",
}
COUNTERS.update(FUSION_COUNTERS)


def config_fields() -> dict[str, Any]:
    """Default value of every :class:`EstimatorConfig` field (for parameter declaration)."""
    return asdict(EstimatorConfig())
