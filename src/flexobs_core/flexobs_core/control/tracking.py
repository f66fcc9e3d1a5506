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

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.trajectory import ReferenceMotion, tip_jacobian

_LISTS = {"pd_motion_scale": "n_q", "pd_scale": "n_q", "modal_weights": "n_q", "kp": "n_q", "kd": "n_q", "tau_max": "n_q", "d_el": 2, "d_cutoff_hz": "n_q"}
_SCALARS = ("pd_motion_ramp", "modal_highpass_hz", "pd_bandwidth_hz", "pd_damping_ratio", "plan_cutoff_hz", "k_comp", "comp_cutoff_hz", "qd_cutoff_hz", "vel_cutoff_hz", "vel_highpass_hz", "nominal_cutoff_hz",
            "modal_gain", "sample_dt")


def _observe(observer, k: int, s, held):
    """The observer on sample k of a run: initialised on the first (at rest, at the measured
    angles), then stepped with the torques held over the last interval; its estimate."""
    if k == 0:
        observer.reset(s.t, s.angles)
    else:
        observer.step(s.t, s.angles, s.curvatures, held)
    return observer.estimate()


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


class _LowPass:
    """First-order low-pass y' = (x - y) 2 pi fc, exact discretisation for the actual dt."""

    def __init__(self, cutoff_hz):
        self.fc, self.y = np.asarray(cutoff_hz, float), None   # scalar or one per channel

    def __call__(self, x, dt: float):
        x = np.asarray(x, float)
        if np.all(self.fc <= 0) or self.y is None or dt <= 0:
            self.y = x.copy()
            return self.y
        a = np.where(self.fc > 0, 1.0 - np.exp(-2 * np.pi * np.maximum(self.fc, 0) * min(dt, 0.1)), 1.0)
        self.y = self.y + a * (x - self.y)
        return self.y

    def reset(self):
        self.y = None


class ModalDamper:
    """Active damping of one elastic mode from the estimated reduced state (modal filter).

    At the estimated configuration the free modes of the estimator's reduced model (K~, M~)
    are computed; the mass-normalised shape phi of the chosen elastic mode gives its modal
    coordinate and rate, eta = phi^T M~ p and eta_dot = phi^T M~ p_dot (the rigid directions
    drop out: phi is M~-orthogonal to them), and its actuator participation b = phi^T F~.
    The torque  tau = -g W b^T / (b W b^T) eta_dot(t + latency)  is a modal force -g eta_dot
    on that mode (added damping ratio g / 2 omega) and none on the others' rates: no
    spillover into modes the estimate does not resolve; W = diag of the joints' rigid
    inertias shares the work so that light joints are not swung by it.  The latency (the command acts one or
    more samples after the estimate's stamp) is compensated by advancing the lightly damped
    oscillation: eta_dot(t + D) = eta_dot cos(w D) - w eta sin(w D).  The joint PD cannot
    do this job over the ROS loop: with 2-6 ms of latency its D term pumps the 125-160 Hz
    modes and, filtered enough to stay stable, it no longer damps the 13 Hz one.
    """

    def __init__(self, model, gain: float, mode: int = 1, weighted: bool = True, weights=None):
        self.model, self.gain, self.mode, self.weighted = model, float(gain), int(mode), weighted
        self.weights = None if weights is None else np.asarray(weights, float)
        self.r, self.n_q = model.r, model.n_q
        self._q = None

    #: the mode shape and the rigid projection are refreshed when q moved by more than this
    #: [rad] (they vary on the configuration's scale: 5 mrad changes the 13 Hz mode's
    #: frequency by ~1e-4 relative; refreshing every sample costs a third of the law's time)
    refresh_rad = 5e-3

    def _shape(self, q, qd):
        from scipy.linalg import eigh
        if self._q is not None and np.max(np.abs(q - self._q)) < self.refresh_rad:
            return self._cache
        M, _, K, F = self.model.matrices(q, np.zeros_like(q))
        w2, V = eigh(K, M)
        k = self.n_q + self.mode - 1          # the first n_q are the rigid (zero) modes
        phi = V[:, k]
        b = phi @ F
        # least-effort split weighted by each joint's rigid inertia: the heavy hubs do the work
        # (an even split puts most of it on motor 3, whose link is ~100 x lighter, and swings it)
        W = np.diag(M)[: self.n_q] if self.weighted else np.ones(self.n_q)
        if self.weights is not None:
            W = W * self.weights
        alloc = W * b / float(b @ (W * b))
        nq = self.n_q
        self._rigid = np.linalg.solve(M[:nq, :nq], M[:nq, :])
        self._q, self._cache = q.copy(), (phi @ M, float(np.sqrt(max(w2[k], 0.0))), alloc)
        return self._cache

    def rigid_coordinates(self, q, qd, p, p_dot):
        """Rigid-mode coordinates of the reduced state: q_r = M~_qq^-1 M~_q. p (and rates).

        The elastic modes are M~-orthogonal to the rigid directions, so q_r carries none of
        their motion: a PD on it cannot pump them whatever the latency (a PD on the ERLS q
        does: the hubs move with every mode)."""
        self._shape(np.asarray(q, float), np.asarray(qd, float))
        A = self._rigid
        return A @ p, A @ p_dot

    def modal_state(self, q, qd, p, p_dot):
        row, w, b = self._shape(np.asarray(q, float), np.asarray(qd, float))
        return float(row @ p), float(row @ p_dot), w, b

    def torque(self, q, qd, p, p_dot, ahead: float, planned=(0.0, 0.0)) -> np.ndarray:
        """``planned``: (eta, eta_dot) the motion itself should have (not damped)."""
        eta, eta_d, w, alloc = self.modal_state(q, qd, p, p_dot)
        eta, eta_d = eta - planned[0], eta_d - planned[1]
        eta_d = eta_d * np.cos(w * ahead) - w * eta * np.sin(w * ahead)
        return -self.gain * alloc * eta_d


def q_nom_lp(q_nom, lp):
    return lp(q_nom)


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
                 observer=None, modal: ModalDamper | None = None, estimate_bias: bool = True):
        from scipy.interpolate import CubicSpline
        from scipy.signal import butter, filtfilt

        from flexobs_core.simulation.plant import Plant
        plant = Plant(model, ref, sample_dt=sample_dt, h=h, noise=False, input_mode="reference")
        n = int(round((ref.duration + settle) / sample_dt)) + 1
        T, Q, QD, TIP, U, QE, QDE, OFF, ETA, ROFF = [], [], [], [], [], [], [], [], [], []
        held = None
        for k in range(n):
            if k:
                plant.advance()
            s = plant.measure()
            if observer is not None:
                e = _observe(observer, k, s, held)
                QE.append(e["q"])
                QDE.append(e["q_dot"])
                if modal is not None:   # what the estimate's modal filter sees along the plan
                    ETA.append(modal.modal_state(e["q"], e["q_dot"], e["p"], e["p_dot"])[:2])
                    ROFF.append(modal.rigid_coordinates(e["q"], e["q_dot"], e["p"], e["p_dot"])[0] - e["q"])
            T.append(s.t)
            Q.append(s.x[: model.n_q])
            QD.append(s.v[: model.n_q])
            Mk = model.matrices(s.x[: model.n_q], s.v[: model.n_q])[0]
            OFF.append(np.linalg.solve(Mk[: model.n_q, : model.n_q], Mk[: model.n_q, model.n_q:] @ s.x[model.n_q:]))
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
        use_bias = observer is not None and estimate_bias
        bias = np.array(QE) - q_nom if use_bias else np.zeros_like(q_nom)
        bias_d = np.array(QDE) - qd_nom if use_bias else np.zeros_like(q_nom)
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
        # the rigid-mode coordinates of the nominal response exceed its ERLS q by
        # M_qq^-1 M_qu u (the bending's share of the momentum): the target in those terms
        self.rigid_off = lp(np.array(ROFF) if ROFF else np.array(OFF))
        # the planned (slow) part of the damped mode's motion: the bending under the inertial
        # load is mostly that mode's shape; the damper acts on the rest (the vibration)
        self.eta_plan = lp(np.array(ETA)) if ETA else np.zeros((n, 2))
        self._seta = CubicSpline(t, self.eta_plan)
        self._soff = CubicSpline(t, self.rigid_off)
        self._soffd = self._soff.derivative()
        self._su = CubicSpline(t, u_f)
        self.t_end = float(t[-1])
        # feedforward of the correction: the rigid torques that move the joints by
        # dq = q_t - q_nom on top of the nominal response (the PD alone realises a 1-3 Hz
        # correction late); M~ of the rigid q rows at the nominal configuration
        dq = CubicSpline(t, self.q_target_true - q_nom_lp(q_nom, lp))
        dqd, dqdd = dq.derivative(), dq.derivative(2)
        nq = model.n_q
        tau_c = np.empty_like(q_nom)
        for k in range(n):
            Mk, Ck, _, Fk = model.matrices(q_nom[k], qd_nom[k])
            tau_c[k] = np.linalg.solve(Fk[:nq], Mk[:nq, :nq] @ dqdd(t[k]) + Ck[:nq, :nq] @ dqd(t[k]))
        self.tau_correction = tau_c
        self._stau = CubicSpline(t, tau_c)

    def q(self, t: float) -> np.ndarray:
        return self._sq(min(max(t, 0.0), self.t_end))

    def qd(self, t: float) -> np.ndarray:
        """Target rate in the estimate's terms: the target's rate + the estimator's rate bias."""
        tt = min(max(t, 0.0), self.t_end)
        rate = self._sqd_true(tt) if 0.0 <= t <= self.t_end else 0.0
        return rate + self._sbd(tt)

    def tip_elastic(self, t: float) -> np.ndarray:
        return self._su(min(max(t, 0.0), self.t_end))

    def eta(self, t: float) -> np.ndarray:
        """Planned (eta, eta_dot) of the damped mode (zero-phase low-passed: no ringing)."""
        return self._seta(min(max(t, 0.0), self.t_end))

    def torque_correction(self, t: float) -> np.ndarray:
        return self._stau(t) if 0.0 <= t <= self.t_end else np.zeros(self.q_nom.shape[1])

    def rigid_offset(self, t: float):
        tt = min(max(t, 0.0), self.t_end)
        return self._soff(tt), (self._soffd(tt) if 0.0 <= t <= self.t_end else np.zeros(self.rigid_off.shape[1]))


def _rigid_id(model: FullModel, q, qd, qdd) -> np.ndarray:
    """Rigid inverse dynamics: the motor torques F_q^-1 (M_qq q'' + C_qq q') of the ERLS
    coordinates (as ``ReferenceMotion``'s computed torques)."""
    nq = model.n_q
    M, C, _, F = model.matrices(q, qd)
    return np.linalg.solve(F[:nq], M[:nq, :nq] @ qdd + C[:nq, :nq] @ qd)


class PlannedMotion:
    """Model-based feedforward and the *planned estimate* (``target="planned"``, the default).

    Feedforward: the rigid computed torques of the semicircle, refined by iterative learning
    on the controller's own flexible model (offline, noise-free, at the plant's ZOH rate):

        tau_{i+1} = tau_i + ID(q_i + dq) - ID(q_i),   ID(q) = F_q^-1 (M_qq q'' + C_qq q')
        dq = LP(J_task(q_i)^-1 [path - tip_i; q_hold - q_i,hold])

    (LP: zero-phase Butterworth at ``cutoff_hz``, the learning filter: the correction stays
    below the first elastic mode, 13 Hz, where the mechanism moves as the rigid model says).
    ``iterations`` = 0 leaves the rigid computed torques (what the plant applies open loop).
    Two effects of flexibility are corrected this way: the joints' elastic lead during the
    motion, and the rigid velocity that the rigid torques leave at the end of the motion (the
    open loop drifts off the end point by ~0.1 mm per 0.3 s after a 1 s motion).

    Planned estimate: the same observer as the estimator, run on the noise-free measurements
    of the model's response to that feedforward.  The feedback compares the live estimate with
    *this*, not with the rigid reference: the estimator's own systematic error along the
    motion (the reduced model lags the full one by up to 2 mrad in the 1 s motion) is in both,
    so the loop does not act on it.  The feedback then only sees what the model did not
    predict (noise, mismatch, disturbances) and the first mode's vibration.
    """

    def __init__(self, model: FullModel, ref: ReferenceMotion, settle: float = 1.0, h: float = 1e-4,
                 sample_dt: float = 2e-3, iterations: int = 3, cutoff_hz: float = 5.0,
                 observer=None, modal: ModalDamper | None = None):
        from scipy.interpolate import CubicSpline
        from scipy.signal import butter, filtfilt

        from flexobs_core.simulation.plant import Plant
        nq = model.n_q
        self.dt = float(sample_dt)
        n = int(round((ref.duration + settle) / sample_dt)) + 1
        t = np.arange(n) * sample_dt
        path = np.array([ref.tip(x) for x in t])
        tau = np.array([ref.torque(x) if x < ref.duration else np.zeros(nq) for x in t])
        b, a = butter(2, cutoff_hz / (0.5 / sample_dt))
        pad = min(60, n - 1)
        self.history = []                     # model tip tracking RMS per iteration [m]
        self.errors = []                      # model tip error (tip - path) per iteration [m]
        for it in range(iterations + 1):
            last = it == iterations
            plant = Plant(model, ref, sample_dt=sample_dt, h=h, noise=False, input_mode="external")
            Q, QD, TIP = np.empty((n, nq)), np.empty((n, nq)), np.empty((n, 2))
            Z, ZD, ETA, MQQ = [], [], [], []
            held = None
            for k in range(n):
                if k:
                    plant.advance()
                s = plant.measure()
                Q[k], QD[k], TIP[k] = s.x[:nq], s.v[:nq], s.tip
                plant.command(tau[k])
                if last:
                    if observer is not None:
                        e = _observe(observer, k, s, held)
                        if modal is not None:
                            z, zd = modal.rigid_coordinates(e["q"], e["q_dot"], e["p"], e["p_dot"])
                            ETA.append(modal.modal_state(e["q"], e["q_dot"], e["p"], e["p_dot"])[:2])
                        else:
                            z, zd = e["q"], e["q_dot"]
                    else:
                        z, zd = s.x[:nq], s.v[:nq]
                    Z.append(z)
                    ZD.append(zd)
                    MQQ.append(model.matrices(Q[k], np.zeros(nq))[0][:nq, :nq])
                    held = plant.measure_torques()
            err = TIP - path
            self.history.append(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))))
            self.errors.append(err)
            if last:
                break
            dq = np.empty((n, nq))
            for k in range(n):
                _, J = tip_jacobian(model, Q[k])
                Jt = np.vstack([J, np.eye(nq)[ref.hold]])
                dq[k] = np.linalg.solve(Jt, np.r_[-err[k], ref.hold_value - Q[k, ref.hold]])
            # the mechanism is at rest before t = 0: filter with zeros before the start, and
            # take the filter's leak at t = 0 (value and rate) out smoothly over the first
            # 0.2 s so that the correction starts from rest
            n0 = int(round(0.5 / sample_dt))
            dqf = filtfilt(b, a, np.vstack([np.zeros((n0, nq)), dq]), axis=0, padlen=pad)[n0:]
            d0, v0 = dqf[0], (dqf[1] - dqf[0]) / sample_dt
            phi = np.clip(1.0 - t / 0.2, 0.0, 1.0)[:, None] ** 2
            dqf = (dqf - (d0 + t[:, None] * v0) * phi)
            sp = CubicSpline(t, dqf)
            dq, dqd, dqdd = sp(t), sp.derivative()(t), sp.derivative(2)(t)
            sq = CubicSpline(t, Q)
            qd, qdd = sq.derivative()(t), sq.derivative(2)(t)
            for k in range(n):   # exact rigid inverse-dynamics difference (not M dq'': the
                # configuration and Coriolis terms of the nominal motion matter as much)
                tau[k] = tau[k] + (_rigid_id(model, Q[k] + dq[k], qd[k] + dqd[k], qdd[k] + dqdd[k])
                                   - _rigid_id(model, Q[k], qd[k], qdd[k]))
        self.t, self.tau, self.q_nom, self.tip_nom = t, tau, Q, TIP
        self.z_plan, self.zd_plan = np.array(Z), np.array(ZD)
        # the planned part of the damped mode's motion is its slow, quasi-static bending under
        # the motion's inertial load (zero-phase low-passed); its ringing is what the damper removes
        self.eta_plan = filtfilt(b, a, np.array(ETA), axis=0, padlen=pad) if ETA else np.zeros((n, 2))
        self.m_qq = np.array(MQQ)
        self.t_end = float(t[-1])

    def index(self, t: float) -> int:
        """The sample whose ZOH interval starts at (or nearest to) t, clamped to the plan."""
        return int(min(max(round(t / self.dt), 0), len(self.t) - 1))

    def torque(self, t: float) -> np.ndarray:
        """Feedforward for the ZOH interval starting at t; zero after the plan."""
        return self.tau[self.index(t)] if t <= self.t_end + 0.5 * self.dt else np.zeros(self.tau.shape[1])

    def planned(self, t: float):
        """Planned estimate (rigid-mode coordinates and rates), modal state and M_qq at t."""
        k = self.index(t)
        zd = self.zd_plan[k] if t <= self.t_end + 0.5 * self.dt else np.zeros(self.zd_plan.shape[1])
        return self.z_plan[k], zd, self.eta_plan[k], self.m_qq[k]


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
