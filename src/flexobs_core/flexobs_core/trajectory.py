"""Reference motion (paper sec. 4.2): the tip tracks a semicircle of radius 0.15 m in 3 s.

- ``quintic(tau)``: smooth time law s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity
  and acceleration at both ends).
- ``Semicircle``: tip path c + r [cos phi, sin phi], phi from pi to 0 (over the top); the
  apex is the tip position at q*, so q* lies on the path (the paper chooses q* "belonging
  to the desired trajectory").
- ``inverse_kinematics``: the mechanism has 3 dof and the tip 2; the third task fixes the
  coordinate ``hold`` (default q3: link 5 keeps its orientation).  Newton on q.
- ``ReferenceMotion``: q(t), q_dot(t), q_ddot(t) on a grid, and the computed torques of
  the *rigid-body* ERLS model (u = 0 rows of eq. 2):  S^T M S q_ddot + S^T M S_dot q_dot =
  S^T A tau;  cubic splines give them at any t.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .cache import cached_arrays
from .full_model import FullModel


def quintic(tau):
    """s, ds/dtau, d2s/dtau2 of the quintic rest-to-rest law (tau clipped to [0, 1])."""
    t = np.clip(tau, 0.0, 1.0)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    return s, ds, dds


@dataclass
class Semicircle:
    center: np.ndarray
    radius: float = 0.15
    duration: float = 3.0
    phi0: float = np.pi
    phi1: float = 0.0

    def __call__(self, t: float):
        """Tip position, velocity and acceleration at time t [s]."""
        T = self.duration
        s, ds, dds = quintic(t / T)
        dphi = self.phi1 - self.phi0
        phi = self.phi0 + dphi * s
        w = dphi * ds / T
        a = dphi * dds / T**2
        r = self.radius
        e = np.array([np.cos(phi), np.sin(phi)])
        n = np.array([-np.sin(phi), np.cos(phi)])
        return self.center + r * e, r * w * n, r * a * n - r * w**2 * e


def tip_jacobian(model: FullModel, q: np.ndarray):
    st = model.kin.state(q)
    Dz = model.kin.point_Dz(st.z, model.tip_link, model.tip_s)
    return st, Dz @ st.Z


def tip_convective(model: FullModel, st, qd: np.ndarray) -> np.ndarray:
    """d/dt(J_tip) q_dot: tip acceleration at q_ddot = 0."""
    zd = st.Z @ qd
    zc = model.kin.gamma_z(st, zd, zd)
    link, s = model.tip_link, model.tip_s
    th, w = st.z[3 * link + 2], zd[3 * link + 2]
    Dz = model.kin.point_Dz(st.z, link, s)
    return Dz @ zc - s * w**2 * np.array([np.cos(th), np.sin(th)])


def rigid_tip(model: FullModel, q: np.ndarray) -> np.ndarray:
    st = model.kin.state(q)
    return model.kin.point(st.z, model.tip_link, model.tip_s)


def inverse_kinematics(model: FullModel, tip: np.ndarray, hold_value: float, hold: int = 2,
                       q_guess: np.ndarray | None = None, tol: float = 1e-12) -> np.ndarray:
    """q such that the rigid tip is at ``tip`` and q[hold] = hold_value (Newton on q)."""
    q = np.array(model.mech.q_star if q_guess is None else q_guess, float)
    q[hold] = hold_value
    free = [i for i in range(model.n_q) if i != hold]
    for _ in range(50):
        st, J = tip_jacobian(model, q)
        r = model.kin.point(st.z, model.tip_link, model.tip_s) - tip
        if np.max(np.abs(r)) < tol:
            return q
        q[free] -= np.linalg.solve(J[:, free], r)
    raise RuntimeError(f"inverse kinematics did not converge for tip {tip}")


def _model_fingerprint(model: FullModel, q: np.ndarray) -> tuple:
    """What the reference motion depends on, as numbers: the model's matrices and tip at ``q``
    (geometry, masses, stiffness, closure all enter them) and its tip definition.  Evaluated on
    a copy: the model's loop-closure warm start (and so the last bits of what it computes next)
    stays as the caller left it."""
    model = copy.deepcopy(model)
    qd = np.full(model.n_q, 0.1)
    M, C, K, F = model.matrices(q, qd)
    return (model.n_q, model.n, model.tip_link, float(model.tip_s), M, C, K, F, rigid_tip(model, q))


class ReferenceMotion:
    """Semicircle reference: joint trajectories and rigid computed torques (Figs. 3, 4)."""

    def __init__(self, model: FullModel, radius: float = 0.15, duration: float = 3.0,
                 hold: int = 2, dt_grid: float = 1e-3, q_star: np.ndarray | None = None):
        if not (radius > 0 and duration > 0 and dt_grid > 0):
            raise ValueError("radius, duration and dt_grid must be positive")
        self.model = model
        self.q_star = np.array(model.mech.q_star if q_star is None else q_star, float)
        self.duration = duration
        apex = rigid_tip(model, self.q_star)
        self.path = Semicircle(apex - np.array([0.0, radius]), radius, duration)
        self.hold, self.hold_value = hold, self.q_star[hold]
        n = int(round(duration / dt_grid)) + 1
        self.t = np.linspace(0.0, duration, n)
        # the grid is the same numbers for the same model and motion: computed once per
        # machine (flexobs_core.cache; ~2.7 s for the six-bar), loaded bit for bit after
        key = ("ReferenceMotion", _model_fingerprint(model, self.q_star), radius, duration, hold,
               dt_grid, self.q_star)
        g = cached_arrays("reference-motion", key, lambda: self._solve_grid(n, hold))
        self.Q, self.Qd, self.Qdd, self.Tau = g["Q"], g["Qd"], g["Qdd"], g["Tau"]
        #: condition numbers of the task Jacobian [J_tip; e_hold] and of Phi_z along the grid
        self.cond_task, self.cond_closure = g["cond_task"], g["cond_closure"]
        Q, Qd, Tau = self.Q, self.Qd, self.Tau
        self._sq = CubicSpline(self.t, Q)
        self._sqd = CubicSpline(self.t, Qd)
        self._stau = CubicSpline(self.t, Tau)

    def _solve_grid(self, n: int, hold: int) -> dict[str, np.ndarray]:
        """IK along the path, joint rates/accelerations and rigid computed torques on the grid."""
        model = self.model
        nq = model.n_q
        Q, Qd, Qdd, Tau = (np.zeros((n, nq)) for _ in range(4))
        cond_task, cond_closure = np.zeros(n), np.zeros(n)
        # march backwards from the apex to the start, then forward: stays on the q* branch
        order = list(range(n // 2, -1, -1)) + list(range(n // 2 + 1, n))
        q = self.q_star.copy()
        for k in order:
            if k == n // 2 + 1:
                q = Q[n // 2].copy()
            p, v, a = self.path(self.t[k])
            q = inverse_kinematics(model, p, self.hold_value, hold, q)
            st, J = tip_jacobian(model, q)
            Jt = np.vstack([J, np.eye(nq)[hold]])
            cond_task[k], cond_closure[k] = np.linalg.cond(Jt), np.linalg.cond(st.Phi_z)
            qd = np.linalg.solve(Jt, np.r_[v, 0.0])
            st = model.kin.state(q)
            qdd = np.linalg.solve(Jt, np.r_[a - tip_convective(model, st, qd), 0.0])
            M, C, _, F = model.matrices(q, qd)
            Tau[k] = np.linalg.solve(F[:nq], M[:nq, :nq] @ qdd + C[:nq, :nq] @ qd)
            Q[k], Qd[k], Qdd[k] = q, qd, qdd
        return {"Q": Q, "Qd": Qd, "Qdd": Qdd, "Tau": Tau, "cond_task": cond_task,
                "cond_closure": cond_closure}

    def q(self, t):
        return self._sq(np.clip(t, 0, self.duration))

    def qd(self, t):
        return self._sqd(np.clip(t, 0, self.duration)) * (0 <= t <= self.duration)

    def torque(self, t: float) -> np.ndarray:
        """Computed torque at t; after the motion the rest torque (zero for a horizontal plane)."""
        if t >= self.duration:
            return self.Tau[-1].copy()
        return self._stau(max(t, 0.0))

    def tip(self, t: float) -> np.ndarray:
        return self.path(min(max(t, 0.0), self.duration))[0]
