"""Tracking controller on the estimate (issue 9): computed-torque feedforward + joint PD +
active damping of the estimated tip elastic velocity.

    tau = tau_ff(t) + Kp (q_d - q^) + Kd (q_d_dot - q^_dot) - J_tip(q^)^T D_el u^_tip_dot

J_tip = d tip / d q (2 x n_q) maps a Cartesian damping force on the tip to motor torques
(the q-rows of eq. 2's virtual work); tau is saturated per motor.  ROS-free: the controller
node (flexobs_estimator.controller_node) only adapts topics to ``torque()``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .full_model import FullModel
from .trajectory import ReferenceMotion, tip_jacobian


@dataclass
class ControllerGains:
    kp: list = field(default_factory=lambda: [20.0, 20.0, 0.5])     # N m / rad
    kd: list = field(default_factory=lambda: [1.0, 1.0, 0.02])      # N m s / rad
    d_el: list = field(default_factory=lambda: [20.0, 20.0])        # N s / m on the tip elastic velocity
    tau_max: list = field(default_factory=lambda: [5.0, 5.0, 0.5])  # N m saturation
    feedforward: bool = True

    def validate(self, n_q: int) -> None:
        for name, n in (("kp", n_q), ("kd", n_q), ("tau_max", n_q), ("d_el", 2)):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"gain '{name}' must be {n} finite values >= 0, got {getattr(self, name)!r}")
        if np.any(np.asarray(self.tau_max, float) <= 0):
            raise ValueError("gain 'tau_max' must be > 0")


class TrackingController:
    """tau(t, estimate) for the semicircle reference (see module docstring)."""

    def __init__(self, model: FullModel, ref: ReferenceMotion, gains: ControllerGains | None = None):
        self.model, self.ref = model, ref
        self.gains = gains or ControllerGains()
        self.gains.validate(model.n_q)
        g = self.gains
        self.kp, self.kd = np.asarray(g.kp, float), np.asarray(g.kd, float)
        self.d_el, self.tau_max = np.asarray(g.d_el, float), np.asarray(g.tau_max, float)
        self.n_saturated = 0

    def torque(self, t: float, q, q_dot, tip_elastic_velocity) -> np.ndarray:
        q, qd = np.asarray(q, float), np.asarray(q_dot, float)
        v_el = np.asarray(tip_elastic_velocity, float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(v_el))):
            return np.full(self.model.n_q, np.nan)  # no command (forward-command convention)
        tau = self.ref.torque(t) if self.gains.feedforward else np.zeros(self.model.n_q)
        tau = tau + self.kp * (self.ref.q(t) - q) + self.kd * (self.ref.qd(t) - qd)
        if np.any(self.d_el > 0):
            _, J = tip_jacobian(self.model, q)
            tau = tau - J.T @ (self.d_el * v_el)
        sat = np.abs(tau) > self.tau_max
        self.n_saturated += int(np.any(sat))
        return np.clip(tau, -self.tau_max, self.tau_max)


def closed_loop_run(controller: TrackingController, observer, truth: FullModel, duration: float,
                    settle: float = 1.0, seed: int = 0, closed: bool = True) -> dict:
    """Plant + observer (+ controller) at the sample rate; open loop if closed=False."""
    from .plant import Plant
    ref = controller.ref
    plant = Plant(truth, ref, sample_dt=observer.cfg.dt, seed=seed,
                  input_mode="external" if closed else "reference")
    n = int(round((duration + settle) / plant.sample_dt)) + 1
    s = plant.measure()
    observer.reset(s.t, s.angles)
    held = s.torques
    T, TIP, REF, EL = [], [], [], []
    for k in range(n):
        if k > 0:
            plant.advance()
            s = plant.measure()
            observer.step(s.t, s.angles, s.curvatures, held)
        e = observer.estimate()
        if closed:
            plant.command(controller.torque(s.t, e["q"], e["q_dot"], e["tip_elastic_velocity"]))
        held = plant.measure().torques if closed else s.torques
        T.append(s.t)
        TIP.append(s.tip)
        REF.append(ref.tip(s.t))
        EL.append(s.tip_elastic)
    t, tip, tref, el = map(np.array, (T, TIP, REF, EL))
    last = t >= t[-1] - 1.0
    err = np.linalg.norm(tip - tref, axis=1)
    return {"t": t, "tip": tip, "tip_ref": tref, "tip_elastic": el,
            "tip_tracking_rms_m": float(np.sqrt(np.mean(err**2))),
            "tip_residual_vibration_rms_m": float(np.sqrt(np.mean(np.sum((el[last] - el[last].mean(0)) ** 2, axis=1)))),
            "tip_residual_elastic_rms_m": float(np.sqrt(np.mean(np.sum(el[last] ** 2, axis=1))))}
