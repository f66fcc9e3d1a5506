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

Fusion (issue #17): every part is an event at its own stamp, grouped and ordered by
:class:`~flexobs_core.estimation.streams.StreamFusion` (its module docstring has the rules).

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
``stamp_ns, t, initialized, accepted, reason, partial, nis, innovation, innovation_cov, step_ms,
correction_ms, estimate`` (``partial``: fused without a part that the streams sharing its stamp
usually carry, ``incomplete_dropped``; if the part comes later the sample is re-filtered and the
output of that re-filtering, ``refiltered`` True, supersedes it; ``innovation``: nu = y - g(z_k|k-1) of the last accepted update,
ny entries in the observer's ``y_names`` order, NaN for the rows that update did not carry,
zeros before the first; ``innovation_cov``: its covariance S = D P D^T + R, ny x ny, NaN in
the rows/columns not carried, all NaN before the first update; ``step_ms``: predict + update of the sample, wall clock; ``correction_ms``: the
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
from dataclasses import asdict

import numpy as np

from flexobs_core.estimation.config import COUNTERS, EstimatorConfig, make_core_observer
from flexobs_core.estimation.kalman import FilterDivergedError
from flexobs_core.estimation.observer import Observer
from flexobs_core.estimation.streams import StreamFusion

_STREAM_COUNTERS = ("parts_received", "parts_accepted", "samples_complete", "samples_estimated",
                    "incomplete_dropped", "events_fused", "partial_updates", "torque_events",
                    "refiltered_parts", "refiltered_events", "future_parts", "pending_overflow",
                    "stream_silences", "torque_stale_predictions", "clock_rejected_parts", "late_parts", "duplicate_parts", "nonfinite_parts",
                    "bad_size_parts", "bad_name_parts", "bad_kind_parts", "undecodable_parts",
                    "rejected_implausible", "rejected_torque", "initializations", "stale_resets",
                    "divergences", "step_errors", "time_jump_resets", "rejection_resets",
                    "ahead_predictions", "ahead_undone")
_EKF_COUNTERS = ("n_update", "n_predict", "n_rejected_nan", "n_rejected_gated", "n_rejected_singular",
                 "n_out_of_order", "n_cov_repaired")
# an initialisation from angles farther than this from q* [rad] is refused: the loop-closure
# warm start walks there from q* in 0.2 rad steps (<= 500 solves), and no glitch (1e308 rad)
# may start an unbounded walk
MAX_INIT_OFFSET = 100.0


class EstimatorCore(StreamFusion):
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
        self._last_innovation_cov = np.full((self.obs.ny, self.obs.ny), math.nan)
        self.ever_converged = False
        self._ekf_acc = dict.fromkeys(_EKF_COUNTERS, 0)
        self._n_predict_to = 0
        self._ekf_base = self._ekf_now()


    def _ekf_now(self) -> dict:
        e = self.obs.ekf
        d = {k: int(getattr(e, k, 0)) for k in _EKF_COUNTERS}
        d["n_out_of_order"] = int(self.obs.n_out_of_order)
        return d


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
        torque_timeout (or none yet) are stale: still held, Q per :meth:`_stale_sigma_T`."""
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
        o.Sigma_T = self._stale_sigma_T(stamp, hs)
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
            S = np.array(getattr(o.ekf, "S", None), float)   # (an observer without S: NaN)
            if S.shape != (y.shape[0], y.shape[0]):
                S = np.full((y.shape[0], y.shape[0]), math.nan)
            if y.shape[0] != o.ny:        # a subset: the rows not measured are NaN
                full_y = np.full(o.ny, math.nan)
                full_y[res["rows"]] = y
                y = full_y
                full_S = np.full((o.ny, o.ny), math.nan)
                full_S[np.ix_(res["rows"], res["rows"])] = S
                S = full_S
            self._last_innovation = y
            self._last_innovation_cov = S
            # the window's mean is compared with ny: a subset's NIS scaled to ny rows
            self._nis_window_append(nis if "rows" not in res else nis * o.ny / len(res["rows"]))
            self._nis_sum += nis
            self._nis_n += 1
            if self.converged:
                self.ever_converged = True
        if self._newest_estimated is None or stamp > self._newest_estimated:
            c["samples_estimated"] += 1      # a stamp re-fused (re-filtering) is counted once
            self._newest_estimated = stamp
        return {"stamp_ns": stamp, "t": float(est["t"]), "initialized": initialized,
                "accepted": accepted, "reason": str(res["reason"]),
                "nis": nis, "innovation": self._last_innovation.copy(),
                "innovation_cov": self._last_innovation_cov.copy(), "step_ms": step_ms,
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
                "reason": "predicted", "partial": False, "nis": math.nan,
                "innovation": self._last_innovation.copy(),
                "innovation_cov": self._last_innovation_cov.copy(),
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
