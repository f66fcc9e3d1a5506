"""Open-loop simulation of the full-order model (paper Figs. 3, 4): the truth.

``simulate_open_loop`` integrates eq. 2 with the Newmark integrator at h = 0.1 ms under a
torque function tau(t) (default: the rigid computed torques of the semicircle) and
records the state at the sample rate (default 500 Hz, the paper's measurement rate).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.integrators import Newmark
from flexobs_core.simulation.trajectory import ReferenceMotion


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


# ---------------------------------------------------------------------- prescribed motion
@dataclass
class PrescribedRun:
    t: np.ndarray          # sample times [s]
    x: np.ndarray          # (n_s, n) [q; u]: q the prescribed coordinates
    v: np.ndarray          # (n_s, n) velocities
    tau: np.ndarray        # (n_s, n_act) the exact torques that hold q on the prescribed motion
    tip_elastic: np.ndarray  # (n_s, 2) elastic tip displacement, global axes [m]
    tip_local: np.ndarray    # (n_s, 2) the same in the tip link's axes: (axial, transverse) [m]


def spin_up(omega_s: float, T: float = 15.0):
    """Hub angle of the spin-up benchmark (Kane, Ryan & Banerjee 1987, eq. 48; Simo & Vu-Quoc
    1987): theta(t) = (omega_s / T) [t^2 / 2 + (T / 2 pi)^2 (cos(2 pi t / T) - 1)] for t < T,
    then theta(T) + omega_s (t - T) (constant rate).  Returns motion(t) -> (q, q_dot, q_ddot)
    (each shape (1,)) for ``simulate_prescribed``."""
    omega_s, T = float(omega_s), float(T)
    if not (np.isfinite(omega_s) and np.isfinite(T) and T > 0):
        raise ValueError(f"spin_up: omega_s must be finite and T > 0, got {omega_s}, {T}")
    k = 2 * np.pi / T

    def motion(t: float):
        if t < T:
            th = omega_s / T * (t * t / 2 + (np.cos(k * t) - 1) / k**2)
            w = omega_s / T * (t - np.sin(k * t) / k)
            a = omega_s / T * (1 - np.cos(k * t))
        else:
            th = omega_s / T * (T * T / 2) + omega_s * (t - T)
            w, a = omega_s, 0.0
        return np.array([th]), np.array([w]), np.array([a])
    return motion


def simulate_prescribed(model: FullModel, motion, t_end: float, h: float = 5e-3,
                        sample_dt: float | None = None,
                        u0: np.ndarray | None = None, ud0: np.ndarray | None = None) -> PrescribedRun:
    """Integrate eq. 2 with the ERLS coordinates *prescribed*: q(t), q_dot(t), q_ddot(t) =
    ``motion(t)``, the elastic coordinates u free, the actuator torques tau the unknowns that
    make the motion exact (an exact computed torque: n_act = n_q).

    Per step (trapezoidal Newmark on u, beta 1/4, gamma 1/2, like ``integrators.Newmark``):
    with u~ = u + h u_dot + h^2/4 a_u, v~ = u_dot + h/2 a_u and the matrices of eq. 2 at
    (q_{n+1}, q_dot_{n+1}) (geometric stiffness of eq. G5 included when on)

        [M_:u + h/2 C_:u + h^2/4 K_:u,  -F_bar] [a_u; tau] =
            -(M_:q q_ddot + C_:q q_dot + C_:u v~ + K_:u u~)

    (all n rows: the q rows give the torque, the u rows the elastic motion): one linear solve
    per step, the implicit trapezoidal rule exactly (eq. 2 is linear in u at a given q(t)).
    Starts from u0, ud0 (default rest, undeformed)."""
    nq, nu = model.n_q, model.n_u
    if model.A_act.shape[1] != nq:
        raise ValueError(f"prescribed motion needs one actuator per coordinate: {nq} coordinates, "
                         f"{model.A_act.shape[1]} actuators")
    if not (np.isfinite(h) and h > 0 and np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"h and t_end must be positive, got h={h}, t_end={t_end}")
    sample_dt = h if sample_dt is None else float(sample_dt)
    ratio = int(round(sample_dt / h))
    if ratio < 1 or abs(ratio * h - sample_dt) > 1e-9 * sample_dt:
        raise ValueError("sample_dt must be an integer multiple of h")
    u = np.zeros(nu) if u0 is None else np.array(u0, float)
    ud = np.zeros(nu) if ud0 is None else np.array(ud0, float)
    if u.shape != (nu,) or ud.shape != (nu,):
        raise ValueError(f"u0 and ud0 must have shape ({nu},)")

    def solve(t, u_t, v_t, cg, cb):
        q, qd, qdd = (np.asarray(a, float) for a in motion(t))
        M, C, K, F = model.matrices(q, qd)
        A = np.hstack([M[:, nq:] + cg * C[:, nq:] + cb * K[:, nq:], -F])
        rhs = -(M[:, :nq] @ qdd + C[:, :nq] @ qd + C[:, nq:] @ v_t + K[:, nq:] @ u_t)
        sol = np.linalg.solve(A, rhs)
        return q, qd, sol[:nu], sol[nu:]

    t = 0.0
    q, qd, a_u, tau = solve(t, u, ud, 0.0, 0.0)
    T, X, V, U = [], [], [], []
    n_s = int(round(t_end / sample_dt)) + 1
    cg, cb = 0.5 * h, 0.25 * h * h
    for k in range(n_s):
        T.append(t)
        X.append(np.r_[q, u])
        V.append(np.r_[qd, ud])
        U.append(tau)
        if k == n_s - 1:
            break
        for _ in range(ratio):
            u_t = u + h * ud + 0.25 * h * h * a_u
            v_t = ud + 0.5 * h * a_u
            q, qd, a_u, tau = solve(t + h, u_t, v_t, cg, cb)
            u, ud = u_t + cb * a_u, v_t + cg * a_u
            t += h
            if not (np.all(np.isfinite(u)) and np.all(np.isfinite(ud))):
                raise FloatingPointError(f"prescribed-motion integration diverged at t={t:.4f}")
    X = np.array(X)
    EL = np.array([model.tip_elastic(x) for x in X])
    th = np.array([model.kin.state(x[:nq]).z[3 * model.tip_link + 2] for x in X])
    c, s = np.cos(th), np.sin(th)
    LOC = np.c_[c * EL[:, 0] + s * EL[:, 1], -s * EL[:, 0] + c * EL[:, 1]]
    return PrescribedRun(np.array(T), X, np.array(V), np.array(U), EL, LOC)
