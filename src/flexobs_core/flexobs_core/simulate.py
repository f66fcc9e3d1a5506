"""Open-loop simulation of the full-order model (paper Figs. 3, 4): the truth.

``simulate_open_loop`` integrates eq. 2 with the Newmark integrator at h = 0.1 ms under a
torque function tau(t) (default: the rigid computed torques of the semicircle) and
records the state at the sample rate (default 500 Hz, the paper's measurement rate).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .full_model import FullModel
from .integrators import Newmark
from .trajectory import ReferenceMotion


@dataclass
class Run:
    t: np.ndarray          # sample times [s]
    x: np.ndarray          # (n_s, n) generalised coordinates [q; u]
    v: np.ndarray          # (n_s, n) velocities
    tau: np.ndarray        # (n_s, n_act) applied torques [N m]
    tip: np.ndarray        # (n_s, 2) absolute tip position [m]
    tip_ref: np.ndarray    # (n_s, 2) reference tip position [m]
    tip_elastic: np.ndarray  # (n_s, 2) elastic tip displacement [m]


def simulate_open_loop(model: FullModel, ref: ReferenceMotion | None = None, t_end: float | None = None,
                       h: float = 1e-4, sample_dt: float = 2e-3, torque=None,
                       corrector_iterations: int = 0) -> Run:
    """Integrate the full model from rest at q(0) of the reference under torque(t)."""
    if ref is None:
        ref = ReferenceMotion(model)
    torque = torque or ref.torque
    t_end = ref.duration if t_end is None else t_end
    x0 = np.zeros(model.n)
    x0[: model.n_q] = ref.q(0.0)
    integ = Newmark(model, h, x0=x0, tau0=torque(0.0), corrector_iterations=corrector_iterations)
    ratio = int(round(sample_dt / h))
    if abs(ratio * h - sample_dt) > 1e-12 or ratio < 1:
        raise ValueError("sample_dt must be an integer multiple of h")
    n_s = int(round(t_end / sample_dt)) + 1
    T, X, V, U, TIP, REF, EL = [], [], [], [], [], [], []
    for k in range(n_s):
        t = integ.t
        T.append(t)
        X.append(integ.x.copy())
        V.append(integ.v.copy())
        TIP.append(model.tip_position(integ.x))
        REF.append(ref.tip(t))
        EL.append(model.tip_elastic(integ.x))
        U.append(torque(t))
        if k == n_s - 1:
            break
        for _ in range(ratio):
            integ.step(torque(integ.t + 0.5 * h))
    return Run(np.array(T), np.array(X), np.array(V), np.array(U), np.array(TIP), np.array(REF), np.array(EL))
