"""Tracking controller on the estimate (issue 9), built to run over a ROS loop (2-6 ms of
latency between a sample and the command that answers it).

    tau = tau_ff(t+D) + tau_corr(t+D)                                (feedforward, model-based)
        + Kp (q_t(t+D) - q_r) + Kd (q_t_dot(t+D) - q_r_dot)          (PD on rigid-mode coords)
        - g W b^T / (b W b^T) (eta_dot - eta_dot_plan)(t+D)          (modal damping, mode 1)
        [+ k_comp deflection shift of q_t, + s_el J_tip^T D_el BP(u^_tip_dot): off by default]

- ``tau_ff``: the rigid computed torques of the semicircle (what the plant applies open loop);
  D: the latency (``ahead``), the law is evaluated for the sample its command will act on,
  the estimate extrapolated (at 1 m/s of tip speed an uncompensated 2 ms is 2 mm of lag).
- Target: the default is ``target="planned"`` (:class:`PlannedMotion`: ``tau_ff`` learned on
  the model, PD on the deviation from the planned estimate; docs/controllers.md).  The
  alternative ``target="nominal"`` (:class:`NominalTarget`): under ``tau_ff`` the flexible
  mechanism's joints lead the rigid reference by milliradians while the links bend, and the
  absolute tip stays close to the path; a PD on the rigid q_d(t) fights that and drags the tip
  by the elastic lag (1-2 mm at 1 s).  The target is the model's own noise-free response,
  shifted by its predicted tip error (``tau_corr`` feeds that shift forward).
- PD on the *rigid-mode coordinates* of the estimated reduced state, q_r = M~_qq^-1 M~_q. p
  (``rigid_filter``): no elastic mode appears in them, so the PD cannot pump one through the
  latency.  A PD on the ERLS q does: with 2 ms of delay its D term destabilises the
  125-160 Hz modes (the hub moves with them; kd 1 N m s/rad is enough), with 4-6 ms its P
  term the 43 Hz one, and low-passed enough to be stable it no longer damps the 13 Hz mode.
- Active damping (:class:`ModalDamper`): modal filter of the estimated reduced state on the
  first elastic mode (13.2 Hz), modal force -g (eta_dot - planned), phase-advanced by the
  latency; heavy joints do the work (W = their rigid inertias).  g = 15 adds a damping ratio of
  ~0.09 (linear analysis: 0.14-0.16 at delay 1-3 samples with the PD).
- Tip damping through J_tip^T (``d_el``) is kept as an option but off: the tip velocity is
  non-collocated with the hubs; at useful gains (>= 20 N s/m) it destabilises the 40-140 Hz
  modes with either sign, and high-passed (``vel_highpass_hz``: the 1-3 Hz bending during the
  motion is not vibration) at low gains it did nothing measurable.

Saturation per motor (``tau_max``); NaN in -> NaN out (no command, forward-command style).
ROS-free: the controller node (``flexobs_controller.controller_node``) only adapts topics.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from flexobs_core.control.targets import ModalDamper, NominalTarget, PlannedMotion, _LowPass
from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.trajectory import ReferenceMotion, tip_jacobian

_LISTS = {"pd_motion_scale": "n_q", "pd_scale": "n_q", "modal_weights": "n_q", "kp": "n_q", "kd": "n_q", "tau_max": "n_q", "d_el": 2, "d_cutoff_hz": "n_q"}
_SCALARS = ("pd_motion_ramp", "modal_highpass_hz", "pd_bandwidth_hz", "pd_damping_ratio", "plan_cutoff_hz", "k_comp", "comp_cutoff_hz", "qd_cutoff_hz", "vel_cutoff_hz", "vel_highpass_hz", "nominal_cutoff_hz",
            "modal_gain", "sample_dt")


@dataclass
class ControllerGains:
    kp: list = field(default_factory=lambda: [20.0, 20.0, 0.5])    # N m / rad
    kd: list = field(default_factory=lambda: [2.0, 2.0, 0.05])     # N m s / rad
    d_el: list = field(default_factory=lambda: [0.0, 0.0])          # N s / m on the tip elastic velocity
    damping_sign: float = 1.0                                        # s_el (see module docstring)
    k_comp: float = 0.0                                              # tip-deflection compensation, 0..1
    comp_cutoff_hz: float = 5.0                                      # LP of u^_tip for the compensation
    qd_cutoff_hz: float = 0.0                                        # LP of q^_dot in the D term, 0 = off
    vel_cutoff_hz: float = 30.0                                      # LP of u^_tip_dot in the damping term
    vel_highpass_hz: float = 5.0                                     # HP of u^_tip_dot: only the vibration
    d_cutoff_hz: list = field(default_factory=lambda: [0.0, 0.0, 0.0])   # 2 x first-order LP of each D torque, 0 = off
    modal_gain: float = 15.0                                         # modal damping g [1/s] (adds zeta = g / 2 w)
    modal_mode: int = 1                                              # which elastic mode (1 = the lowest)
    modal_weights: list = field(default_factory=lambda: [1.0, 1.0, 0.0])  # per motor: share of the modal
    #                                                                  damping x its rigid inertia (0 = none)
    rigid_filter: bool = True                                        # PD on the rigid-mode coordinates of p
    nominal_ff: bool = True                                          # feedforward of the nominal target's correction
    sample_dt: float = 2e-3                                          # command hold (ZOH) period [s]
    tau_max: list = field(default_factory=lambda: [5.0, 5.0, 0.5])  # N m saturation
    feedforward: bool = True
    target: str = "planned"                                          # "planned" | "rigid" | "nominal"
    pd_bandwidth_hz: float = 1.0                                     # planned: PD = M_qq (w^2 e + 2 zeta w e_dot)
    pd_scale: list = field(default_factory=lambda: [1.0, 1.0, 1.0])   # planned: per-joint bandwidth factor
    pd_motion_scale: list = field(default_factory=lambda: [2.0, 2.0, 0.0])  # planned: per-joint factor on the
    #                                                                  bandwidth during the motion (ramped to 1 over pd_motion_ramp after it)
    pd_motion_ramp: float = 0.1                                      # planned: [s]
    pd_damping_ratio: float = 0.7                                    # planned: zeta of the PD
    plan_iterations: int = 2                                         # planned: learning iterations on the model
    plan_cutoff_hz: float = 5.0                                      # planned: learning filter (zero phase)
    modal_highpass_hz: float = 3.0                                   # planned: HP of the damped mode's deviation
    nominal_h: float = 1e-4                                          # integration step of the nominal response [s]
    nominal_settle: float = 1.0                                      # nominal response simulated past the motion [s]
    nominal_cutoff_hz: float = 5.0                                   # LP of the nominal tip-error correction
    nominal_estimate: bool = False                                   # add the estimator's own bias along the plan

    def validate(self, n_q: int) -> None:
        for name, n in _LISTS.items():
            n = n_q if n == "n_q" else n
            v = np.asarray(getattr(self, name), float)
            if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"gain '{name}' must be {n} finite values >= 0, got {getattr(self, name)!r}")
        if np.any(np.asarray(self.tau_max, float) <= 0):
            raise ValueError("gain 'tau_max' must be > 0")
        if not np.any(np.asarray(self.modal_weights, float) > 0):
            raise ValueError("gain 'modal_weights' needs at least one value > 0")
        for name in _SCALARS:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"gain '{name}' must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.modal_mode, int) and self.modal_mode >= 1):
            raise ValueError(f"'modal_mode' must be an integer >= 1, got {self.modal_mode!r}")
        if self.sample_dt <= 0:
            raise ValueError("'sample_dt' must be > 0")
        if self.k_comp > 1.5:
            raise ValueError(f"gain 'k_comp' must be in [0, 1.5], got {self.k_comp!r}")
        if self.target not in ("planned", "rigid", "nominal"):
            raise ValueError(f"'target' must be 'planned', 'rigid' or 'nominal', got {self.target!r}")
        if not (isinstance(self.plan_iterations, int) and 0 <= self.plan_iterations <= 20):
            raise ValueError(f"'plan_iterations' must be an integer in 0..20, got {self.plan_iterations!r}")
        if not (0 < self.plan_cutoff_hz < 0.5 / self.sample_dt):
            raise ValueError(f"'plan_cutoff_hz' must be in (0, Nyquist), got {self.plan_cutoff_hz!r}")
        if not (self.nominal_h > 0 and self.nominal_settle >= 0):
            raise ValueError("'nominal_h' must be > 0 and 'nominal_settle' >= 0")
        if self.damping_sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"'damping_sign' must be +1 or -1, got {self.damping_sign!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class TrackingController:
    """tau(t, estimate) for the semicircle reference (see module docstring).  Stateful (its
    low-pass filters); ``reset()`` before a new run or after a gap in the estimates."""

    def __init__(self, model: FullModel, ref: ReferenceMotion, gains: ControllerGains | None = None,
                 observer=None, modal_model=None):
        """``observer``: an observer configured as the estimator that feeds this controller
        (``target="nominal"`` with ``nominal_estimate``: run once along the nominal response).
        ``modal_model``: the estimator's reduced model (its p coordinates), for modal damping."""
        self.model, self.ref = model, ref
        self.gains = gains or ControllerGains()
        self.gains.validate(model.n_q)
        g = self.gains
        self.kp, self.kd = np.asarray(g.kp, float), np.asarray(g.kd, float)
        self.d_el, self.tau_max = np.asarray(g.d_el, float), np.asarray(g.tau_max, float)
        self.n_saturated = 0
        self.hold = ref.hold
        self.modal = (ModalDamper(modal_model, g.modal_gain, g.modal_mode, weights=g.modal_weights)
                      if modal_model is not None else None)
        self.nominal = self.plan = None
        if g.target == "planned":
            self.plan = PlannedMotion(model, ref, settle=g.nominal_settle, h=g.nominal_h, sample_dt=g.sample_dt,
                                      iterations=g.plan_iterations, cutoff_hz=g.plan_cutoff_hz,
                                      observer=observer, modal=self.modal if observer is not None else None)
        elif g.target == "nominal":
            self.nominal = NominalTarget(model, ref, settle=g.nominal_settle, h=g.nominal_h,
                                         cutoff_hz=g.nominal_cutoff_hz, observer=observer,
                                         modal=self.modal if observer is not None else None,
                                         estimate_bias=g.nominal_estimate)
        self.reset()

    def reset(self) -> None:
        g = self.gains
        self._lp_u, self._lp_qd, self._lp_v = (_LowPass(g.comp_cutoff_hz), _LowPass(g.qd_cutoff_hz),
                                               _LowPass(g.vel_cutoff_hz))
        self._hp_v = _LowPass(g.vel_highpass_hz)   # its output is subtracted: a high-pass
        self._hp_m = _LowPass(g.modal_highpass_hz)
        self._d_f = np.asarray(g.d_cutoff_hz, float) > 0
        self._lp_d1, self._lp_d2 = _LowPass(g.d_cutoff_hz), _LowPass(g.d_cutoff_hz)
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

    def torque(self, t: float, q, q_dot, tip_elastic_velocity, tip_elastic=None, p=None, p_dot=None,
               ahead: float = 0.0) -> np.ndarray:
        """Command for the estimate of time ``t``, to be applied from ``t + ahead`` for one
        sample (``ahead``: the loop's latency; 0 offline).  ``p``, ``p_dot``: the estimator's
        reduced state (modal damping; ignored if None or without ``modal_model``)."""
        n = self.model.n_q
        q, qd = np.asarray(q, float), np.asarray(q_dot, float)
        v_el = np.asarray(tip_elastic_velocity, float)
        u_el = np.zeros(2) if tip_elastic is None else np.asarray(tip_elastic, float)
        if not (q.shape == (n,) and qd.shape == (n,) and v_el.shape == (2,) and u_el.shape == (2,)
                and np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(v_el))
                and np.all(np.isfinite(u_el)) and np.isfinite(t) and np.isfinite(ahead) and ahead >= 0):
            return np.full(n, np.nan)  # no command (forward-command convention)
        modal = None
        if (self.modal is not None and (self.gains.modal_gain > 0 or self.gains.rigid_filter)
                and p is not None and p_dot is not None):
            p, p_dot = np.asarray(p, float), np.asarray(p_dot, float)
            if not (p.shape == (self.modal.r,) and p_dot.shape == p.shape
                    and np.all(np.isfinite(p)) and np.all(np.isfinite(p_dot))):
                return np.full(n, np.nan)
            modal = (p, p_dot)
        g = self.gains
        if self.plan is not None:
            return self._planned_torque(t, q, qd, modal, ahead)
        # act for the time the command will hold: trajectory at t + ahead, state extrapolated
        ta = t + ahead
        q = q + ahead * qd
        u_el = u_el + ahead * v_el
        dt = 0.0 if self._t is None else ta - self._t
        self._t = ta
        u_f = self._lp_u(u_el, dt)
        qd_f = self._lp_qd(qd, dt)
        v_f = self._lp_v(v_el, dt)
        if g.vel_highpass_hz > 0:
            v_f = v_f - self._hp_v(v_f, dt)
        tau = self.ref.torque(ta) if g.feedforward else np.zeros(n)
        if g.feedforward and g.nominal_ff and self.nominal is not None:
            tau = tau + self.nominal.torque_correction(ta)
        q_c, qd_c = self.target(ta, u_f if tip_elastic is not None else None)
        q_fb = q
        if modal is not None and g.rigid_filter:
            q_r, qd_r = self.modal.rigid_coordinates(modal[0][:n], modal[1][:n], *modal)
            q_fb, qd_f = q_r + ahead * qd_r, qd_r
            if self.nominal is not None:
                off, off_d = self.nominal.rigid_offset(ta)
                q_c, qd_c = q_c + off, qd_c + off_d
        fd = self.kd * (qd_c - qd_f)
        if self._d_f.any():
            fd = np.where(self._d_f, self._lp_d2(self._lp_d1(fd, dt), dt), fd)
        tau = tau + self.kp * (q_c - q_fb) + fd
        if np.any(self.d_el > 0):
            _, J = tip_jacobian(self.model, q)
            tau = tau + g.damping_sign * (J.T @ (self.d_el * v_f))
        if modal is not None and g.modal_gain > 0:
            plan = self.nominal.eta(ta) if self.nominal is not None else (0.0, 0.0)
            tau = tau + self.modal.torque(q, qd, *modal, ahead + 0.5 * g.sample_dt, plan)
        sat = np.abs(tau) > self.tau_max
        self.n_saturated += int(np.any(sat))
        return np.clip(tau, -self.tau_max, self.tau_max)


    def _motion_factor(self, t: float) -> np.ndarray:
        """Per-joint PD bandwidth factor: ``pd_motion_scale`` during the motion, raised-cosine
        ramp to 1 over ``pd_motion_ramp`` after it."""
        g = self.gains
        m = np.asarray(g.pd_motion_scale, float)
        x = (t - self.ref.duration) / g.pd_motion_ramp if g.pd_motion_ramp > 0 else float(t >= self.ref.duration)
        a = 0.5 - 0.5 * np.cos(np.pi * min(max(x, 0.0), 1.0))
        return m + a * (1.0 - m)

    def _planned_torque(self, t, q, qd, modal, ahead):
        """target="planned": feedforward of the plan for the interval the command will hold
        (t + ahead), PD on the deviation of the estimate from the planned estimate at the
        estimate's own time t (the PD's bandwidth, ~1 Hz, makes the latency's phase lag
        negligible: 2 pi f D = 0.7 deg at 1 ms), modal damping phase-advanced by the latency."""
        g, plan = self.gains, self.plan
        ta = t + ahead
        tau = plan.torque(ta) if g.feedforward else np.zeros(self.model.n_q)
        z_p, zd_p, _, m_qq = plan.planned(t)
        if modal is not None:
            z, zd = self.modal.rigid_coordinates(modal[0][: self.model.n_q], modal[1][: self.model.n_q], *modal)
        else:
            z, zd = q, qd
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        w = 2 * np.pi * np.asarray(g.pd_bandwidth_hz, float) * np.asarray(g.pd_scale, float)
        w = w * self._motion_factor(t)
        ed = zd_p - zd
        if self._d_f.any():
            ed = np.where(self._d_f, self._lp_d2(self._lp_d1(ed, dt), dt), ed)
        # K = W M W, D = 2 zeta W M W / w (W = diag w): per-joint bandwidth, symmetric
        wm = w[:, None] * m_qq
        tau = tau + wm @ (w * (z_p - z)) + 2 * g.pd_damping_ratio * (wm @ ed)
        if modal is not None and g.modal_gain > 0:
            # deviation of the mode from its planned slow bending, high-passed: only the
            # vibration band is damped (a low-frequency modal force pushes the rigid motion:
            # with 3 collocated motors every torque does), phase-advanced by the latency
            eta, eta_d, w_m, alloc = self.modal.modal_state(q + ahead * qd, qd, *modal)
            eta_p = plan.planned(t)[2]
            x = np.array([eta - eta_p[0], eta_d - eta_p[1]])
            if g.modal_highpass_hz > 0:
                x = x - self._hp_m(x, dt)
            a_ = ahead + 0.5 * g.sample_dt
            rate = x[1] * np.cos(w_m * a_) - w_m * x[0] * np.sin(w_m * a_)
            tau = tau - g.modal_gain * alloc * rate
        sat = np.abs(tau) > self.tau_max
        self.n_saturated += int(np.any(sat))
        return np.clip(tau, -self.tau_max, self.tau_max)


def closed_loop_run(controller: TrackingController | None, observer, truth: FullModel, duration: float,
                    settle: float = 1.0, seed: int = 0, closed: bool = True,
                    ref: ReferenceMotion | None = None, delay: int = 0,
                    compensate_delay: bool = True, noise: bool = True,
                    torque_input: str = "measured") -> dict:
    """Plant + observer (+ controller) at the sample rate; open loop if closed=False.

    Each sample: measure, observer update (with the torques over the last interval: measured,
    or with ``torque_input="applied"`` the torque the plant applied, i.e. the command, exact;
    configure the observer to match, ``EstimatorConfig.torque_input``),
    controller on the new estimate, command held over the next interval (one sample of
    latency); ``delay`` more samples of it model the ROS loop (the plant node latches the
    newest command when it publishes a sample, i.e. the one computed from the previous
    sample's estimate: ``delay=1``, more when the loop takes longer than a sample).  With
    ``compensate_delay`` the law is evaluated for the time its command will act: trajectory
    time + delay, estimate extrapolated linearly (the controller node does the same from its
    clock): at 1 m/s of tip speed an uncompensated 2 ms is 2 mm of lag.
    Metrics over [0, duration + settle]:
    ``tip_tracking_rms_m`` (|tip - path| RMS, truth) and ``tip_residual_vibration_rms_m``
    (tip elastic displacement RMS, mean removed, over the last second).
    """
    from flexobs_core.simulation.plant import Plant
    if torque_input not in ("measured", "applied"):
        raise ValueError(f"torque_input must be 'measured' or 'applied', got {torque_input!r}")
    ref = ref if ref is not None else controller.ref
    plant = Plant(truth, ref, sample_dt=observer.cfg.dt, seed=seed, noise=noise,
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
            # the command is applied ``delay`` samples later: evaluate the law for then
            ahead = delay * plant.sample_dt if compensate_delay else 0.0
            pending.append(controller.torque(s.t, e["q"], e["q_dot"], e["tip_elastic_velocity"], e["tip_elastic"],
                                             e["p"], e["p_dot"], ahead=ahead))
            plant.command(pending.pop(0) if len(pending) > delay else np.full(truth.n_q, np.nan))
        # measured: = s.torques in open loop (same noise draw); applied: the command itself
        held = plant.applied_torques() if torque_input == "applied" else plant.measure_torques()
        for key, val in zip(keys, (s.t, s.tip, ref.tip(s.t), s.tip_elastic, e["tip_elastic"], s.x[:truth.n_q],
                                   e["q"], plant._torque(plant.t)), strict=True):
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
