"""ERLS (rigid-link) kinematics: loop closure, S(q), S_dot, tip forward/inverse kinematics.

Link coordinates z = [x_l, y_l, theta_l] per link ((x, y) = the link's first point).
Constraints Phi(z, q) = 0 (method notes sec. 2):
- revolute joint between links a, b at point P:  x_a + R(th_a)[s_a, 0] - x_b - R(th_b)[s_b, 0] = 0;
- ground joint: x_l + R(th_l)[s, 0] - P_ground = 0;
- ERLS coordinate k (driver): th_l - q_k = 0  (absolute) or th_l - th_ref - q_k = 0 (relative).
Newton solves Phi(z, q) = 0; Z = dz/dq = Phi_z^{-1} E; nodal rigid positions
b = [x_n, y_n, theta_n], S = db/dq = D Z with D = db/dz; the second derivative is the
symmetric bilinear form Gamma(a, b) = sum_ij d2b/dq_i dq_j a_i b_j, from which
S_dot q_dot = Gamma(q_dot, q_dot) and S_dot[:, i] = Gamma(e_i, q_dot).

Backends: ``backend="numpy"`` is the reference written with small dense arrays;
``"numba"`` runs the closure (Newton), Z, S and S_dot through the kernels of
``fast_kernels`` (same results to round-off).  The default (``None``) is numba when it is
importable, unless the environment variable FLEXOBS_BACKEND says otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexobs_core.kernels import fast_kernels as fk
from flexobs_core.kernels.jit import resolve_backend
from flexobs_core.model.mechanism import Mechanism

#: most continuation substeps of one closure solve (``Kinematics.solve``)
MAX_CONTINUATION = 64


class KinematicsError(RuntimeError):
    """Loop closure failed (singular or unreachable configuration)."""


@dataclass
class KinState:
    """Rigid kinematic state at q: z, Z = dz/dq, S = db/dq and Phi_z."""

    q: np.ndarray
    z: np.ndarray
    Z: np.ndarray
    S: np.ndarray
    Phi_z: np.ndarray


class Kinematics:
    """Loop-closure kinematics of a validated Mechanism (see module docstring)."""

    def __init__(self, mech: Mechanism, backend: str | None = None):
        self.mech = mech
        self.backend = resolve_backend(backend)
        L = len(mech.links)
        self.n_links = L
        self.n_z = 3 * L
        self.n_q = mech.n_q
        # joint constraint terms: for row pair r: list of (link, s, sign), and a constant
        pairs, consts = [], []
        for j in mech.joints:
            lks = [mech.link_index(n) for n in j.links]
            ss = [mech.links[i].point_s[j.point] for i in lks]
            if j.ground:
                pairs.append([(lks[0], ss[0], 1.0)])
                consts.append(-mech.points[j.point])
            else:
                for i in range(1, len(lks)):
                    pairs.append([(lks[0], ss[0], 1.0), (lks[i], ss[i], -1.0)])
                    consts.append(np.zeros(2))
        self.n_pairs = len(pairs)
        # flatten terms: term t belongs to pair p (rows 2p, 2p+1)
        self._t_pair = np.array([p for p, terms in enumerate(pairs) for _ in terms], np.int64)
        self._t_link = np.array([t[0] for terms in pairs for t in terms], np.int64)
        self._t_s = np.array([t[1] for terms in pairs for t in terms], float)
        self._t_sign = np.array([t[2] for terms in pairs for t in terms], float)
        self._const = np.array(consts, float).reshape(-1)
        # drivers
        self._drv_link = np.array([mech.link_index(c.link) for c in mech.coordinates], np.int64)
        self._drv_ref = np.array([mech.link_index(c.relative_to) if c.relative_to else -1
                                  for c in mech.coordinates], np.int64)
        # scatter of the terms onto their pair (replaces np.add.at): 0/1, <= 2 terms a row
        self._scatter = np.zeros((self.n_pairs, len(self._t_pair)))
        self._scatter[self._t_pair, np.arange(len(self._t_pair))] = 1.0
        n_rows = 2 * self.n_pairs + self.n_q
        if n_rows != self.n_z:
            raise KinematicsError(f"closure has {n_rows} equations for {self.n_z} link coordinates")
        self.E = np.zeros((self.n_z, self.n_q))
        self.E[2 * self.n_pairs + np.arange(self.n_q), np.arange(self.n_q)] = 1.0
        # nodes
        self.node_link = np.ascontiguousarray(mech.node_link, np.int64)
        self.node_s = np.ascontiguousarray(mech.node_s, float)
        N = mech.n_nodes
        self.n_nodes = N
        # reference assembly from the points
        z0 = np.zeros(self.n_z)
        for i, lk in enumerate(mech.links):
            z0[3 * i: 3 * i + 2] = mech.points[lk.points[0]]
            z0[3 * i + 2] = lk.angle0
        # the points give angles in (-pi, pi]; put each absolutely driven link's angle on the
        # 2 pi branch nearest q* so the first solve does not walk the long way round
        for k, c in enumerate(mech.coordinates):
            if c.relative_to is None:
                i = mech.link_index(c.link)
                z0[3 * i + 2] += 2 * np.pi * np.round((mech.q_star[k] - z0[3 * i + 2]) / (2 * np.pi))
        self.z_ref = z0
        self._last: KinState | None = None
        self._last_key: bytes | None = None
        if self.backend == "numba":
            # warm start updated in place by the kernels; _last_q/_last_z are views into it
            self._warm = np.zeros(fk.warm_size(self.n_q, self.n_z))
            self._warm_piv = np.zeros(self.n_z, np.int64)
            self._last_q = self._warm[1: 1 + self.n_q]
            self._last_z = self._warm[1 + self.n_q: 1 + self.n_q + self.n_z]
            self._last_q[:] = self.q_of_z(z0)
            self._last_z[:] = z0
        else:
            self._last_z = z0.copy()
            self._last_q = self.q_of_z(z0)
        # structure pack of the numba kernels (fast_kernels.KIN_INTS / KIN_FLOATS order)
        self._pack = fk.pack([self._t_pair, self._t_link, self._drv_link, self._drv_ref,
                              self.node_link], [self._t_s, self._t_sign, self._const, self.node_s])

    # ------------------------------------------------------------ closure
    def q_of_z(self, z: np.ndarray) -> np.ndarray:
        th = z[2::3]
        q = th[self._drv_link].copy()
        rel = self._drv_ref >= 0
        q[rel] -= th[self._drv_ref[rel]]
        return q

    def residual(self, z: np.ndarray, q: np.ndarray) -> np.ndarray:
        th = z[2::3]
        ln, s, sg = self._t_link, self._t_s, self._t_sign
        c, sn = np.cos(th[ln]), np.sin(th[ln])
        px = sg * (z[3 * ln] + s * c)
        py = sg * (z[3 * ln + 1] + s * sn)
        r = np.zeros(self.n_z)
        jr = np.empty(2 * self.n_pairs)
        jr[0::2] = self._scatter @ px
        jr[1::2] = self._scatter @ py
        r[: 2 * self.n_pairs] = jr + self._const
        r[2 * self.n_pairs:] = self.q_of_z(z) - q
        return r

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        """Phi_z (n_z x n_z)."""
        th = z[2::3]
        ln, s, sg, p = self._t_link, self._t_s, self._t_sign, self._t_pair
        J = np.zeros((self.n_z, self.n_z))
        J[2 * p, 3 * ln] += sg
        J[2 * p + 1, 3 * ln + 1] += sg
        # (pair, link) is unique per term (a pair joins two different links): no duplicates
        J[2 * p, 3 * ln + 2] += -sg * s * np.sin(th[ln])
        J[2 * p + 1, 3 * ln + 2] += sg * s * np.cos(th[ln])
        rows = 2 * self.n_pairs + np.arange(self.n_q)
        J[rows, 3 * self._drv_link + 2] = 1.0
        rel = self._drv_ref >= 0
        J[rows[rel], 3 * self._drv_ref[rel] + 2] = -1.0
        return J

    def solve(self, q: np.ndarray, z_guess: np.ndarray | None = None, tol: float = 1e-12,
              max_iter: int = 30) -> np.ndarray:
        """Newton solution of Phi(z, q) = 0, continued from the last solution."""
        q = np.asarray(q, float)
        if q.shape != (self.n_q,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be {self.n_q} finite values, got {q!r}")
        if self.backend == "numba":
            z, _, _, _ = self._solve_numba(q, z_guess, tol, max_iter, first_order=False)
            return z
        if z_guess is None:
            dq = q - self._last_q
            # continuation in steps of <= 0.2 rad, at most MAX_CONTINUATION of them: a jump of
            # more than 12.8 rad (a diverged state) fails in bounded time, not in ceil(|dq|/0.2)
            nsub = min(MAX_CONTINUATION, max(1, int(np.ceil(np.max(np.abs(dq)) / 0.2))))
            z = self._last_z.copy()
            for k in range(1, nsub + 1):
                z = self._newton(self._last_q + dq * k / nsub, z, tol, max_iter)
        else:
            z = self._newton(q, np.asarray(z_guess, float).copy(), tol, max_iter)
        self._last_z, self._last_q = z, q.copy()
        return z

    def _newton(self, q, z, tol, max_iter):
        for _ in range(max_iter):
            r = self.residual(z, q)
            if np.max(np.abs(r)) < tol:
                return z
            z = z - np.linalg.solve(self.jacobian(z), r)
        r = self.residual(z, q)
        if np.max(np.abs(r)) < 1e3 * tol:
            return z
        raise KinematicsError(f"loop closure did not converge at q={q} (residual {np.max(np.abs(r)):.2e})")

    def _solve_numba(self, q, z_guess, tol=1e-12, max_iter=30, first_order=True):
        """Closure (and Phi_z, Z, S) by the numba kernels; updates the warm start."""
        if q.shape != (self.n_q,):
            raise ValueError(f"q must be {self.n_q} finite values, got {q!r}")
        use_guess = z_guess is not None
        zg = np.ascontiguousarray(z_guess, float) if use_guess else q
        if use_guess and zg.shape != (self.n_z,):
            raise ValueError(f"z_guess must have shape ({self.n_z},), got {zg.shape}")
        if first_order:
            z, Pz, Z, S, status, res, qf = fk.kin_state(q, self._warm, self._warm_piv, zg,
                                                        use_guess, tol, max_iter, *self._pack)
        else:
            z, status, res, qf = fk.solve_closure(q, self._warm, self._warm_piv, zg, use_guess,
                                                  tol, max_iter, *self._pack)
            Pz = Z = S = None
        if status:
            self._raise(status, res, qf, q)
        return z, Pz, Z, S

    def _raise(self, status, res, qf, q):
        if status == fk.INVALID:
            raise ValueError(f"q must be {self.n_q} finite values, got {q!r}")
        if status == fk.SINGULAR:
            raise KinematicsError(f"loop closure: singular closure Jacobian Phi_z at q={qf}")
        raise KinematicsError(f"loop closure did not converge at q={qf} (residual {res:.2e})")

    # ------------------------------------------------------------ first order
    def state(self, q: np.ndarray, z_guess: np.ndarray | None = None) -> KinState:
        """Kinematic state at q: z, Z = dz/dq, S = db/dq (cached for repeated q)."""
        q = np.asarray(q, float)
        key = q.tobytes()
        if self._last is not None and key == self._last_key:
            return self._last
        if self.backend == "numba":
            z, Pz, Z, S = self._solve_numba(q, z_guess)
        else:
            z = self.solve(q, z_guess)
            Pz = self.jacobian(z)
            Z = np.linalg.solve(Pz, self.E)
            S = self.D(z) @ Z
        st = KinState(q.copy(), z, Z, S, Pz)
        self._last, self._last_key = st, key
        return st

    def D(self, z: np.ndarray) -> np.ndarray:
        """db/dz (3N x n_z): nodal rigid positions and rotations w.r.t. link coordinates."""
        th = z[2::3][self.node_link]
        N = self.n_nodes
        n = np.arange(N)
        ln = self.node_link
        D = np.zeros((3 * N, self.n_z))
        D[3 * n, 3 * ln] = 1.0
        D[3 * n + 1, 3 * ln + 1] = 1.0
        D[3 * n, 3 * ln + 2] = -self.node_s * np.sin(th)
        D[3 * n + 1, 3 * ln + 2] = self.node_s * np.cos(th)
        D[3 * n + 2, 3 * ln + 2] = 1.0
        return D

    def nodal_positions(self, z: np.ndarray) -> np.ndarray:
        """Rigid nodal vector b_r (3N): x, y, theta of every node."""
        th = z[2::3][self.node_link]
        b = np.empty(3 * self.n_nodes)
        b[0::3] = z[3 * self.node_link] + self.node_s * np.cos(th)
        b[1::3] = z[3 * self.node_link + 1] + self.node_s * np.sin(th)
        b[2::3] = th
        return b

    # ------------------------------------------------------------ second order
    def gamma_z(self, st: KinState, za: np.ndarray, zb: np.ndarray) -> np.ndarray:
        """Convective link accelerations: z_c(a, b) = Phi_z^{-1} c(za, zb) (columns allowed)."""
        th = st.z[2::3]
        ln, s, sg = self._t_link, self._t_s, self._t_sign
        wa = za[2::3][ln]
        wb = zb[2::3][ln]
        w = wa * wb
        ncol = w.shape[1] if w.ndim == 2 else None
        c = np.zeros((self.n_z,) + ((ncol,) if ncol else ()))
        cth, sth = np.cos(th[ln]), np.sin(th[ln])
        if ncol:
            cth, sth, s_, sg_ = cth[:, None], sth[:, None], s[:, None], sg[:, None]
        else:
            s_, sg_ = s, sg
        c[0: 2 * self.n_pairs: 2] = self._scatter @ (sg_ * s_ * cth * w)
        c[1: 2 * self.n_pairs: 2] = self._scatter @ (sg_ * s_ * sth * w)
        return np.linalg.solve(st.Phi_z, c)

    def gamma_b(self, st: KinState, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Gamma(a, b) = sum d2 b/dq_i dq_j a_i b_j for nodal dofs (3N,) or (3N, k)."""
        za, zb = st.Z @ a, st.Z @ b
        zc = self.gamma_z(st, za, zb)
        out = self.D(st.z) @ zc
        th = st.z[2::3][self.node_link]
        wa, wb = za[2::3][self.node_link], zb[2::3][self.node_link]
        w = wa * wb
        if w.ndim == 2:
            out[0::3] -= (self.node_s * np.cos(th))[:, None] * w
            out[1::3] -= (self.node_s * np.sin(th))[:, None] * w
        else:
            out[0::3] -= self.node_s * np.cos(th) * w
            out[1::3] -= self.node_s * np.sin(th) * w
        return out

    def Sdot_qdot(self, st: KinState, qd: np.ndarray) -> np.ndarray:
        """Convective nodal acceleration S_dot q_dot (3N)."""
        if self.backend == "numba":
            qd = self._vec(qd)
            return fk.gamma_b_global(st.z, st.Phi_z, st.Z, qd.reshape(-1, 1), qd,
                                     *self._pack)[:, 0]
        return self.gamma_b(st, qd, qd)

    def Sdot(self, st: KinState, qd: np.ndarray) -> np.ndarray:
        """Time derivative of S (3N x n_q): column i = Gamma(e_i, q_dot)."""
        if self.backend == "numba":
            return fk.gamma_b_global(st.z, st.Phi_z, st.Z, np.eye(self.n_q), self._vec(qd),
                                     *self._pack)
        return self.gamma_b(st, np.eye(self.n_q), np.repeat(qd[:, None], self.n_q, axis=1))

    def _vec(self, qd) -> np.ndarray:
        qd = np.ascontiguousarray(qd, float)
        if qd.shape != (self.n_q,):
            raise ValueError(f"q_dot must have shape ({self.n_q},), got {qd.shape}")
        return qd

    # ------------------------------------------------------------ points
    def point(self, z: np.ndarray, link: int, s: float) -> np.ndarray:
        th = z[3 * link + 2]
        return z[3 * link: 3 * link + 2] + s * np.array([np.cos(th), np.sin(th)])

    def point_Dz(self, z: np.ndarray, link: int, s: float) -> np.ndarray:
        """d point / dz (2 x n_z)."""
        th = z[3 * link + 2]
        out = np.zeros((2, self.n_z))
        out[:, 3 * link: 3 * link + 2] = np.eye(2)
        out[:, 3 * link + 2] = s * np.array([-np.sin(th), np.cos(th)])
        return out

    def link_angles(self, z: np.ndarray) -> np.ndarray:
        return z[2::3].copy()
