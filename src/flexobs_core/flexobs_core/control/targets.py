"""What the tracking controller (:mod:`.tracking`) aims at and damps with: the planned motion
(``target="planned"``, the default: feedforward learned on the model, the planned estimate),
the nominal target (``target="nominal"``: the model's noise-free flexible response to the rigid
feedforward), the modal damper on the first elastic mode, and the low-pass they share."""
from __future__ import annotations

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.trajectory import ReferenceMotion, tip_jacobian


def _observe(observer, k: int, s, held):
    """The observer on sample k of a run: initialised on the first (at rest, at the measured
    angles), then stepped with the torques held over the last interval; its estimate."""
    if k == 0:
        observer.reset(s.t, s.angles)
    else:
        observer.step(s.t, s.angles, s.curvatures, held)
    return observer.estimate()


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
