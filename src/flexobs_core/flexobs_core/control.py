"""Tracking controller on the estimate (issue 9): rigid computed-torque feedforward, joint PD
on the estimated ERLS coordinates, tip-deflection compensation and active damping of the
estimated tip elastic velocity.

    q_c   = q_d(t) + k_comp J_task(q_d)^-1 [-LP(u^_tip); 0]         (tip-deflection compensation)
    tau   = tau_ff(t) + Kp (q_c - q^) + Kd (q_d_dot - LP(q^_dot)) + s_el J_tip(q^)^T D_el LP(u^_tip_dot)

- ``tau_ff``: the semicircle's rigid computed torques (``ReferenceMotion.torque``), what the
  plant applies open loop.
- ``J_tip`` = d tip / d q (2 x n_q); ``J_task`` stacks it with the row of the held coordinate
  (q3: link 5 keeps its orientation), so ``J_task^-1 [du; 0]`` is the joint shift that moves the
  rigid tip by du without turning link 5.  With k_comp = 1 the *absolute* tip (rigid + elastic)
  follows the path; LP (``comp_cutoff_hz``) keeps only the quasi-static deflection (the
  vibration is the damping term's job: feeding it into the position loop is tip feedback
  through a flexible link, which is non-collocated).
- Elastic damping: the motors act at the hubs, the vibration is at the tip.  Far above the
  position loop's bandwidth (here ~1-3 Hz against a 13 Hz first mode) a hub behaves as an
  inertia, and the torque that *removes* energy from the first mode pushes the hub *with* the
  tip's elastic velocity (its reaction on the link then opposes the deflection rate):
  ``s_el = +1``.  ``s_el = -1`` (a Cartesian damper on the tip, J^T(-D v)) is right only for a
  stiff servo; at this mode/bandwidth ratio it pumps energy into the mode (it diverged).
- LP: first-order low-pass filters (``*_cutoff_hz``, 0 = off) on the noisy estimates before
  they reach the motors; the estimator's q^_dot and u^_tip_dot carry broadband noise from the
  Table 3 torque noise on its inputs.  The damping term also high-passes u^_tip_dot
  (``vel_highpass_hz``): during the motion the tip's elastic velocity is mostly the slow,
  quasi-static bending under the inertial load (1-3 Hz), which is the natural response, not
  vibration; damping it drags the tip off the path.  HP 5 Hz + LP 30 Hz pass the 13 Hz first
  mode with a net phase shift near zero.

Saturation per motor (``tau_max``); NaN in -> NaN out (no command, forward-command style).
ROS-free: the controller node (``flexobs_controller.controller_node``) only adapts topics.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .full_model import FullModel
from .trajectory import ReferenceMotion, tip_jacobian

_LISTS = {"kp": "n_q", "kd": "n_q", "tau_max": "n_q", "d_el": 2}
_SCALARS = ("k_comp", "comp_cutoff_hz", "qd_cutoff_hz", "vel_cutoff_hz", "vel_highpass_hz", "nominal_cutoff_hz")


@dataclass
class ControllerGains:
    kp: list = field(default_factory=lambda: [50.0, 50.0, 0.5])     # N m / rad
    kd: list = field(default_factory=lambda: [5.0, 5.0, 0.05])      # N m s / rad
    d_el: list = field(default_factory=lambda: [0.0, 0.0])          # N s / m on the tip elastic velocity
    damping_sign: float = 1.0                                        # s_el (see module docstring)
    k_comp: float = 0.0                                              # tip-deflection compensation, 0..1
    comp_cutoff_hz: float = 5.0                                      # LP of u^_tip for the compensation
    qd_cutoff_hz: float = 0.0                                        # LP of q^_dot in the D term, 0 = off
    vel_cutoff_hz: float = 30.0                                      # LP of u^_tip_dot in the damping term
    vel_highpass_hz: float = 5.0                                     # HP of u^_tip_dot: only the vibration
    tau_max: list = field(default_factory=lambda: [5.0, 5.0, 0.5])  # N m saturation
    feedforward: bool = True
    target: str = "rigid"                                            # "rigid" | "nominal" (see NominalTarget)
    nominal_h: float = 1e-4                                          # integration step of the nominal response [s]
    nominal_settle: float = 1.0                                      # nominal response simulated past the motion [s]
    nominal_cutoff_hz: float = 5.0                                   # LP of the nominal tip-error correction
    nominal_estimate: bool = True                                    # target in the estimate's terms (needs an observer)

    def validate(self, n_q: int) -> None:
        for name, n in _LISTS.items():
            n = n_q if n == "n_q" else n
            v = np.asarray(getattr(self, name), float)
            if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"gain '{name}' must be {n} finite values >= 0, got {getattr(self, name)!r}")
        if np.any(np.asarray(self.tau_max, float) <= 0):
            raise ValueError("gain 'tau_max' must be > 0")
        for name in _SCALARS:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"gain '{name}' must be a finite number >= 0, got {v!r}")
        if self.k_comp > 1.5:
            raise ValueError(f"gain 'k_comp' must be in [0, 1.5], got {self.k_comp!r}")
        if self.target not in ("rigid", "nominal"):
            raise ValueError(f"'target' must be 'rigid' or 'nominal', got {self.target!r}")
        if not (self.nominal_h > 0 and self.nominal_settle >= 0):
            raise ValueError("'nominal_h' must be > 0 and 'nominal_settle' >= 0")
        if self.damping_sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"'damping_sign' must be +1 or -1, got {self.damping_sign!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class _LowPass:
    """First-order low-pass y' = (x - y) 2 pi fc, exact discretisation for the actual dt."""

    def __init__(self, cutoff_hz: float):
        self.fc, self.y = float(cutoff_hz), None

    def __call__(self, x, dt: float):
        x = np.asarray(x, float)
        if self.fc <= 0 or self.y is None or dt <= 0:
            self.y = x.copy()
            return self.y
        a = 1.0 - np.exp(-2 * np.pi * self.fc * min(dt, 0.1))
        self.y = self.y + a * (x - self.y)
        return self.y

    def reset(self):
        self.y = None


class NominalTarget:
    """Joint target from the *nominal flexible response* to the feedforward (``target="nominal"``).

    The rigid computed torques move the flexible mechanism so that its joints lead and its
    links bend: the absolute tip follows the path well (the link inertia still moves as the
    rigid model says) while the ERLS q leave the rigid q_d(t) by milliradians.  A PD on
    q_d(t) fights that natural response and drags the tip by the elastic lag (millimetres
    at 1 s).  This target is instead the controller's own model (noise-free, open loop) under
    the same feedforward, corrected by its predicted tip error:

        q_t = LP(q_nom + J_task(q_nom)^-1 [path - tip_nom; 0])

    (LP: zero-phase Butterworth, ``nominal_cutoff_hz``, so the target carries the slow
    response and not the ringing of the modes).  Nominally the feedback is then silent and
    only rejects what the model does not predict (noise, mismatch, disturbances); after the
    motion it holds the corrected end configuration, which removes the open loop's final
    offset.  Built once per (model, motion) in ~10 s per simulated second at h = 0.1 ms.
    """

    def __init__(self, model: FullModel, ref: ReferenceMotion, settle: float = 1.0, h: float = 1e-4,
                 cutoff_hz: float = 5.0, sample_dt: float = 2e-3, hold: int | None = None,
                 observer=None):
        from scipy.interpolate import CubicSpline
        from scipy.signal import butter, filtfilt

        from .plant import Plant
        plant = Plant(model, ref, sample_dt=sample_dt, h=h, noise=False, input_mode="reference")
        n = int(round((ref.duration + settle) / sample_dt)) + 1
        T, Q, QD, TIP, U, QE, QDE = [], [], [], [], [], [], []
        held = None
        for k in range(n):
            if k:
                plant.advance()
            s = plant.measure()
            if observer is not None:
                if k == 0:
                    observer.reset(s.t, s.angles)
                else:
                    observer.step(s.t, s.angles, s.curvatures, held)
                e = observer.estimate()
                QE.append(e["q"])
                QDE.append(e["q_dot"])
            T.append(s.t)
            Q.append(s.x[: model.n_q])
            QD.append(s.v[: model.n_q])
            TIP.append(s.tip)
            U.append(s.tip_elastic)
            held = s.torques
        t, q_nom, qd_nom, tip_nom, u_nom = map(np.array, (T, Q, QD, TIP, U))
        hold = ref.hold if hold is None else hold
        path = np.array([ref.tip(x) for x in t])
        q_t = np.empty_like(q_nom)
        for k in range(n):
            _, J = tip_jacobian(model, q_nom[k])
            Jt = np.vstack([J, np.eye(model.n_q)[hold]])
            q_t[k] = q_nom[k] + np.linalg.solve(Jt, np.r_[path[k] - tip_nom[k], 0.0])
        # the estimator's own error along this motion (noise-free measurements): its
        # systematic part (reduced-model lag in the fast motion) is in the estimate the
        # controller will see, so the target is expressed in the estimate's terms
        bias = np.zeros_like(q_nom) if observer is None else np.array(QE) - q_nom
        bias_d = np.zeros_like(q_nom) if observer is None else np.array(QDE) - qd_nom
        self.bias = bias
        b, a = butter(2, cutoff_hz / (0.5 / sample_dt)) if cutoff_hz > 0 else (None, None)
        pad = min(60, n - 1)

        def lp(x):
            return x if b is None else filtfilt(b, a, x, axis=0, padlen=pad)
        q_t = lp(q_t)
        u_f = lp(u_nom)
        self.q_target_true = q_t
        q_t = q_t + lp(bias)
        self.t, self.q_nom, self.tip_nom, self.u_nom = t, q_nom, tip_nom, u_nom
        self.q_target = q_t
        self._sq = CubicSpline(t, q_t)
        self._sqd_true = CubicSpline(t, self.q_target_true).derivative()
        self._sbd = CubicSpline(t, lp(bias_d))
        self._su = CubicSpline(t, u_f)
        self.t_end = float(t[-1])

    def q(self, t: float) -> np.ndarray:
        return self._sq(min(max(t, 0.0), self.t_end))

    def qd(self, t: float) -> np.ndarray:
        """Target rate in the estimate's terms: the target's rate + the estimator's rate bias."""
        tt = min(max(t, 0.0), self.t_end)
        rate = self._sqd_true(tt) if 0.0 <= t <= self.t_end else 0.0
        return rate + self._sbd(tt)

    def tip_elastic(self, t: float) -> np.ndarray:
        return self._su(min(max(t, 0.0), self.t_end))


class TrackingController:
    """tau(t, estimate) for the semicircle reference (see module docstring).  Stateful (its
    low-pass filters); ``reset()`` before a new run or after a gap in the estimates."""

    def __init__(self, model: FullModel, ref: ReferenceMotion, gains: ControllerGains | None = None,
                 observer=None):
        """``observer``: an observer configured as the estimator that feeds this controller
        (``target="nominal"`` with ``nominal_estimate``: run once along the nominal response)."""
        self.model, self.ref = model, ref
        self.gains = gains or ControllerGains()
        self.gains.validate(model.n_q)
        g = self.gains
        self.kp, self.kd = np.asarray(g.kp, float), np.asarray(g.kd, float)
        self.d_el, self.tau_max = np.asarray(g.d_el, float), np.asarray(g.tau_max, float)
        self.n_saturated = 0
        self.hold = ref.hold
        self.nominal = None
        if g.target == "nominal":
            self.nominal = NominalTarget(model, ref, settle=g.nominal_settle, h=g.nominal_h,
                                         cutoff_hz=g.nominal_cutoff_hz,
                                         observer=observer if g.nominal_estimate else None)
        self.reset()

    def reset(self) -> None:
        g = self.gains
        self._lp_u, self._lp_qd, self._lp_v = (_LowPass(g.comp_cutoff_hz), _LowPass(g.qd_cutoff_hz),
                                               _LowPass(g.vel_cutoff_hz))
        self._hp_v = _LowPass(g.vel_highpass_hz)   # its output is subtracted: a high-pass
        self._t = None

    def target(self, t: float, u_tip_filtered=None) -> tuple[np.ndarray, np.ndarray]:
        """Joint target q_c(t) and its rate: the rigid reference (or the nominal response),
        shifted so the absolute tip follows the path given the (low-passed) estimated
        deflection; with the nominal target only the deflection the model did not predict."""
        if self.nominal is not None:
            qc, qcd = self.nominal.q(t), self.nominal.qd(t)
        else:
            qc, qcd = self.ref.q(t), self.ref.qd(t)
        if self.gains.k_comp > 0 and u_tip_filtered is not None:
            du = np.asarray(u_tip_filtered, float)
            if self.nominal is not None:
                du = du - self.nominal.tip_elastic(t)
            _, J = tip_jacobian(self.model, qc)
            Jt = np.vstack([J, np.eye(self.model.n_q)[self.hold]])
            qc = qc + np.linalg.solve(Jt, np.r_[-self.gains.k_comp * du, 0.0])
        return qc, qcd

    def torque(self, t: float, q, q_dot, tip_elastic_velocity, tip_elastic=None) -> np.ndarray:
        n = self.model.n_q
        q, qd = np.asarray(q, float), np.asarray(q_dot, float)
        v_el = np.asarray(tip_elastic_velocity, float)
        u_el = np.zeros(2) if tip_elastic is None else np.asarray(tip_elastic, float)
        if not (q.shape == (n,) and qd.shape == (n,) and v_el.shape == (2,) and u_el.shape == (2,)
                and np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(v_el))
                and np.all(np.isfinite(u_el)) and np.isfinite(t)):
            return np.full(n, np.nan)  # no command (forward-command convention)
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        g = self.gains
        u_f = self._lp_u(u_el, dt)
        qd_f = self._lp_qd(qd, dt)
        v_f = self._lp_v(v_el, dt)
        if g.vel_highpass_hz > 0:
            v_f = v_f - self._hp_v(v_f, dt)
        tau = self.ref.torque(t) if g.feedforward else np.zeros(n)
        q_c, qd_c = self.target(t, u_f if tip_elastic is not None else None)
        tau = tau + self.kp * (q_c - q) + self.kd * (qd_c - qd_f)
        if np.any(self.d_el > 0):
            _, J = tip_jacobian(self.model, q)
            tau = tau + g.damping_sign * (J.T @ (self.d_el * v_f))
        sat = np.abs(tau) > self.tau_max
        self.n_saturated += int(np.any(sat))
        return np.clip(tau, -self.tau_max, self.tau_max)


def closed_loop_run(controller: TrackingController | None, observer, truth: FullModel, duration: float,
                    settle: float = 1.0, seed: int = 0, closed: bool = True,
                    ref: ReferenceMotion | None = None, delay: int = 0) -> dict:
    """Plant + observer (+ controller) at the sample rate; open loop if closed=False.

    Each sample: measure, observer update (with the torques measured over the last interval),
    controller on the new estimate, command held over the next interval (one sample of
    latency); ``delay`` more samples of it model the ROS loop (the plant node latches the
    newest command when it publishes a sample, i.e. the one computed from the previous
    sample's estimate: ``delay=1``).  Metrics over [0, duration + settle]:
    ``tip_tracking_rms_m`` (|tip - path| RMS, truth) and ``tip_residual_vibration_rms_m``
    (tip elastic displacement RMS, mean removed, over the last second).
    """
    from .plant import Plant
    ref = ref if ref is not None else controller.ref
    plant = Plant(truth, ref, sample_dt=observer.cfg.dt, seed=seed,
                  input_mode="external" if closed else "reference")
    if controller is not None:
        controller.reset()
    n = int(round((duration + settle) / plant.sample_dt)) + 1
    s = plant.measure()
    observer.reset(s.t, s.angles)
    held = s.torques
    keys = ("t", "tip", "tip_ref", "tip_elastic", "tip_elastic_est", "q", "q_est", "tau")
    H = {k: [] for k in keys}
    pending: list = []
    for k in range(n):
        if k > 0:
            plant.advance()
            s = plant.measure()
            observer.step(s.t, s.angles, s.curvatures, held)
        e = observer.estimate()
        if closed:
            pending.append(controller.torque(s.t, e["q"], e["q_dot"], e["tip_elastic_velocity"], e["tip_elastic"]))
            plant.command(pending.pop(0) if len(pending) > delay else np.full(truth.n_q, np.nan))
            held = plant.measure().torques
        else:
            held = s.torques
        for key, val in zip(keys, (s.t, s.tip, ref.tip(s.t), s.tip_elastic, e["tip_elastic"], s.x[:truth.n_q],
                                   e["q"], plant._torque(s.t)), strict=True):
            H[key].append(val)
    out = {k: np.array(v) for k, v in H.items()}
    out.update(tracking_metrics(out["t"], out["tip"], out["tip_ref"], out["tip_elastic"]))
    return out


def tracking_metrics(t, tip, tip_ref, tip_elastic, window: float = 1.0) -> dict:
    """Tip tracking RMS over the run and the residual vibration over its last ``window`` s."""
    t, tip, tip_ref, el = (np.asarray(a, float) for a in (t, tip, tip_ref, tip_elastic))
    last = t >= t[-1] - window - 1e-9
    err = np.linalg.norm(tip - tip_ref, axis=1)
    r = el[last]
    return {"tip_tracking_rms_m": float(np.sqrt(np.mean(err**2))),
            "tip_tracking_max_m": float(np.max(err)),
            "tip_residual_vibration_rms_m": float(np.sqrt(np.mean(np.sum((r - r.mean(0)) ** 2, axis=1)))),
            "tip_residual_elastic_rms_m": float(np.sqrt(np.mean(np.sum(r**2, axis=1))))}
