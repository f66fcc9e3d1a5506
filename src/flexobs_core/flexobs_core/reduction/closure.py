"""The reduced model's loop closure (paper sec. 2.1, eq. 1's constraint Phi(z, q) = 0) on link
coordinates z = [x_l, y_l, theta_l]: Newton warm-started from the last solution by the
first-order prediction z + Z dq; Z = dz/dq and its time derivative for eq. 7's S_dot terms.
Its compiled twin is ``kernels.reduction_kernels.closure``."""
from __future__ import annotations

import math

import numpy as np

from flexobs_core.model.mechanism import Mechanism
from flexobs_core.reduction import ReductionError


# --------------------------------------------------------------------------- closure
class LinkClosure:
    """Loop closure Phi(z, q) = 0 on link coordinates z = [x_l, y_l, theta_l] (kinematics.py).

    The same equations as ``Kinematics`` (joint pairs, ground pins, drivers), in a lean form
    for the reduced model: Newton warm-started from the last solution by the first-order
    prediction z + Z dq; returns z, Z = dz/dq; ``zdot_q`` gives Z_dot = d/dt Z.
    """

    def __init__(self, mech: Mechanism, z_ref: np.ndarray):
        L = len(mech.links)
        self.n_z, self.n_q = 3 * L, mech.n_q
        tl, ts, tg, tp, const = [], [], [], [], []
        p = 0
        for j in mech.joints:
            lks = [mech.link_index(n) for n in j.links]
            ss = [mech.links[i].point_s[j.point] for i in lks]
            if j.ground:
                tl.append(lks[0])
                ts.append(ss[0])
                tg.append(1.0)
                tp.append(p)
                const.append(-mech.points[j.point])
                p += 1
            else:
                for i in range(1, len(lks)):
                    tl += [lks[0], lks[i]]
                    ts += [ss[0], ss[i]]
                    tg += [1.0, -1.0]
                    tp += [p, p]
                    const.append(np.zeros(2))
                    p += 1
        self.n_pairs = p
        self.tl, self.ts, self.tg = np.array(tl), np.array(ts), np.array(tg)
        self.tp = np.array(tp)
        self.A = np.zeros((p, len(tl)))        # pair <- term incidence
        self.A[self.tp, np.arange(len(tl))] = 1.0
        self.const = np.array(const).reshape(p, 2)
        self.drv = np.array([mech.link_index(c.link) for c in mech.coordinates])
        self.ref = np.array([mech.link_index(c.relative_to) if c.relative_to else -1
                             for c in mech.coordinates])
        if 2 * p + self.n_q != self.n_z:
            raise ReductionError(f"closure has {2 * p + self.n_q} equations for {self.n_z} unknowns")
        J0 = np.zeros((self.n_z, self.n_z))
        np.add.at(J0, (2 * self.tp, 3 * self.tl), self.tg)
        np.add.at(J0, (2 * self.tp + 1, 3 * self.tl + 1), self.tg)
        rows = 2 * p + np.arange(self.n_q)
        J0[rows, 3 * self.drv + 2] = 1.0
        rel = self.ref >= 0
        J0[rows[rel], 3 * self.ref[rel] + 2] = -1.0
        self.J0 = J0
        self.drv_rows = rows
        self._unique = len({(a, b) for a, b in zip(self.tp, self.tl, strict=True)}) == len(tl)
        # start from the reference assembly, its driven angles unwrapped towards q* (the
        # points give angles in (-pi, pi]; q* may lie a turn away, e.g. q3* = 3 pi / 2)
        z = np.array(z_ref, float)
        for k in range(self.n_q):
            turn = 2 * np.pi * np.round((mech.q_star[k] - self.q_of_z(z)[k]) / (2 * np.pi))
            z[3 * self.drv[k] + 2] += turn
        self._z = z
        self._q = self.q_of_z(z)
        self._Z = None
        self.z0, self.q0 = self._z.copy(), self._q.copy()

    def q_of_z(self, z):
        th = z[2::3]
        q = th[self.drv].copy()
        rel = self.ref >= 0
        q[rel] -= th[self.ref[rel]]
        return q

    def residual(self, z, q):
        th = z[2::3][self.tl]
        s = self.ts * self.tg
        px = self.A @ (self.tg * z[3 * self.tl] + s * np.cos(th)) + self.const[:, 0]
        py = self.A @ (self.tg * z[3 * self.tl + 1] + s * np.sin(th)) + self.const[:, 1]
        r = np.empty(self.n_z)
        r[0: 2 * self.n_pairs: 2] = px
        r[1: 2 * self.n_pairs: 2] = py
        r[2 * self.n_pairs:] = self.q_of_z(z) - q
        return r

    def jacobian(self, z):
        th = z[2::3][self.tl]
        s = self.ts * self.tg
        J = self.J0.copy()
        if self._unique:
            J[2 * self.tp, 3 * self.tl + 2] = -s * np.sin(th)
            J[2 * self.tp + 1, 3 * self.tl + 2] = s * np.cos(th)
        else:
            np.add.at(J, (2 * self.tp, 3 * self.tl + 2), -s * np.sin(th))
            np.add.at(J, (2 * self.tp + 1, 3 * self.tl + 2), s * np.cos(th))
        return J

    def _newton(self, q, z, tol, max_iter):
        for _ in range(max_iter):
            r = self.residual(z, q)
            if np.max(np.abs(r)) < tol:
                return z, True
            z = z - np.linalg.solve(self.jacobian(z), r)
        return z, np.max(np.abs(self.residual(z, q))) < 1e3 * tol

    def solve(self, q, tol=1e-12, max_iter=30):
        """(z, Z, J) at q: J = Phi_z."""
        dq = q - self._q
        step = np.max(np.abs(dq))
        nsub = max(1, int(math.ceil(step / 0.2)))
        z, q0 = self._z, self._q
        for k in range(1, nsub + 1):
            qk = q0 + dq * (k / nsub)
            zg = z if self._Z is None else z + self._Z @ (qk - self._q)
            z, ok = self._newton(qk, zg, tol, max_iter)
            if not ok:
                raise ReductionError(f"loop closure did not converge at q={qk}")
            if nsub > 1:
                J = self.jacobian(z)
                self._Z = np.linalg.solve(J, np.eye(self.n_z)[:, self.drv_rows])
                self._z, self._q = z, qk
        J = self.jacobian(z)
        Z = np.linalg.solve(J, np.eye(self.n_z)[:, self.drv_rows])
        self._z, self._q, self._Z = z, np.array(q, float), Z
        return z, Z, J

    def convective(self, z, J, za, zb):
        """Phi_z^{-1} c(za, zb): second derivative z_qq[a, b] for link rates za, zb (columns)."""
        th = z[2::3][self.tl]
        w = za[2::3][self.tl] * zb[2::3][self.tl]
        s = (self.ts * self.tg)[:, None]
        c = np.zeros((self.n_z, w.shape[1]))
        c[0: 2 * self.n_pairs: 2] = self.A @ (s * np.cos(th)[:, None] * w)
        c[1: 2 * self.n_pairs: 2] = self.A @ (s * np.sin(th)[:, None] * w)
        return np.linalg.solve(J, c)
