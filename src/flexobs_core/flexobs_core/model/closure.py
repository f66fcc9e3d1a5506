"""The loop closure of eq. 1, Phi(z, q) = 0: the one numpy implementation (reference of the
compiled twin ``kernels/closure_kernels.py``), used by ``Kinematics`` (full model) and by the
reduced model.

Link coordinates z = [x_l, y_l, theta_l] per link ((x, y) = the link's first point).
Constraints (method notes sec. 2):
- revolute joint between links a, b at point P:  x_a + R(th_a)[s_a, 0] - x_b - R(th_b)[s_b, 0] = 0;
- ground joint: x_l + R(th_l)[s, 0] - P_ground = 0;
- ERLS coordinate k (driver): th_l - q_k = 0  (absolute) or th_l - th_ref - q_k = 0 (relative).
Z = dz/dq = Phi_z^{-1} E; the second derivative z_qq[a, b] = Phi_z^{-1} c(za, zb) (convective).

The solve, step for step as its compiled twin: from the last solution (the warm start), in
continuation sub-steps of at most 0.2 rad (at most MAX_CONTINUATION of them); while the warm
start has first order (Z and Phi_z at its solution) each sub-step starts from the prediction
z + Z dq and (``chord``, LoopClosure) runs up to 4 chord iterations with that Phi_z (while the
residual is below 1e-3), then Newton to max |Phi| < tol (accepted up to 1e3 tol after max_iter
iterations).
"""
from __future__ import annotations

import math

import numpy as np

# the solve's constants, one definition for both backends: largest continuation sub-step (rad),
# most sub-steps, chord iterations before Newton and the residual they start below
from flexobs_core.kernels.closure_kernels import CHORD_ITER, CHORD_RES, MAX_CONTINUATION, STEP
from flexobs_core.model.mechanism import Mechanism

__all__ = ["CHORD_ITER", "CHORD_RES", "MAX_CONTINUATION", "STEP", "KinematicsError", "LoopClosure"]


class KinematicsError(RuntimeError):
    """Loop closure failed (singular or unreachable configuration)."""


class LoopClosure:
    """Phi(z, q) = 0 of a validated Mechanism, its Jacobians and a warm-started solve.

    ``chord``: run the chord iterations (module docstring) before Newton.  They save LU
    factorisations but stop at the tolerance with an error (<= ~tol) that depends on where
    the warm start was; Newton from the prediction ends far below it (quadratic convergence),
    so the solution hardly depends on the solve's history.  A caller that differentiates the
    closure numerically (the observer: A's q columns by forward differences of 1e-7, which
    would amplify a 1e-12 history-dependent error to 1e-5) uses ``chord=False``."""

    def __init__(self, mech: Mechanism, chord: bool = True):
        self.chord = bool(chord)
        L = len(mech.links)
        self.n_z, self.n_q = 3 * L, mech.n_q
        # joint constraint terms: term t = (pair, link, s, sign), pair p = rows 2p, 2p+1
        tp, tl, ts, tg, consts = [], [], [], [], []
        for j in mech.joints:
            lks = [mech.link_index(n) for n in j.links]
            ss = [mech.links[i].point_s[j.point] for i in lks]
            others = [None] if j.ground else range(1, len(lks))
            for i in others:
                p = len(consts)
                tp.append(p)
                tl.append(lks[0])
                ts.append(ss[0])
                tg.append(1.0)
                if i is None:
                    consts.append(-np.asarray(mech.points[j.point], float))
                else:
                    tp.append(p)
                    tl.append(lks[i])
                    ts.append(ss[i])
                    tg.append(-1.0)
                    consts.append(np.zeros(2))
        self.n_pairs = len(consts)
        self.t_pair, self.t_link = np.array(tp, np.int64), np.array(tl, np.int64)
        self.t_s, self.t_sign = np.array(ts, float), np.array(tg, float)
        self.const = np.array(consts, float).reshape(-1)
        self.drv_link = np.array([mech.link_index(c.link) for c in mech.coordinates], np.int64)
        self.drv_ref = np.array([mech.link_index(c.relative_to) if c.relative_to else -1
                                 for c in mech.coordinates], np.int64)
        n_rows = 2 * self.n_pairs + self.n_q
        if n_rows != self.n_z:
            raise KinematicsError(f"closure has {n_rows} equations for {self.n_z} link coordinates")
        # scatter of the terms onto their pair (<= 2 terms a row); E = dPhi/dq (-1 on drivers)
        self._scatter = np.zeros((self.n_pairs, len(tp)))
        self._scatter[self.t_pair, np.arange(len(tp))] = 1.0
        self.E = np.zeros((self.n_z, self.n_q))
        self.E[2 * self.n_pairs + np.arange(self.n_q), np.arange(self.n_q)] = 1.0
        # reference assembly from the points; the points give angles in (-pi, pi]: each driven
        # link's angle goes on the 2 pi branch nearest q* (q3* = 3 pi / 2 of the six-bar), so
        # the first solve does not walk the long way round
        z = np.zeros(self.n_z)
        for i, lk in enumerate(mech.links):
            z[3 * i: 3 * i + 2] = mech.points[lk.points[0]]
            z[3 * i + 2] = lk.angle0
        for k in range(self.n_q):
            z[3 * self.drv_link[k] + 2] += 2 * np.pi * np.round(
                (mech.q_star[k] - self.q_of_z(z)[k]) / (2 * np.pi))
        self.z_ref = z
        self.reset()

    # ------------------------------------------------------------ equations
    def kernel_fields(self) -> tuple[list, list]:
        """(int arrays, float arrays) of the compiled twin's structure ``cs``:
        [t_pair, t_link, drv_link, drv_ref], [t_s, t_sign, const]."""
        return [self.t_pair, self.t_link, self.drv_link, self.drv_ref], [self.t_s, self.t_sign,
                                                                          self.const]

    def q_of_z(self, z: np.ndarray) -> np.ndarray:
        th = z[2::3]
        q = th[self.drv_link].copy()
        rel = self.drv_ref >= 0
        q[rel] -= th[self.drv_ref[rel]]
        return q

    def residual(self, z: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Phi(z, q) (n_z): joint pairs (x, y rows), then the drivers."""
        th = z[2::3]
        ln, s, sg = self.t_link, self.t_s, self.t_sign
        px = sg * (z[3 * ln] + s * np.cos(th[ln]))
        py = sg * (z[3 * ln + 1] + s * np.sin(th[ln]))
        r = np.empty(self.n_z)
        r[0: 2 * self.n_pairs: 2] = self._scatter @ px
        r[1: 2 * self.n_pairs: 2] = self._scatter @ py
        r[: 2 * self.n_pairs] += self.const
        r[2 * self.n_pairs:] = self.q_of_z(z) - q
        return r

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        """Phi_z (n_z x n_z)."""
        th = z[2::3]
        ln, s, sg, p = self.t_link, self.t_s, self.t_sign, self.t_pair
        J = np.zeros((self.n_z, self.n_z))
        # (pair, link) is unique per term (a pair joins two different links): no duplicates
        J[2 * p, 3 * ln] += sg
        J[2 * p + 1, 3 * ln + 1] += sg
        J[2 * p, 3 * ln + 2] += -sg * s * np.sin(th[ln])
        J[2 * p + 1, 3 * ln + 2] += sg * s * np.cos(th[ln])
        rows = 2 * self.n_pairs + np.arange(self.n_q)
        J[rows, 3 * self.drv_link + 2] = 1.0
        rel = self.drv_ref >= 0
        J[rows[rel], 3 * self.drv_ref[rel] + 2] = -1.0
        return J

    def first_order(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Phi_z, Z = dz/dq = Phi_z^{-1} E) at a solution z."""
        Pz = self.jacobian(z)
        return Pz, self._lin_solve(Pz, self.E, z)

    def convective(self, z: np.ndarray, Phi_z: np.ndarray, za: np.ndarray,
                   zb: np.ndarray) -> np.ndarray:
        """Phi_z^{-1} c(za, zb): the second derivative z_qq[a, b] for link rates za, zb
        (vectors (n_z,) or columns (n_z, m))."""
        th = z[2::3][self.t_link]
        w = za[2::3][self.t_link] * zb[2::3][self.t_link]
        f = self.t_sign * self.t_s
        if w.ndim == 2:
            th, f = th[:, None], f[:, None]
        c = np.zeros((self.n_z,) + w.shape[1:])
        c[0: 2 * self.n_pairs: 2] = self._scatter @ (f * np.cos(th) * w)
        c[1: 2 * self.n_pairs: 2] = self._scatter @ (f * np.sin(th) * w)
        return np.linalg.solve(Phi_z, c)

    # ------------------------------------------------------------ solve
    def reset(self, q: np.ndarray | None = None, z: np.ndarray | None = None) -> None:
        """Warm start at the solution (q, z) (default: the reference assembly), no first order."""
        self._z = np.array(self.z_ref if z is None else z, float)
        self._q = self.q_of_z(self._z) if q is None else np.array(q, float)
        self._Z = self._Pz = None

    @property
    def warm(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, z) of the warm start (copies)."""
        return self._q.copy(), self._z.copy()

    def solve(self, q: np.ndarray, z_guess: np.ndarray | None = None, tol: float = 1e-12,
              max_iter: int = 30, first_order: bool = False):
        """z with Phi(z, q) = 0, from the warm start (module docstring) or by Newton from
        z_guess; the solution becomes the warm start.  With ``first_order``: (z, Phi_z, Z)."""
        q = np.asarray(q, float)
        if q.shape != (self.n_q,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be {self.n_q} finite values, got {q!r}")
        if z_guess is not None:
            z = np.array(z_guess, float)
            if z.shape != (self.n_z,):
                raise ValueError(f"z_guess must have shape ({self.n_z},), got {z.shape}")
            z = self._newton(q, z, tol, max_iter)
        else:
            z = self._continue(q, tol, max_iter)
        if not first_order:
            self._z, self._q, self._Z, self._Pz = z, q.copy(), None, None
            return z
        Pz, Z = self.first_order(z)
        self._z, self._q, self._Z, self._Pz = z, q.copy(), Z, Pz
        return z, Pz, Z

    def _continue(self, q, tol, max_iter):
        q0, z = self._q, self._z.copy()
        dq = q - q0
        nsub = min(MAX_CONTINUATION, max(1, int(math.ceil(min(np.max(np.abs(dq)), 1e6) / STEP))))
        qp, Zp, Pp = q0, self._Z, self._Pz
        for k in range(1, nsub + 1):
            qk = q if k == nsub else q0 + dq * k / nsub
            done = False
            if Zp is not None:
                z = z + Zp @ (qk - qp)
                if self.chord:
                    done, z = self._chord(qk, z, Pp, tol)
            if not done:
                z = self._newton(qk, z, tol, max_iter)
            if k < nsub:      # first order at this sub-step: the next one's prediction, chord
                try:
                    Pp, Zp = self.first_order(z)
                except KinematicsError:
                    Pp = Zp = None
                qp = qk
        return z

    def _chord(self, q, z, Pz, tol):
        for _ in range(CHORD_ITER):
            r = self.residual(z, q)
            res = np.max(np.abs(r))
            if res < tol:
                return True, z
            if not res < CHORD_RES:
                return False, z
            z = z - np.linalg.solve(Pz, r)
        return False, z

    def _newton(self, q, z, tol, max_iter):
        for _ in range(max_iter):
            r = self.residual(z, q)
            if np.max(np.abs(r)) < tol:
                return z
            z = z - self._lin_solve(self.jacobian(z), r, q)
        res = np.max(np.abs(self.residual(z, q)))
        if res < 1e3 * tol:
            return z
        raise KinematicsError(f"loop closure did not converge at q={q} (residual {res:.2e})")

    @staticmethod
    def _lin_solve(A, b, where):
        try:
            return np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            raise KinematicsError(f"loop closure: singular closure Jacobian Phi_z at {where}") \
                from None
