"""The observer system: reduced-order (or full-order) model + multirate EKF (paper sec. 3, 4.2).

State z = [p; p_dot] (2r).  Input: the *measured* torques, held over each measurement
interval.  Measurements y = [angles; curvatures] (eq. 20):  g(z) = [q; C_kappa(q) H_u(q) p],
nonlinear in z through the configuration-dependent H (eq. 8/10).

Prediction over an interval dt (eq. 11-12), two discretisations of eq. 9:
- ``"rk4"``: the paper's, classic RK4 at h = 0.1 ms (``n_substeps`` per interval) on the
  frozen-coefficient form of eq. 9 (M~, C~, K~, F~ evaluated at the interval start: they vary
  on the rigid-motion time scale, and freezing them over 2 ms makes each substep a 2r x 2r
  matrix product).  Stable only if omega_max h <= 2.78.
- ``"ll"``: local linearisation z+ = z + phi1(A dt) dt f(z) with A = df/dz (exact for linear
  systems, A-stable): needed for the full-order baseline whose modes reach tens of kHz.
A = df/dz (eq. 12): exact in p, p_dot for the frozen matrices and in q_dot (C~ is linear in
q_dot); the q columns (the slow configuration dependence) by forward differences, refreshed
every ``jacobian_refresh`` intervals (see Observer.jacobian).

Backends: ``"numba"`` runs the rk4 interval of a numba ReducedModel as two compiled kernels
(observer_kernels.py: the same equations, ~3x cheaper per interval: bench/bench_ekf.py); ``"python"`` is the numpy reference
(and the only path of the full-order baseline and of ``"ll"``); ``"auto"`` picks numba when
it can.  The choice binds the implementations once (``_BACKENDS``: predict, update, tip).
Both agree to the loop-closure tolerance (test_backend_agreement.py).

Noise: R = diag(sigma^2) of the outputs, the sigma of the mechanism file (the six-bar's: Table 3;
``sensors.noise_sigma``, the same numbers the plant draws).  Q is built per interval from the
physics of the input: the measured torques carry white noise of Table 3's sigma_T, held over
the interval, so  Q_d = G Sigma_T G^T + q_model * diag(0, I_p_dot) dt  with
G = [dt^2/2; dt] M~^-1 F~ (the response of z to a held torque error), plus a model-error
spectral density ``q_model`` on the accelerations (tuned: see docs/paper.md "Calibration choices").
``torque_sigma_scale`` scales sigma_T: 1 for the measured torques (the paper), small when the
input is the *applied* (commanded) torque of a closed loop, known up to the actuator's error.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from flexobs_core.estimation.discretisation import rk4_affine, rk4_transition_matrix
from flexobs_core.estimation.kalman import REJECTED_SINGULAR, ExtendedKalmanFilter, UpdateResult
from flexobs_core.kernels import observer_kernels as ok
from flexobs_core.model.full_model import FullModel
from flexobs_core.reduction.reduced_model import RK4_LIMIT, ReductionError, describe_plan, rk4_plan
from flexobs_core.simulation.plant import sensor_layout
from flexobs_core.simulation.sensors import noise_sigma


@dataclass
class ObserverConfig:
    dt: float = 2e-3               # measurement interval [s] (500 Hz)
    n_substeps: int = 20           # RK4 substeps per interval (0.1 ms)
    predictor: str = "auto"        # "rk4" | "ll" | "auto" (rk4 if stable, else ll)
    q_model: float = 1e-6          # model-error spectral density on accelerations [(unit/s^2)^2 s]
    q_model_rigid: float = 1e-6    # same, on the ERLS accelerations [(rad/s^2)^2 s]
    sigma_scale_R: float = 1.0     # scale of Table 3's sigma in R
    p0_q: float = 1e-2             # initial std of q [rad]
    p0_u: float = 1e-4             # initial std of elastic masters [m or rad] and eta
    p0_rate: float = 1e-2          # initial std of the rates
    gate: float | None = None      # Mahalanobis (NIS) gate, None = off
    max_gap: float = 0.1           # a gap longer than this [s] is "stale": reset needed
    torque_filter_hz: float = 0.0  # first-order low-pass of the measured torques, 0 = off (paper)
    jacobian_refresh: int = 5      # recompute the configuration (q) columns of A and D every N
    #                                intervals (1 = every interval); see Observer.jacobian
    backend: str = "auto"          # "numba" | "python" | "auto" (numba if the model allows)
    torque_sigma_scale: float = 1.0  # scale of Table 3's sigma_T in Sigma_T (the input's noise in
    #                                  Q): 1 = measured torques (paper); small = the applied
    #                                  (commanded) torques, known up to the actuator's error
    sensor_sigma: str = ""         # "name=sigma, ...": these channels' noise std instead of the
    #                                mechanism file's (your encoder's, your DAQ's): angles and
    #                                curvatures in R, torques in Sigma_T; see parse_sensor_sigma


def parse_sensor_sigma(text: str, channels) -> dict[str, float]:
    """``"q1=1e-3, gamma1=5e-5"`` -> {name: sigma}; every name one of ``channels``, every sigma
    a finite number > 0 (else ValueError naming the entry)."""
    out: dict[str, float] = {}
    for item in (t.strip() for t in str(text).split(",")):
        if not item:
            continue
        name, sep, val = (x.strip() for x in item.partition("="))
        if not sep or not name:
            raise ValueError(f"sensor_sigma entry {item!r}: expected name=sigma")
        if name not in channels:
            raise ValueError(f"sensor_sigma entry {item!r}: no channel {name!r}; the channels are "
                             f"{', '.join(channels)}")
        try:
            v = float(val)
        except ValueError:
            raise ValueError(f"sensor_sigma entry {item!r}: {val!r} is not a number") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"sensor_sigma entry {item!r}: sigma must be finite and > 0")
        out[name] = v
    return out


class _FullAsReduced:
    """Adapter: the full model with the reduced-model interface (p = x, H = I)."""

    def __init__(self, full):
        self.full = full
        self.n_q, self.r = full.n_q, full.n
        self.p_names = full.mech.q_names + full.mech.u_labels
        self.tip_p = full.n_q + full.tip_u

    def matrices(self, q, qd):
        return self.full.matrices(q, qd)

    def curvature_matrix(self, q):
        C = self.full.curvature_matrix(q)
        return np.hstack([np.zeros((C.shape[0], self.n_q)), C])

    def max_frequency_hz(self):
        return float(self.full.modes()[0][-1])


class Observer:
    """Multirate EKF on a (reduced) model; ``step(t, angles, curvatures, torques)``."""

    def __init__(self, model, config: ObserverConfig | None = None, full=None):
        self.cfg = cfg = config or ObserverConfig()
        if isinstance(model, FullModel):     # the full-order baseline
            full = model
            model = _FullAsReduced(model)
            self.filter_type = "full"
        else:
            self.filter_type = "reduced"
        self.model, self.full = model, full if full is not None else model.full
        mech = self.full.mech
        self.r, self.n_q = model.r, model.n_q
        self.nz = 2 * self.r
        ang, self.curv_names = sensor_layout(mech)
        self.angle_idx = np.array([i for _, i in ang])
        self.y_names = [n for n, _ in ang] + self.curv_names
        self.ny = len(self.y_names)
        self.torque_names = [a.name for a in mech.actuators]
        #: noise std of every channel by name (the mechanism's, as the plant's)
        self.sigma = noise_sigma(mech, self.full)
        self.sigma.update(parse_sensor_sigma(cfg.sensor_sigma, self.y_names + self.torque_names))
        sig_y = np.array([self.sigma[n] for n in self.y_names]) * cfg.sigma_scale_R
        self.R = np.diag(sig_y**2)
        if not (math.isfinite(cfg.torque_sigma_scale) and cfg.torque_sigma_scale >= 0):
            raise ValueError(f"torque_sigma_scale must be a finite number >= 0, got {cfg.torque_sigma_scale!r}")
        # both backends read Sigma_T (the numba kernels as an array): scaled here for both
        self.Sigma_T = np.diag([(cfg.torque_sigma_scale * self.sigma[n]) ** 2 for n in self.torque_names])
        if cfg.dt <= 0 or cfg.n_substeps < 1:
            raise ValueError("dt must be > 0 and n_substeps >= 1")
        self.h = cfg.dt / cfg.n_substeps
        self.f_max = model.max_frequency_hz()
        stable = 2 * np.pi * self.f_max * self.h <= 2.78
        #: what the predictor does, in words (EstimatorCore.info, study): see reduction.rk4_plan
        self.predictor_detail = "ll: local linearisation (matrix exponential, A-stable)"
        if cfg.predictor == "auto" and self.filter_type == "reduced":
            # RK4 with enough substeps for the reduced model's highest mode (a stiff mechanism's
            # reaches kHz: 20 x 0.1 ms would be unstable); the six-bar keeps 20 x 0.1 ms
            self.h = cfg.dt / rk4_plan(self.f_max, cfg.dt, cfg.n_substeps)["substeps"]
            self.predictor = "rk4"
        elif cfg.predictor == "auto":
            self.predictor = "rk4" if stable else "ll"
        elif cfg.predictor in ("rk4", "ll"):
            self.predictor = cfg.predictor
            if cfg.predictor == "rk4" and not stable:
                raise ValueError(f"RK4 at h={self.h:.1e} s is unstable for a model whose highest mode "
                                 f"is {self.f_max:.0f} Hz (omega h > 2.78): use predictor 'll'")
        else:
            raise ValueError(f"predictor must be 'rk4', 'll' or 'auto', got {cfg.predictor!r}")
        if self.predictor == "rk4":
            w_h = 2 * np.pi * self.f_max * self.h
            self.predictor_detail = describe_plan({"method": "rk4", "substeps": int(round(cfg.dt / self.h)),
                                                   "h_s": self.h, "omega_h": w_h, "limit": RK4_LIMIT,
                                                   "dt_s": cfg.dt})
        self.ekf = ExtendedKalmanFilter(self.nz, self.ny, q_mode="discrete", R=self.R,
                                        gate_threshold=cfg.gate)
        self.t = None
        self._curv_key, self._curv_val = None, None
        self._Aq = self._Dq = self._Aq_t = self._Dq_t = None
        if int(cfg.jacobian_refresh) < 1:
            raise ValueError(f"jacobian_refresh must be >= 1, got {cfg.jacobian_refresh}")
        self.n_stale = 0
        self.n_out_of_order = 0
        self._all_rows = np.arange(self.ny, dtype=np.int64)
        self._tip_idx = np.asarray(self.model.tip_p, int)
        if self._tip_idx.shape != (2,):
            raise ValueError(f"the model's tip must be 2 coordinates (x, y), got {self._tip_idx}")
        self.backend = self._choose_backend(cfg.backend)
        # the backend's predict / update / tip, bound once (plain functions, not bound methods:
        # snapshot()'s deep copy of __dict__ must not reach back to this object)
        self._predict_fn, self._update_fn, self._tip_fn = _BACKENDS[self.backend]
        if self.backend == "numba":      # the kernels' arguments
            self._nb = model._nb_args
            self._qm = np.r_[np.full(self.n_q, cfg.q_model_rigid), np.full(self.r - self.n_q, cfg.q_model)]
            self._n_curv = len(self.curv_names)
            self._tip_k, self._tip_s = 3 * int(self.full.tip_link), float(self.full.tip_s)

    def _choose_backend(self, want: str) -> str:
        """'numba' needs a numba ReducedModel (modified method) and the rk4 predictor."""
        if want not in ("auto", "numba", "python"):
            raise ValueError(f"backend must be 'numba', 'python' or 'auto', got {want!r}")
        m = self.model
        why = None
        if not ok.HAVE_NUMBA:
            why = "numba is not installed"
        elif self.filter_type != "reduced" or getattr(m, "backend", None) != "numba" \
                or getattr(m, "method", None) == "constant" or not hasattr(m, "_nb_args"):
            why = "the model is not a numba ReducedModel of the modified method"
        elif self.predictor != "rk4":
            why = f"predictor {self.predictor!r} has no compiled kernel"
        if why is None:
            return "python" if want == "python" else "numba"
        if want == "numba":
            raise ValueError(f"backend 'numba' unavailable: {why}")
        return "python"

    # ---------------------------------------------------------------- init
    def reset(self, t: float, q0, x0_full=None) -> None:
        """Start at time t, at rest at configuration q0 (elastic state zero)."""
        cfg = self.cfg
        z = np.zeros(self.nz)
        z[: self.n_q] = np.asarray(q0, float)
        sd = np.r_[np.full(self.n_q, cfg.p0_q), np.full(self.r - self.n_q, cfg.p0_u),
                   np.full(self.r, cfg.p0_rate)]
        self.ekf.reset(z, np.diag(sd**2))
        self.t = float(t)
        self._Aq = self._Dq = self._Aq_t = self._Dq_t = None
        self._tau_f = None

    # ---------------------------------------------------------------- model
    def f(self, z, tau):
        r, nq = self.r, self.n_q
        p, pd = z[:r], z[r:]
        M, C, K, F = self.model.matrices(p[:nq], pd[:nq])
        return np.concatenate([pd, np.linalg.solve(M, F @ tau - C @ pd - K @ p)])

    def _linear(self, z, tau):
        """Frozen matrices at z: A_lin (2r x 2r), input map b (2r x n_act) and M^-1 F."""
        r, nq = self.r, self.n_q
        M, C, K, F = self.model.matrices(z[:nq], z[r:r + nq])
        Minv = np.linalg.solve(M, np.hstack([K, C, F]))
        A = np.zeros((self.nz, self.nz))
        A[:r, r:] = np.eye(r)
        A[r:, :r] = -Minv[:, :r]
        A[r:, r:] = -Minv[:, r:2 * r]
        return A, Minv[:, 2 * r:]

    def jacobian(self, z, tau, A_lin=None, f0=None):
        """A = df/dz (eq. 12): exact frozen-matrix part, plus the 2 n_q columns through which
        the matrices depend on the state.

        f is linear in p, p_dot at frozen (q, q_dot).  q_dot enters C~ linearly (S_dot and M_G
        are linear in q_dot), so column q_dot_k is exact:
        -M~^-1 [(C~(q_dot + e_k) - C~(q_dot)) p_dot + C~ e_k] (the K p, F tau terms do not
        depend on q_dot).  The q columns use forward differences (step 1e-7: their curvature
        is on the rigid-motion scale).

        With geometric stiffness (issue #21) K~ = K~_0(q) + K~_G(q, q_dot) is quadratic in
        q_dot (N_e is): the q_dot columns also get -M~^-1 d(K~_G p)/d q_dot_k, exact by the
        central difference (K~(q_dot + e_k) - K~(q_dot - e_k)) / 2 of a quadratic."""
        r, nq = self.r, self.n_q
        A = self._linear(z, tau)[0] if A_lin is None else A_lin.copy()
        if f0 is None:
            f0 = self.f(z, tau)
        q, qd, pd = z[:nq], z[r:r + nq], z[r:]
        M, C, _, _ = self.model.matrices(q, qd)
        rhs = np.empty((r, nq))
        for k in range(nq):
            e = np.zeros(nq)
            e[k] = 1.0
            mp = self.model.matrices(q, qd + e)
            rhs[:, k] = (mp[1] - C) @ pd
            if getattr(self.model, "geometric_stiffness", False):
                rhs[:, k] += 0.5 * (mp[2] - self.model.matrices(q, qd - e)[2]) @ z[:r]
        A[r:, r:r + nq] -= np.linalg.solve(M, rhs)
        if self._refresh_due("_Aq_t"):
            Aq = np.empty((self.nz, nq))
            for c in range(nq):
                h = 1e-7 * max(1.0, abs(z[c]))
                zp = z.copy()
                zp[c] += h
                Aq[:, c] = (self.f(zp, tau) - f0) / h
            self._Aq = Aq
        A[:, :nq] = self._Aq
        return A

    def _refresh_due(self, attr: str) -> bool:
        """True every ``jacobian_refresh`` intervals, keyed on the filter time (not on a call
        count, so a prediction made ahead and then redone from the same start reuses it)."""
        if self.cfg.jacobian_refresh <= 1 or self.t is None:
            return True
        t = self.t
        last = getattr(self, attr)
        if last is None or t >= last + (self.cfg.jacobian_refresh - 0.5) * self.cfg.dt or t < last:
            setattr(self, attr, t)
            return True
        return False

    def _curv(self, q):
        """curvature_matrix(q), memoised on the last q (g and its Jacobian share it)."""
        key = q.tobytes()
        if key != self._curv_key:
            self._curv_key, self._curv_val = key, self.model.curvature_matrix(q)
        return self._curv_val

    def g(self, z):
        p = z[: self.r]
        q = p[: self.n_q]
        return np.concatenate([q[self.angle_idx], self._curv(q) @ p])

    def g_jac(self, z):
        p = z[: self.r]
        q = p[: self.n_q]
        D = np.zeros((self.ny, self.nz))
        na = len(self.angle_idx)
        D[np.arange(na), self.angle_idx] = 1.0
        D[na:, : self.r] = self._curv(q)
        if self._Dq is not None and not self._refresh_due("_Dq_t"):
            D[na:, : self.n_q] = self._Dq  # slow configuration part (dC/dq p), see jacobian()
            return D
        for c in range(self.n_q):
            e = 1e-6
            pp, pm = p.copy(), p.copy()
            pp[c] += e
            pm[c] -= e
            D[na:, c] = (self.model.curvature_matrix(pp[: self.n_q]) @ pp
                         - self.model.curvature_matrix(pm[: self.n_q]) @ pm) / (2 * e)
        self._Dq = D[na:, : self.n_q].copy()
        return D

    # ---------------------------------------------------------------- filter
    def substeps(self, dt: float) -> tuple[int, float]:
        """RK4 substeps (n, h) over an interval dt: the nominal h (``dt / n_substeps`` of the
        configured period) when dt is a whole number of them (within 1e-6 of a step: the
        stamps' nanosecond rounding), else n = ceil(dt / h) equal steps of dt / n <= h (an
        event between two nominal stamps: asynchronous sensors)."""
        x = dt / self.h
        n = int(round(x))
        if n >= 1 and abs(x - n) <= 1e-6:
            return n, self.h
        n = max(1, math.ceil(x))
        return n, dt / n

    def predict(self, dt: float, tau, hold: float = 0.0) -> None:
        """Prediction over dt with the torques tau held (eqs. 10-12); ``hold``: see
        :meth:`torque_noise`."""
        self._predict_fn(self, dt, tau, hold)

    def _predict_python(self, dt: float, tau, hold: float = 0.0) -> None:
        z = self.ekf.x
        A_lin, MF = self._linear(z, tau)
        f0 = A_lin @ z
        f0[self.r:] += MF @ tau
        A = self.jacobian(z, tau, A_lin, f0)
        nz, r = self.nz, self.r
        if self.predictor == "rk4":
            n, h = self.substeps(dt)
            # eq. 10 on the frozen affine system z' = A_lin z + [0; M~^-1 F~ tau]
            b = np.zeros(nz)
            b[r:] = MF @ tau
            z_new = rk4_affine(A_lin, b, z, h, n)
            Phi = rk4_transition_matrix(A, h, n)
        else:
            fz = f0
            Aa = np.zeros((nz + 1, nz + 1))
            Aa[:nz, :nz], Aa[:nz, nz] = A, fz
            E = expm(Aa * dt)
            Phi = E[:nz, :nz]
            z_new = z + E[:nz, nz]
        Qd = self._torque_noise_scale(dt) * self.torque_noise(dt, MF, hold)
        qm = np.r_[np.full(self.n_q, self.cfg.q_model_rigid), np.full(r - self.n_q, self.cfg.q_model)]
        Qd[r:, r:] += np.diag(qm * dt)
        Qd[:r, :r] += np.diag(qm * dt**3 / 3)
        Qd = 0.5 * (Qd + Qd.T)
        self.ekf.Q = Qd
        self.ekf.predict_linear(Phi, np.eye(nz), z_new - Phi @ z)

    def torque_noise(self, dt: float, MF, hold: float = 0.0) -> np.ndarray:
        """The measured torques' share of Q_d over an interval dt (eq. 12's input noise).

        ``hold = 0``: the interval is the hold of one torque sample, whose error e ~ N(0,
        Sigma_T) is constant over it: Q = G Sigma_T G^T, G = [dt^2/2; dt] M~^-1 F~ (the paper's
        synchronous case: one sample, one interval).  ``hold > 0``: the interval is a *part* of
        a hold (the sensors' messages split it, issue #17): the errors of consecutive parts are
        then one error, and G Sigma_T G^T per part would count it as independent draws whose
        variances add up to less than the whole hold's (0.2^2 + 0.2^2 + 1.6^2 < 2^2).  Instead
        the error is taken as white noise of spectral density Sigma_T x hold (the torque
        period), integrated over dt: [[dt^3/3, dt^2/2], [dt^2/2, dt]] x hold x S, S = M~^-1 F~
        Sigma_T (M~^-1 F~)^T: propagated through the intervals (the EKF does), any split of an
        interval gives the whole interval's value, and the velocity block over one whole hold
        equals the synchronous case's."""
        r = self.r
        if hold <= 0.0:
            G = np.zeros((self.nz, MF.shape[1]))
            G[:r] = 0.5 * dt * dt * MF
            G[r:] = dt * MF
            return G @ self.Sigma_T @ G.T
        S = MF @ self.Sigma_T @ MF.T
        return np.block([[(hold * dt ** 3 / 3.0) * S, (hold * dt * dt / 2.0) * S],
                         [(hold * dt * dt / 2.0) * S, (hold * dt) * S]])

    def _torque_noise_scale(self, dt: float) -> float:
        fc = self.cfg.torque_filter_hz
        if fc > 0:  # variance of first-order low-passed white noise: a / (2 - a)
            a = 1.0 - np.exp(-2 * np.pi * fc * dt)
            return float(a / (2 - a))
        return 1.0

    def _predict_numba(self, dt: float, tau, hold: float = 0.0) -> None:
        """predict() as observer_kernels.predict (same equations and refresh schedule)."""
        ekf = self.ekf
        if ekf.diverged:
            ekf._check_alive()
        nz = self.nz
        refresh = self._refresh_due("_Aq_t") or self._Aq is None
        Aq = np.zeros((nz, self.n_q)) if refresh else self._Aq
        z_new, P_new = np.empty(nz), np.empty((nz, nz))
        Phi, Qd = np.empty((nz, nz)), np.empty((nz, nz))
        fc = self.cfg.torque_filter_hz
        n_sub, h = self.substeps(dt)
        par = np.array([dt, h, self._torque_noise_scale(dt) if fc > 0 else 1.0, hold])
        # a fresh writable copy: a read-only tau (a view of a message's bytes) would be another
        # numba specialisation, compiled on the first live sample (~70 ms) instead of at warm-up
        st = ok.predict(ekf._x, ekf._P, np.array(tau, dtype=float), par,
                        n_sub, refresh, Aq, self.Sigma_T, self._qm, *self._nb,
                        z_new, P_new, Phi, Qd)
        if st != ok.OK and st != ok.NONFINITE:
            raise ReductionError(f"loop closure did not converge near q={ekf._x[:self.n_q]}")
        self._Aq = Aq
        ekf._Q = Qd
        # the kernel checked finiteness (NONFINITE: let the EKF's own check raise)
        ekf.commit_prediction(z_new, P_new, Phi, checked=st == ok.OK)

    def update(self, y, rows=None) -> UpdateResult:
        """Correction with the measurement y = [angles; curvatures] (eqs. 13-15).

        ``rows``: increasing indices into y of the entries a message carries (a sensor's own
        message: angles only, curvatures only, any subset); y still has all ``ny`` entries,
        the others are not read.  None = all rows (a full sample)."""
        y = np.array(y, dtype=float)   # writable: one numba specialisation (see predict)
        if rows is None:
            rows = self._all_rows
        else:
            rows = np.asarray(rows, dtype=np.int64)
        return self._update_fn(self, y, rows)

    def _update_python(self, y, rows) -> UpdateResult:
        if rows is self._all_rows:
            return self.ekf.update(y, self.g, self.g_jac)   # its checks: ValueError
        return self.ekf.update(y[rows], self.g, self.g_jac, rows=rows)

    def _update_numba(self, y, rows) -> UpdateResult:
        """update() as observer_kernels.update (a malformed y: the numpy path's checks)."""
        if y.shape != (self.ny,):
            return self._update_python(y, rows)
        ekf = self.ekf
        if ekf.diverged:
            ekf._check_alive()
        nz, m = self.nz, len(rows)
        curv = m > 0 and rows[-1] >= len(self.angle_idx)
        dq_t = self._Dq_t
        refresh = curv and (self._Dq is None or self._refresh_due("_Dq_t"))
        Dq = np.zeros((self._n_curv, self.n_q)) if refresh or self._Dq is None else self._Dq
        x_new, P_new = np.empty(nz), np.empty((nz, nz))
        innov, S, K = np.empty(m), np.empty((m, m)), np.empty((nz, m))
        cdiag, nis = np.empty(m), np.empty(1)
        gate = np.inf if ekf.gate_threshold is None else float(ekf.gate_threshold)
        st = ok.update(ekf._x, ekf._P, y, rows, self.angle_idx, ekf._R, gate, refresh, Dq,
                       *self._nb, x_new, P_new, innov, S, K, cdiag, nis)
        if not curv:   # Dq neither read nor refreshed
            Dq = self._Dq
        if st == ok.OK:   # accepted, x_new and P_new finite (checked by the kernel)
            self._Dq = Dq
            return ekf.record_correction(innov, S, cdiag, nis[0], K, x_new, P_new, checked=True)
        if st == ok.BAD_Y:   # nothing computed: the refresh stays due
            self._Dq_t = dq_t
            sub = None if rows is self._all_rows else rows   # its rejection of a non-finite y
            return ekf.update(y if sub is None else y[sub], self.g, self.g_jac, rows=sub)
        if st == ok.SINGULAR:
            ekf.n_rejected_singular += 1
            return UpdateResult(False, REJECTED_SINGULAR)
        if st not in (ok.GATED, ok.NONFINITE):
            raise ReductionError(f"loop closure did not converge near q={ekf._x[:self.n_q]}")
        self._Dq = Dq
        if st == ok.GATED:
            return ekf.record_correction(innov, S, cdiag, nis[0])
        return ekf.record_correction(innov, S, cdiag, nis[0], K, x_new, P_new)   # raises

    def step(self, t: float, angles, curvatures, torques_held) -> dict:
        """Predict from the last time to t with the torques held, then correct with y(t).

        ``torques_held``: the measured torques applied over the *previous* interval.
        Returns a small status dict: {"accepted", "reason", "nis"}.  Out-of-order or
        duplicate stamps are rejected (counted), a gap > max_gap is 'stale' (counted,
        prediction skipped: the caller should reset)."""
        if self.t is None:
            raise RuntimeError("observer not initialised: call reset(t, q0) first")
        y = np.concatenate([np.ravel(np.asarray(angles, float)), np.ravel(np.asarray(curvatures, float))])
        if y.shape != (self.ny,):
            raise ValueError(f"measurement must have {self.ny} values ({self.y_names}), got {y.shape}")
        tau = np.asarray(torques_held, float)
        if tau.shape != (len(self.torque_names),):
            raise ValueError(f"torques must have {len(self.torque_names)} values, got shape {tau.shape}")
        dt = t - self.t
        if not dt > 0:
            self.n_out_of_order += 1
            return {"accepted": False, "reason": "out_of_order", "nis": float("nan")}
        if dt > self.cfg.max_gap:
            self.n_stale += 1
            return {"accepted": False, "reason": "stale", "nis": float("nan")}
        self.time_update(t, tau)
        res = self.update(y)
        return {"accepted": bool(res), "reason": res.reason, "nis": float(res.nis)}

    def time_update(self, t: float, torques_held, hold: float = 0.0) -> None:
        """The prediction half of :meth:`step`: from the last time to t with the torques
        held (non-finite entries as 0), through the optional torque low-pass; sets ``t``.
        Also what a caller runs alone to predict through a sample it rejected.  ``hold``:
        see :meth:`torque_noise`."""
        tau = np.asarray(torques_held, float)
        dt = t - self.t
        if not np.all(np.isfinite(tau)):
            tau = np.where(np.isfinite(tau), tau, 0.0)
        if self.cfg.torque_filter_hz > 0:
            a = 1.0 - np.exp(-2 * np.pi * self.cfg.torque_filter_hz * dt)
            self._tau_f = tau if self._tau_f is None else self._tau_f + a * (tau - self._tau_f)
            tau = self._tau_f
        self.predict(dt, tau, hold)
        self.t = float(t)

    # ---------------------------------------------------------------- snapshots
    def snapshot(self) -> dict:
        """Everything this observer holds, copied: the EKF (state, covariance, counters), the
        Jacobian and curvature memos, the torque low-pass, and the model's loop-closure warm
        starts, LRU caches and compiled-kernel work arrays (``model._st`` is the warm start
        the kernels update in place; one deep copy keeps ``_nb`` aliasing it)."""
        return copy.deepcopy(self.__dict__)

    def restore(self, snap: dict) -> None:
        """Back to the state of :meth:`snapshot` (``snap`` stays reusable): the outputs after a
        restore are bit-for-bit those of an observer in that state, whatever ran since."""
        self.__dict__.update(copy.deepcopy(snap))

    # ---------------------------------------------------------------- outputs
    def estimate(self) -> dict:
        """Current estimate: p, p_dot, q, q_dot, tip elastic state and covariance.

        Tip position = rigid_tip(q) + u_tip; its covariance J P J^T with J = [J_tip(q), I]
        on the (q, u_tip) columns, J_tip = d point / dz Z (the loop-closure Jacobian); the
        numba backend computes both in one kernel (observer_kernels.tip)."""
        z, P = self.ekf._x, self.ekf._P
        r, nq = self.r, self.n_q
        tp = self._tip_idx
        pos, cov = self._tip_fn(self, z, P)
        q = z[:nq].copy()
        return {"t": self.t, "p": z[:r].copy(), "p_dot": z[r:].copy(), "q": q, "q_dot": z[r:r + nq].copy(),
                "tip_elastic": z[tp], "tip_elastic_velocity": z[r + tp],
                "tip_position": pos, "tip_position_cov": cov,
                "tip_yaw": float(q[-1]), "P": P.copy(), "tip_cov": P[tp[:, None], tp]}

    def _tip_numba(self, z, P):
        pos, cov = np.empty(2), np.empty((2, 2))
        if ok.tip(z, P, self._tip_k, self._tip_s, self._tip_idx, *self._nb, pos, cov) != ok.OK:
            raise ReductionError(f"loop closure did not converge near q={z[:self.n_q]}")
        return pos, cov

    def _tip_numpy(self, z, P):
        full, nq, tp = self.full, self.n_q, self._tip_idx
        st = full.kin.state(z[:nq])
        k = 3 * full.tip_link
        th = st.z[k + 2]
        c, s = math.cos(th), math.sin(th)
        ts = full.tip_s
        J = np.zeros((2, self.nz))
        J[:, :nq] = st.Z[k:k + 2] + ts * np.outer((-s, c), st.Z[k + 2])
        J[0, tp[0]] += 1.0
        J[1, tp[1]] += 1.0
        return st.z[k:k + 2] + ts * np.array([c, s]) + z[tp], J @ P @ J.T


#: each backend's (predict, update, tip): functions of an Observer, bound by its constructor
_BACKENDS = {"python": (Observer._predict_python, Observer._update_python, Observer._tip_numpy),
             "numba": (Observer._predict_numba, Observer._update_numba, Observer._tip_numba)}


def make_observer(kind: str = "reduced", mechanism=None, config: ObserverConfig | None = None,
                  reduced_kwargs: dict | None = None) -> Observer:
    """The observer on the *nominal* model: 'reduced' (modified CB, eq. 9) or 'full' (60 states)."""
    nominal = FullModel(mechanism)
    if kind == "full":
        return Observer(nominal, config)
    if kind != "reduced":
        raise ValueError(f"filter must be 'reduced' or 'full', got {kind!r}")
    from flexobs_core.reduction.reduced_model import ReducedModel
    return Observer(ReducedModel(nominal, **(reduced_kwargs or {})), config)
