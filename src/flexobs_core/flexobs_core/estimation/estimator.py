"""Live estimation core: measurement streams in, estimates out (no ROS, no clock).

:class:`EstimatorCore` is what the estimator node (and the offline bag re-estimation) runs.
It receives the three measurement streams of the plant one *part* at a time, each part
stamped with integer nanoseconds::

    core = EstimatorCore(EstimatorConfig(filter="reduced"))
    for kind, stamp_ns, names, values in stream:          # kind: angles|curvatures|torques
        for out in core.add(kind, stamp_ns, names, values):
            publish(out)                                   # plain dict, see below
    core.status()                                          # counters, NIS, timing
    core.reset()                                           # re-initialise on the next sample

Fusion (issue #17).  Every part is an event at its own stamp: a real robot's encoder, strain
DAQ and motor-current drivers have their own rates and clocks, and their stamps never coincide.
Parts of one stamp form one group; a group waits (at most ``fusion_window`` of stamp time) only
for the streams that usually share its stamps (the simulated plant's three topics) and have not
moved past it nor fallen silent; then it is fused: a time update (RK4 substeps of the reduced
model over any interval) to its stamp, and a correction with the rows it carries (angles,
curvatures, or both: ``Observer.update(y, rows)``).  Torques are inputs: zero-order held from
their own stamp (a torque part alone is an input change at its stamp, ``torque_events``); their
noise enters Q as one held sample over a whole hold, or as white noise of the same strength over
a part of a hold (``Observer.torque_noise``).  Equal stamps on all three streams (the simulated
plant, a bag of it) give exactly the synchronous filter of the paper (``Observer.step``).
A part older than the last fused event but within ``lag_window`` of the newest stamp is fused in
order: back to the state saved before the first event at or after its stamp, then every event
from there again (``refiltered_parts``; at most ``max_history`` events kept).  Older parts, and a
second part of a kind already fused at a stamp, are ``late_parts`` / ``duplicate_parts``; a part
stamped more than ``future_tolerance`` after the newest is ``future_parts``.  A stream without a
part for ``sensor_timeout`` is silent (``stream_silences``, ``status()["silent_streams"]``): the
others go on (the covariance grows where it informed the state); torques older than
``torque_timeout`` are stale: the last stays held (``torque_stale_predictions``, Q per
``torque_stale_sigma``).  A part with NaN/Inf is ``nonfinite_parts``, one with the wrong number
of values ``bad_size_parts``, one whose names do not match the mechanism's ``bad_name_parts``
(names are matched and reordered; empty names = the expected order).  Skipped parts never reach
the filter and never raise.  Memory is bounded whatever arrives (``max_pending`` waiting
stamps, ``max_history`` saved events).

Filtering.  The first event with angles (after construction or :meth:`reset`) initialises the
observer at rest at the measured angles, as the offline study does.  The "torques" part is
whatever torque stream the caller feeds: the measured torques (``torque_input="measured"``, the
paper) or, in a closed loop, the torques the plant *applied* (``"applied"``: the commands, known
exactly; Q then uses ``applied_torque_sigma_scale`` x Table 3's sigma_T instead of sigma_T, see
``Observer``).  Filter time is ``(stamp_ns - stamp of the initialising event) * 1e-9`` seconds,
so float precision does not depend on the epoch.  Every stream silent for longer than
``max_gap`` re-initialises at the next event (``stale_resets``: never at rest in the middle of a
motion while measurements keep coming); a diverged filter (non-finite state) is re-initialised on
the next event when ``reset_on_divergence`` (``divergences``); ``time_jump_parts`` consecutive
parts out of the accepted time range, stamps not decreasing among themselves (a bag played
again, a stepped clock: a *sustained* jump, not one message), reset (``time_jump_resets``).

Robustness (issue #14).  A sample passes three gates before it touches the filter: its
angles within ``max_joint_rate`` x dt + ``angle_gate_sigma`` x sqrt(P_qq + R_qq) of the last
estimate (else ``rejected_implausible``), the EKF's NIS gate ``gate`` (``rejected_gated``);
both predict through the sample without a correction.  Torques beyond an actuator's bound
(its mechanism ``torque_limit`` + 6 sigma_T, else ``max_torque``) are not held
(``rejected_torque``: the last good ones stay).  ``max_rejections`` consecutive rejections (or
one right after an initialisation) re-initialise from the measurement (``rejection_resets``);
a step that raises re-initialises too.  Every (re-)initialisation first restores the observer,
its EKF and its model (loop-closure warm starts, LRU caches, kernel work arrays) from the
snapshot taken at construction (``Observer.snapshot``), so the outputs from there on are bit
for bit those of a fresh core fed the same samples.  Counters: :data:`COUNTERS`, the one list.

Latency.  A live caller may call :meth:`EstimatorCore.predict_ahead` after publishing the
outputs of a sample: the next sample then needs only the correction (see the method).

Outputs are plain dicts (numpy arrays inside), one per filtered sample:
``stamp_ns, t, initialized, accepted, reason, nis, innovation, step_ms, correction_ms,
estimate`` (``step_ms``: predict + update of the sample, wall clock; ``correction_ms``: the
part done on its arrival, less than ``step_ms`` after a :meth:`predict_ahead`) where
``estimate`` is ``Observer.estimate()`` (p, p_dot, q, q_dot, tip_elastic,
tip_elastic_velocity, tip_position, tip_position_cov, tip_yaw, P, tip_cov).  Everything but
``step_ms`` (wall-clock timing) is a deterministic function of the input sequence.

Convergence.  ``status()["converged"]`` is true while the mean NIS over the last
``converged_window`` accepted updates is below ``converged_nis_factor`` x the measurement
dimension (its expectation for a consistent filter is the dimension itself).
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from flexobs_core.estimation.kalman import FilterDivergedError
from flexobs_core.estimation.observer import Observer, ObserverConfig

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
    #                                    torques lost 0.4 s mid-motion, 4 noise draws): 0 gives
    #                                    2.3 mrad / 0.43 mm in the gap and 2.0 mrad 0.1-0.3 s after;
    #                                    1 N m gave 3.6 mrad in the gap and 15 mrad after: a large
    #                                    Q through M~^-1 F~ drives the elastic estimate off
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
                     "torque_stale_sigma", "future_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, "must be a finite number >= 0")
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
    from flexobs_core.estimation.observer import make_observer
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
    "samples_estimated": "samples that produced an estimate (one output each)",
    "incomplete_dropped": "samples fused without a part that streams sharing their stamp usually "
                          "carry (lost, damaged, or waited for longer than fusion_window): fused "
                          "with the rows that arrived (the name is kept; before #17 they were dropped)",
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
_STREAM_COUNTERS = ("parts_received", "parts_accepted", "samples_complete", "samples_estimated",
                    "incomplete_dropped", "events_fused", "partial_updates", "torque_events",
                    "refiltered_parts", "refiltered_events", "future_parts", "pending_overflow",
                    "stream_silences", "torque_stale_predictions", "clock_rejected_parts", "late_parts", "duplicate_parts", "nonfinite_parts",
                    "bad_size_parts", "bad_name_parts", "bad_kind_parts", "undecodable_parts",
                    "rejected_implausible", "rejected_torque", "initializations", "stale_resets",
                    "divergences", "step_errors", "time_jump_resets", "rejection_resets",
                    "ahead_predictions", "ahead_undone")
_MEMOS = ("_Aq", "_Dq", "_Aq_t", "_Dq_t")   # Observer's Jacobian memos (saved for re-filtering)
_EKF_COUNTERS = ("n_update", "n_predict", "n_rejected_nan", "n_rejected_gated", "n_rejected_singular",
                 "n_out_of_order", "n_cov_repaired")
# an initialisation from angles farther than this from q* [rad] is refused: the loop-closure
# warm start walks there from q* in 0.2 rad steps (<= 500 solves), and no glitch (1e308 rad)
# may start an unbounded walk
MAX_INIT_OFFSET = 100.0


class EstimatorCore:
    """Stamp grouping + observer; see the module docstring.  ``observer`` may be injected."""

    def __init__(self, config: EstimatorConfig | dict | None = None, observer: Observer | None = None):
        cfg = config if isinstance(config, EstimatorConfig) else EstimatorConfig.from_dict(config)
        cfg.validate()
        self.cfg = cfg
        self.obs = observer if observer is not None else make_core_observer(cfg)
        o = self.obs
        na = len(o.angle_idx)
        self.expected = {"angles": list(o.y_names[:na]), "curvatures": list(o.curv_names),
                         "torques": list(o.torque_names)}
        self._dt_ns = int(round(cfg.sample_dt * 1e9))
        ns = lambda v: int(round(v * 1e9))   # noqa: E731
        self._window_ns, self._lag_ns = ns(cfg.fusion_window), ns(cfg.lag_window)
        self._timeout_ns, self._torque_timeout_ns = ns(cfg.sensor_timeout), ns(cfg.torque_timeout)
        self._future_ns, self._max_gap_ns = ns(cfg.future_tolerance), ns(cfg.max_gap)
        st = np.diag(getattr(o, "Sigma_T", np.zeros((len(o.torque_names),) * 2)))
        self._Sigma_T_stale = np.diag(np.maximum(st, cfg.torque_stale_sigma ** 2))
        self._y = np.zeros(o.ny)
        # the known-good state every re-initialisation returns to (see _init_at); an injected
        # observer without snapshot/restore (a test double) is only reset()
        self._pristine = o.snapshot() if hasattr(o, "snapshot") else None
        self._angle_R = np.diag(o.R)[:na].copy() if hasattr(o, "R") else np.zeros(na)
        q_star = getattr(getattr(o.full, "mech", None), "q_star", None)
        self._angle_star = None if q_star is None else np.asarray(q_star, float)[o.angle_idx]
        self._torque_bound = self._torque_bounds()
        self.resets = 0
        self.last_error = ""
        self.reset()
        self.resets = 0

    def _torque_bounds(self) -> np.ndarray:
        """Per actuator: the drive cannot exceed the mechanism's ``torque_limit``, the sensor adds
        its noise (6 x the channel's sigma_T from the mechanism file, ``Observer.sigma``: a
        saturated drive's sample is rejected with odds 2e-9, and then only held over); without a
        limit ``max_torque`` (inf when 0: no bound)."""
        sigma = getattr(self.obs, "sigma", {})
        acts = {a.name: a for a in getattr(getattr(self.obs.full, "mech", None), "actuators", [])}
        out = []
        for n in self.expected["torques"]:
            lim = getattr(acts.get(n), "torque_limit", None)
            if lim is not None:
                out.append(float(lim) + 6.0 * float(sigma.get(n, 0.0)))
            else:
                out.append(self.cfg.max_torque if self.cfg.max_torque > 0 else math.inf)
        return np.array(out)

    # ------------------------------------------------------------------ info
    def info(self) -> dict:
        """Static description: names of every vector in the outputs, filter type, sizes."""
        o = self.obs
        return {"filter_type": o.filter_type, "predictor": o.predictor,
                "predictor_detail": getattr(o, "predictor_detail", o.predictor), "state_dim": int(o.nz),
                "p_names": list(o.model.p_names), "q_names": list(o.full.mech.q_names),
                "tip_names": ["tip_x", "tip_y"], "y_names": list(o.y_names),
                "angle_names": self.expected["angles"], "curvature_names": self.expected["curvatures"],
                "torque_names": self.expected["torques"], "config": asdict(self.cfg)}

    # ------------------------------------------------------------------ control
    def reset(self) -> None:
        """Forget the filter state, the pending parts and the counters; the next complete
        sample initialises the filter."""
        self.resets += 1
        self._reset_stream()
        self.counters = dict.fromkeys(_STREAM_COUNTERS, 0)
        self._nis_win: deque[float] = deque(maxlen=self.cfg.converged_window)
        self._nis_win_sum, self._nis_win_n = 0.0, 0   # running sum, re-summed every window
        self._nis_sum, self._nis_n = 0.0, 0
        self._step_ms: deque[float] = deque(maxlen=self.cfg.timing_window)
        self._last_nis = math.nan
        self._last_innovation = np.zeros(self.obs.ny)
        self.ever_converged = False
        self._ekf_acc = dict.fromkeys(_EKF_COUNTERS, 0)
        self._n_predict_to = 0
        self._ekf_base = self._ekf_now()

    def _reset_stream(self) -> None:
        self._pending: dict[int, dict[str, np.ndarray]] = {}
        self._last_stamp: int | None = None
        self._t0_ns: int | None = None
        self._held: np.ndarray | None = None
        self._need_init = True
        self._late_streak = 0
        self._ahead = None   # (stamp predicted to, snapshot before the prediction)
        self._rejected_streak = 0     # consecutive samples rejected by a gate
        self._since_init = 0          # samples filtered since the last initialisation
        self._q_ref = None            # angles, their variances: the last estimate's (plausibility)
        self._last_meas = None        # stamp of the last measurement event fused
        self._last_full = False       # the last event was a full sample (predict_ahead)
        self._held_stamp = None       # stamp of the held torques
        self._tau_period = None       # ns between the last two torque samples (their hold)
        self._seen: dict[str, int] = {}    # newest stamp per kind
        self._co: dict[str, bool] = {}     # per kind: its last part shared its stamp with another
        self._newest = None           # newest accepted stamp (any kind)
        self._resume = None           # first stamp after every stream was silent (or the first)
        self._silent: set[str] = set()
        self._hist: deque = deque()   # (stamp, parts, state before) of the fused events
        self._hist_floor = -(1 << 62)  # no re-filtering at or before this stamp
        self._jump_streak, self._jump_last, self._jump_kinds = 0, 0, set()

    def _ekf_now(self) -> dict:
        e = self.obs.ekf
        d = {k: int(getattr(e, k, 0)) for k in _EKF_COUNTERS}
        d["n_out_of_order"] = int(self.obs.n_out_of_order)
        return d

    # ------------------------------------------------------------------ input
    def add(self, kind: str, stamp_ns: int, names, values) -> list[dict]:
        """One measurement part; returns the outputs it completed (0 or 1 dicts)."""
        c = self.counters
        c["parts_received"] += 1
        exp = self.expected.get(kind) if type(kind) is str else None
        if exp is None:
            c["bad_kind_parts"] += 1
            return []
        try:
            stamp = int(stamp_ns)
            vals = values if type(values) is np.ndarray and values.dtype is _F8 and values.ndim == 1 \
                else np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            c["bad_size_parts"] += 1
            return []
        if vals.size != len(exp):
            c["bad_size_parts"] += 1
            return []
        if names is not None and type(names) is not list:
            names = list(names)
        if names and names != exp:
            if sorted(names) != sorted(exp) or len(set(names)) != len(names):
                c["bad_name_parts"] += 1
                return []
            vals = vals[[names.index(n) for n in exp]]
        if not all(map(math.isfinite, vals.tolist())):
            c["nonfinite_parts"] += 1
            return []
        return self._accept(kind, stamp, vals)

    def reject_clock(self, kind: str) -> None:
        """Count a part the caller refused for its stamp (too far from its clock):
        ``clock_rejected_parts``."""
        self.counters["parts_received"] += 1
        self.counters["clock_rejected_parts"] += 1

    def reject(self, kind: str) -> None:
        """Count a part that could not even be decoded (e.g. corrupt bytes): ``undecodable_parts``."""
        self.counters["parts_received"] += 1
        self.counters["undecodable_parts"] += 1

    # ------------------------------------------------------------------ stream layer
    def _accept(self, kind: str, stamp: int, vals: np.ndarray) -> list[dict]:
        """Stamp sanity, then the part waits in its stamp's group (or is fused late)."""
        c = self.counters
        newest = self._newest
        if newest is not None and stamp > newest + self._future_ns:
            c["future_parts"] += 1
            return self._bad_stamp(kind, stamp)
        last = self._last_stamp
        if last is not None and stamp <= last:
            if stamp < self._newest - self._lag_ns or not self._hist or stamp <= self._hist_floor:
                c["late_parts"] += 1
                return self._bad_stamp(kind, stamp)
            self._jump_streak = 0
            return self._refilter(kind, stamp, vals)
        self._jump_streak = 0
        pending = self._pending
        parts = pending.get(stamp)
        if parts is None:
            if len(pending) >= self.cfg.max_pending:    # release the oldest, bounded memory
                c["pending_overflow"] += 1
                out = self._release(force=min(pending))
            else:
                out = []
            parts = pending[stamp] = {}
        elif kind in parts:
            c["duplicate_parts"] += 1
            return []
        else:
            out = []
        parts[kind] = vals
        c["parts_accepted"] += 1
        seen = self._seen
        if kind not in seen or stamp > seen[kind]:
            seen[kind] = stamp
        if newest is None or stamp > newest:
            self._newest = stamp
            if newest is None or stamp - newest > self._timeout_ns:
                self._resume = stamp          # after a silence of every stream: none is silent yet
            self._check_silence()
        return out + self._release()

    def _bad_stamp(self, kind: str, stamp: int) -> list[dict]:
        """A part out of the accepted time range: ``time_jump_parts`` of them in a row whose
        stamps do not decrease (a timeline of their own), among them parts of every stream that
        is not silent, mean time jumped: start again.  (One stream late alone is not a jump: a
        caller that fell behind and drains one topic's backlog after the others' delivers its
        parts late, in order, while the other streams are on time: counted, never a reset.)"""
        if self._jump_streak and stamp >= self._jump_last:
            self._jump_streak += 1
            self._jump_kinds.add(kind)
        else:
            self._jump_streak = 1
            self._jump_kinds = {kind}
        self._jump_last = stamp
        if self._jump_streak >= self.cfg.time_jump_parts and \
                all(k in self._jump_kinds for k in KINDS if k in self._seen and not self._is_silent(k)):
            self._time_jump()
        return []

    def _waits_for(self, kind: str, stamp: int) -> bool:
        """A group at ``stamp`` lacking ``kind`` still waits for it: that stream shares its
        stamps with others (its last part was in a group with another kind), has not moved past
        ``stamp`` and is not silent."""
        seen = self._seen.get(kind)
        if seen is not None and (seen > stamp or not self._co.get(kind, True)):
            return False
        return not self._is_silent(kind)

    def _is_silent(self, kind: str) -> bool:
        """No part of this kind for sensor_timeout of stamp time while others came (counted
        from the last time every stream resumed after a common silence)."""
        seen = self._seen.get(kind)
        since = self._resume if seen is None else max(seen, self._resume)
        return self._newest - since > self._timeout_ns

    def _release(self, force: int | None = None) -> list[dict]:
        """Fuse the waiting groups, oldest first, while the oldest can go: complete, or every
        kind it lacks not waited for any more, or older than fusion_window (``force``: up to
        that stamp regardless)."""
        pending, out = self._pending, []
        horizon = self._newest - self._window_ns
        while pending:
            stamp = min(pending) if len(pending) > 1 else next(iter(pending))
            parts = pending[stamp]
            if len(parts) < 3 and (force is None or stamp > force) and stamp >= horizon:
                if any(self._waits_for(k, stamp) for k in KINDS if k not in parts):
                    break
            del pending[stamp]
            o = self._fuse(stamp, parts)
            if o is not None:
                out.append(o)
        return out

    def flush(self) -> list[dict]:
        """Fuse every waiting group now (the end of a bag, or a live caller whose streams went
        quiet: nothing else would release the last parts)."""
        if not self._pending:
            return []
        return self._release(force=max(self._pending))

    def _fuse(self, stamp: int, parts: dict, history: bool = True) -> dict | None:
        """One event: the group of parts of one stamp (saved for re-filtering first)."""
        c = self.counters
        c["events_fused"] += 1
        if len(parts) == 3:
            c["samples_complete"] += 1
        else:
            missing = [k for k in KINDS if k not in parts]
            if any(self._co.get(k, False) for k in missing):
                c["incomplete_dropped"] += 1
        co = len(parts) > 1
        for k in parts:
            self._co[k] = co
        if history and self._lag_ns > 0 and not self._need_init:
            hist = self._hist
            hist.append((stamp, parts, self._save()))
            if len(hist) > self.cfg.max_history:
                self._hist_floor = hist.popleft()[0]
        out = self._filter(stamp, parts)
        if self._need_init or (out is not None and out["initialized"]):
            self._hist.clear()             # nothing before an initialisation can be re-filtered
            self._hist_floor = stamp
        return out

    def _save(self) -> tuple:
        """What fusing an event changes: the filter state (x, P, t, the torque low-pass, the
        Jacobian memos) and this core's (held torques, their stamp, gates, last stamp)."""
        o = self.obs
        e = o.ekf
        obs = (e._x.copy(), e._P.copy(), o.t, getattr(o, "_tau_f", None),
               *(getattr(o, a, None) for a in _MEMOS)) if hasattr(e, "_x") else None
        return (obs, self._held, (self._held_stamp, self._tau_period), self._q_ref,
                (self._last_stamp, self._last_meas), self._rejected_streak, self._since_init, self._ahead)

    def _load(self, snap: tuple) -> None:
        obs, self._held, held_at, self._q_ref, last, self._rejected_streak, self._since_init, ahead = snap
        self._held_stamp, self._tau_period = held_at
        self._last_stamp, self._last_meas = last
        self._ahead = None
        if obs is not None:
            o = self.obs
            o.ekf._x, o.ekf._P, o.t = obs[0].copy(), obs[1].copy(), obs[2]
            if hasattr(o, "_tau_f"):
                o._tau_f = obs[3]
            for a, v in zip(_MEMOS, obs[4:], strict=True):
                setattr(o, a, v)
            if ahead is not None:     # saved after a prediction ahead: back to before it
                self._restore(ahead[1])

    def _refilter(self, kind: str, stamp: int, vals: np.ndarray) -> list[dict]:
        """A late part within lag_window: back to the state saved before the first fused event
        at or after its stamp, then every event from there again, this part in its place.
        Returns the output of the newest event (the current estimate, now with the part)."""
        c, hist = self.counters, self._hist
        if hist[-1][0] < stamp:            # after the last event kept (a torque event since)
            c["late_parts"] += 1
            return []
        i = next(j for j, h in enumerate(hist) if h[0] >= stamp)
        if hist[i][0] == stamp:
            if kind in hist[i][1]:
                c["late_parts"] += 1        # that kind is fused at that stamp already
                return []
            groups = [(stamp, {**hist[i][1], kind: vals})] + [(h[0], h[1]) for h in list(hist)[i + 1:]]
        else:
            groups = [(stamp, {kind: vals})] + [(h[0], h[1]) for h in list(hist)[i:]]
        c["parts_accepted"] += 1
        c["refiltered_parts"] += 1
        seen = self._seen
        if kind not in seen or stamp > seen[kind]:   # the stream is alive (not silent) again
            seen[kind] = stamp
            self._check_silence()
        self._load(hist[i][2])
        for _ in range(len(hist) - i):
            hist.pop()
        last = None
        for st, parts in groups:
            c["refiltered_events"] += 1
            c["events_fused"] -= 1            # the same events again: counted once
            if len(parts) == 3:
                c["samples_complete"] -= 1
            out = self._fuse(st, parts)
            if out is not None:
                last = out
        if last is None:
            return []
        last["refiltered"] = True
        return [last]

    def _check_silence(self) -> None:
        """Streams without a part for sensor_timeout (stamp time) are silent: counted once per
        silence, listed in status()["silent_streams"]."""
        now = self._silent
        for k in KINDS:
            silent = self._is_silent(k)
            if silent and k not in now:
                now.add(k)
                self.counters["stream_silences"] += 1
            elif not silent and k in now:
                now.discard(k)

    def _torques_stale(self) -> bool:
        hs = self._held_stamp
        return self._newest is not None and (hs is None or self._newest - hs > self._torque_timeout_ns)

    def _time_jump(self) -> None:
        self._reset_stream()
        self.counters["time_jump_resets"] += 1

    # ------------------------------------------------------------------ filter
    def _init_at(self, stamp: int, parts) -> bool:
        """Re-initialise at this sample: the observer and its model back to the known-good
        state taken at construction (EKF, Jacobian memos, the loop-closure warm starts, LRU
        caches and kernel work arrays: whatever the last run left there), then at rest at the
        measured angles.  A fresh core fed the same samples from here gives the same outputs,
        bit for bit.  False (nothing touched) for angles too far from q* to start from."""
        ang = parts["angles"]
        if self._angle_star is not None and not np.all(np.abs(ang - self._angle_star) <= MAX_INIT_OFFSET):
            self.counters["rejected_implausible"] += 1
            self._need_init = True
            return False
        # the EKF zeroes its counters on reset: fold them in first, so ours stay cumulative
        now = self._ekf_now()
        for k in _EKF_COUNTERS:
            self._ekf_acc[k] += now[k] - self._ekf_base[k]
        if self._pristine is not None:
            self.obs.restore(self._pristine)
        self._ahead = None
        self.obs.reset(0.0, ang)
        self._ekf_base = self._ekf_now()
        self._t0_ns = stamp
        self._need_init = False
        self._rejected_streak = 0
        self._since_init = 0
        self.counters["initializations"] += 1
        return True

    def _plausible(self, angles, dt: float) -> bool:
        """The angles are within max_joint_rate x dt + angle_gate_sigma x sqrt(P_qq + R_qq) of
        the last estimate (a move no mechanism within its joint-rate limit makes in dt)."""
        cfg = self.cfg
        if cfg.max_joint_rate <= 0 or self._q_ref is None:
            return True
        q, var = self._q_ref
        bound = cfg.max_joint_rate * dt + cfg.angle_gate_sigma * np.sqrt(var + self._angle_R)
        return bool(np.all(np.abs(angles - q) <= bound))

    def _take_torques(self, tau) -> None:
        """Hold this sample's torques over the next interval, unless one is beyond its bound
        (:meth:`_torque_bounds`; then the last good ones stay held; zeros if there are none yet)."""
        if not np.all(np.abs(tau) <= self._torque_bound):
            self.counters["rejected_torque"] += 1
            if self._held is None:
                self._held = np.zeros_like(tau)
            return
        self._held = tau

    def _take(self, parts, stamp: int) -> None:
        """The torques of this event, if it has some, held from its stamp (zero-order hold)."""
        tau = parts.get("torques")
        if tau is not None:
            held = self._held
            self._take_torques(tau)
            if self._held is not held or self._held_stamp is None:
                hs = self._held_stamp
                if hs is not None and 0 < stamp - hs <= self._max_gap_ns:
                    self._tau_period = stamp - hs
                self._held_stamp = stamp

    def _predict_to(self, t: float, stamp: int) -> None:
        """Time update to filter time t with the held torques; torques older than
        torque_timeout (or none yet) are stale: still held, with torque_stale_sigma in Q."""
        o = self.obs
        held = self._held if self._held is not None else np.zeros(len(self.expected["torques"]))
        hs = self._held_stamp
        # the torque noise of this interval (Observer.torque_noise): one whole hold (from the
        # held sample's stamp to the next torque stamp) as the synchronous filter has it, else
        # a part of a hold: white noise over the torque period
        period = self._tau_period if self._tau_period is not None else self._dt_ns
        whole = hs is not None and hs == self._last_stamp and stamp - hs == period
        hold = 0.0 if whole else period * 1e-9
        if (hs is not None and stamp - hs <= self._torque_timeout_ns) or not hasattr(o, "Sigma_T"):
            o.time_update(t, held, hold)
            return
        self.counters["torque_stale_predictions"] += 1
        keep = o.Sigma_T
        o.Sigma_T = self._Sigma_T_stale
        try:
            o.time_update(t, held, hold)
        finally:
            o.Sigma_T = keep

    def _filter(self, stamp: int, parts) -> dict | None:
        """Fuse one event (a group of parts of one stamp): a full sample as ``Observer.step``
        (the simulated plant's three topics, as before #17), any other group as a time update
        to its stamp and a correction with the rows it carries; torques alone are an input
        change at their stamp (predict to it, then hold them)."""
        o, c = self.obs, self.counters
        t_start = time.perf_counter()
        res = {"accepted": False, "reason": "initialized", "nis": math.nan}
        initialized = False
        ahead_ms = 0.0
        full = len(parts) == 3
        has_ang = "angles" in parts
        if "curvatures" not in parts and not has_ang:          # torques alone: an input change
            c["torque_events"] += 1
            if not self._need_init and self._last_stamp is not None and \
                    stamp - self._last_meas <= self._max_gap_ns and stamp > self._last_stamp:
                try:
                    self._undo_ahead()
                    self._predict_to((stamp - self._t0_ns) * 1e-9, stamp)
                    self._last_stamp = stamp
                except Exception as e:  # noqa: BLE001 - as a failed step below
                    return self._failed(e, stamp, parts)
            self._take(parts, stamp)
            return None
        try:
            if self._need_init:
                if not has_ang or not self._init_at(stamp, parts):
                    self._take(parts, stamp)
                    return None
                initialized = True
            else:
                t = (stamp - self._t0_ns) * 1e-9
                dt_s = (stamp - self._last_meas) * 1e-9
                stale = dt_s > self.cfg.max_gap
                gated = not stale and has_ang and not self._plausible(parts["angles"], dt_s)
                ahead = self._ahead
                if stale:                        # every stream silent past max_gap
                    self._undo_ahead()
                    res = {"accepted": False, "reason": "stale", "nis": math.nan}
                elif gated:                      # predict through it, no correction
                    c["rejected_implausible"] += 1
                    if ahead is None or ahead[0] != stamp:
                        self._undo_ahead()
                        self._predict_to(t, stamp)
                    else:
                        ahead_ms, self._ahead = ahead[2], None
                    res = {"accepted": False, "reason": "implausible", "nis": math.nan}
                elif full and ahead is not None and ahead[0] == stamp:   # predicted already
                    ahead_ms, self._ahead = ahead[2], None
                    r = o.update(np.concatenate((parts["angles"], parts["curvatures"])))
                    res = {"accepted": r.accepted, "reason": r.reason, "nis": r.nis}
                elif full and self._held_stamp is not None \
                        and stamp - self._held_stamp <= self._torque_timeout_ns:
                    self._undo_ahead()
                    res = o.step(t, parts["angles"], parts["curvatures"], self._held)
                else:                            # any subset of the rows (or a stale input)
                    self._undo_ahead()
                    res = self._partial(t, stamp, parts)
                again = None                    # re-initialise at this sample, and why
                if res["reason"] == "stale":
                    c["stale_resets"] += 1
                    again = "stale_reset"
                elif res["reason"] in ("implausible", "gated"):
                    self._rejected_streak += 1
                    # a rejection right after an initialisation: that sample was the bad one
                    if self._rejected_streak >= self.cfg.max_rejections or self._since_init == 1:
                        c["rejection_resets"] += 1
                        again = "rejection_reset"
                else:
                    self._rejected_streak = 0
                if again is not None:
                    if not has_ang or not self._init_at(stamp, parts):
                        self._need_init = True
                        self._take(parts, stamp)
                        return None
                    initialized = True
                    res = {"accepted": False, "reason": again, "nis": math.nan}
            est = o.estimate()
        except Exception as e:  # noqa: BLE001 - the live estimator must not die on one sample
            return self._failed(e, stamp, parts)
        correction_ms = 1e3 * (time.perf_counter() - t_start)
        step_ms = correction_ms + ahead_ms   # the whole predict + update of this sample
        self._last_stamp = self._last_meas = stamp
        self._last_full = full
        self._take(parts, stamp)
        self._since_init += 1
        P = est.get("P")
        ia = o.angle_idx
        self._q_ref = (est["q"][ia], np.diag(P)[ia] if P is not None else np.zeros(len(ia)))
        self._step_ms.append(step_ms)
        nis = float(res["nis"])
        accepted = bool(res["accepted"])
        if accepted:
            self._last_nis = nis
            y = np.array(o.ekf.y, float)
            if y.shape[0] != o.ny:        # a subset: the rows not measured are NaN
                full_y = np.full(o.ny, math.nan)
                full_y[res["rows"]] = y
                y = full_y
            self._last_innovation = y
            # the window's mean is compared with ny: a subset's NIS scaled to ny rows
            self._nis_window_append(nis if "rows" not in res else nis * o.ny / len(res["rows"]))
            self._nis_sum += nis
            self._nis_n += 1
            if self.converged:
                self.ever_converged = True
        c["samples_estimated"] += 1
        return {"stamp_ns": stamp, "t": float(est["t"]), "initialized": initialized,
                "accepted": accepted, "reason": str(res["reason"]),
                "nis": nis, "innovation": self._last_innovation.copy(), "step_ms": step_ms,
                "correction_ms": correction_ms, "estimate": est}

    def _partial(self, t: float, stamp: int, parts) -> dict:
        """Time update to t, then the correction with the rows this event carries."""
        o = self.obs
        self._predict_to(t, stamp)
        na = len(self.expected["angles"])
        y = self._y
        rows = []
        if "angles" in parts:
            y[:na] = parts["angles"]
            rows += range(na)
        if "curvatures" in parts:
            y[na:] = parts["curvatures"]
            rows += range(na, o.ny)
        if len(rows) == o.ny:
            r = o.update(y)
            return {"accepted": r.accepted, "reason": r.reason, "nis": r.nis}
        self.counters["partial_updates"] += 1
        rows = np.array(rows, dtype=np.int64)
        r = o.update(y, rows)
        return {"accepted": r.accepted, "reason": r.reason, "nis": r.nis, "rows": rows}

    def _undo_ahead(self) -> None:
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            self._restore(ahead[1])
            self.counters["ahead_undone"] += 1

    def _failed(self, e: Exception, stamp: int, parts) -> None:
        c = self.counters
        if isinstance(e, FilterDivergedError):
            c["divergences"] += 1
            if self.cfg.reset_on_divergence:
                self._need_init = True
        else:    # the state is unusable (e.g. no loop closure there): start again
            c["step_errors"] += 1
            self._need_init = True
        self.last_error = f"{type(e).__name__}: {e}"
        self._last_stamp = stamp
        self._take(parts, stamp)
        return None

    def warm_up(self) -> float:
        """For live callers, once before the first sample: run one reset + step + estimate on
        a copy of the observer, so that one-time costs (numba compilation or cache loading)
        are not paid on the first live sample.  No effect on this core's outputs.  Returns
        the seconds it took."""
        import copy
        t0 = time.perf_counter()
        try:
            o = copy.deepcopy(self.obs)
            q0 = np.asarray(o.full.mech.q_star, float)
            o.reset(0.0, q0)
            o.step(self.cfg.sample_dt, q0[o.angle_idx], np.zeros(len(o.curv_names)),
                   np.zeros(len(o.torque_names)))
            o.estimate()
        except Exception as e:  # noqa: BLE001 - a warm-up failure is not fatal
            self.last_error = f"warm-up: {type(e).__name__}: {e}"
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ predict to a time
    def predict_to(self, stamp_ns: int) -> dict | None:
        """The estimate predicted from the last fused event to ``stamp_ns`` with the held
        torques, the filter left as it was (robot_localization's ``predict_to_current_time``:
        a node publishing at a fixed rate calls this with its clock's time).  An output dict as
        :meth:`add` returns, ``reason`` "predicted" (``stamp_ns`` at or before the last event:
        that event's estimate, not predicted).  None before the first initialisation, or
        ``stamp_ns`` more than ``max_gap`` after the last event (nothing to extrapolate from).
        A prediction made ahead (:meth:`predict_ahead`) is undone first.  The filter state
        (x, P, time, torque low-pass, Jacobian memos) comes back exactly; the model's loop-closure
        warm start moved, so later outputs agree with a run without this call to the solver
        tolerance (~1e-10), not bit for bit."""
        if self._need_init or self._last_stamp is None:
            return None
        stamp = int(stamp_ns)
        dt_ns = stamp - self._last_stamp
        if dt_ns > self._max_gap_ns:
            return None
        t_start = time.perf_counter()
        o = self.obs
        self._undo_ahead()
        if dt_ns <= 0:
            est, stamp = o.estimate(), self._last_stamp
        else:
            snap, stale = self._save(), self.counters["torque_stale_predictions"]
            try:
                self._predict_to((stamp - self._t0_ns) * 1e-9, stamp)
                self._n_predict_to += 1       # not a filter prediction: out of `predictions`
                est = o.estimate()
            except Exception as e:  # noqa: BLE001 - the filter is restored, nothing published
                self.last_error = f"predict_to: {type(e).__name__}: {e}"
                est = None
            finally:
                self._load(snap)
                self.counters["torque_stale_predictions"] = stale
            if est is None:
                return None
        ms = 1e3 * (time.perf_counter() - t_start)
        return {"stamp_ns": stamp, "t": float(est["t"]), "initialized": False, "accepted": False,
                "reason": "predicted", "nis": math.nan, "innovation": self._last_innovation.copy(),
                "step_ms": ms, "correction_ms": ms, "estimate": est}

    # ------------------------------------------------------------------ predict ahead
    def predict_ahead(self) -> bool:
        """Optional, between samples: run the prediction to the next nominal stamp (last +
        ``sample_dt``) now, so that that sample only needs the correction: lower latency for a
        live caller, who calls this after publishing the outputs of :meth:`add`.  This is
        ``Observer.step`` split in two (same calls, same order: the torque low-pass,
        ``predict``, then ``update``), so the outputs are bit-for-bit those without it.
        A sample with another stamp (one was lost) first restores the filter state saved here
        and steps as usual; the model's internal warm starts (loop-closure Newton) then differ,
        so its outputs agree to the solver tolerance (~1e-10), not bit-for-bit.  The core's
        tests check both against ``step``.  Returns True if a prediction was made."""
        o = self.obs
        if (self._need_init or self._ahead is not None or self._last_stamp is None or not self._last_full
                or self._held is None or not hasattr(o, "time_update") or o.ekf.diverged):
            return False
        nxt = self._last_stamp + self._dt_ns
        t = (nxt - self._t0_ns) * 1e-9
        dt = t - o.t
        if not (0 < dt <= o.cfg.max_gap):
            return False
        t_start = time.perf_counter()
        snap = (o.ekf._x.copy(), o.ekf._P.copy(), o.t, getattr(o, "_tau_f", None))
        try:
            o.time_update(t, self._held)
        except Exception as e:  # noqa: BLE001 - leave it to the regular step on the sample
            self._restore(snap)
            self.last_error = f"{type(e).__name__}: {e}"
            return False
        self._ahead = (nxt, snap, 1e3 * (time.perf_counter() - t_start))
        self.counters["ahead_predictions"] += 1
        return True

    def _restore(self, snap) -> None:
        o = self.obs
        o.ekf._x, o.ekf._P, o.t = snap[0], snap[1], snap[2]
        if hasattr(o, "_tau_f"):
            o._tau_f = snap[3]

    # ------------------------------------------------------------------ status
    def _nis_window_append(self, nis: float) -> None:
        """Append to the convergence window, keeping its sum (exactly re-summed once per
        window length, so the running sum's rounding cannot drift)."""
        w = self._nis_win
        if len(w) == w.maxlen:
            self._nis_win_sum -= w[0]
        w.append(nis)
        self._nis_win_n += 1
        if self._nis_win_n % w.maxlen == 0:
            self._nis_win_sum = sum(w)
        else:
            self._nis_win_sum += nis

    @property
    def converged(self) -> bool:
        w = self._nis_win
        if len(w) < w.maxlen or self.obs.ekf.diverged:
            return False
        return self._nis_win_sum / len(w) < self.cfg.converged_nis_factor * self.obs.ny

    def counter_values(self) -> dict[str, int]:
        """Every counter of :data:`COUNTERS`, by name (cheap enough for every sample)."""
        c = dict(self.counters)
        acc, base, now = self._ekf_acc, self._ekf_base, self._ekf_now()
        e = {k: int(acc[k] + now[k] - base[k]) for k in _EKF_COUNTERS}
        c["updates"] = e["n_update"]
        c["predictions"] = e["n_predict"] - c["ahead_undone"] - (self._ahead is not None) - self._n_predict_to
        c["rejected_nan"] = e["n_rejected_nan"]
        c["rejected_gated"] = e["n_rejected_gated"]
        c["rejected_singular"] = e["n_rejected_singular"]
        c["cov_repaired"] = e["n_cov_repaired"]
        c["out_of_order"] = e["n_out_of_order"]
        c["resets"] = self.resets
        c["rejected_stale"] = c["late_parts"] + c["duplicate_parts"]
        c["incomplete_samples"] = c["incomplete_dropped"]
        return {k: c[k] for k in COUNTERS}

    def status_brief(self) -> dict:
        """The entries of :meth:`status` that an EstimatorStatus message carries (nis,
        nis_mean, every counter of :data:`COUNTERS`, diverged, filter_type): the same values,
        built cheaply enough for every sample."""
        return {"nis": self._last_nis,
                "nis_mean": self._nis_sum / self._nis_n if self._nis_n else math.nan,
                **self.counter_values(),
                "diverged": bool(self.obs.ekf.diverged), "filter_type": self.obs.filter_type}

    def status(self, timing: bool = True) -> dict:
        """Every counter of :data:`COUNTERS` (since the last reset), NIS, convergence, timing
        (``timing=False``: without the step-time statistics, cheap enough for every sample)."""
        w = self._nis_win
        if timing:
            sm = np.array(self._step_ms) if self._step_ms else np.array([math.nan])
            tm = {"step_ms": float(sm[-1]), "step_ms_median": float(np.median(sm)),
                  "step_ms_p99": float(np.percentile(sm, 99)), "step_ms_max": float(np.max(sm))}
        else:
            tm = {"step_ms": self._step_ms[-1] if self._step_ms else math.nan}
        return {
            **self.status_brief(),
            "pending": len(self._pending),
            "silent_streams": sorted(self._silent),
            "torques_stale": self._torques_stale(),
            "nis_window_mean": self._nis_win_sum / len(w) if w else math.nan,
            "converged": self.converged, "ever_converged": self.ever_converged,
            "initialized": not self._need_init,
            **tm, "last_stamp_ns": self._last_stamp, "last_error": self.last_error,
        }


def config_fields() -> dict[str, Any]:
    """Default value of every :class:`EstimatorConfig` field (for parameter declaration)."""
    return asdict(EstimatorConfig())
