"""ERLS (rigid-link) kinematics: loop closure, S(q), S_dot, tip forward/inverse kinematics.

The loop closure Phi(z, q) = 0 (eq. 1) and its Jacobians are ``model/closure.py``
(``LoopClosure``, the one numpy implementation; its compiled twin ``kernels/closure_kernels``).
On top of it: nodal rigid positions b = [x_n, y_n, theta_n], S = db/dq = D Z with
D = db/dz; the second derivative is the symmetric bilinear form
Gamma(a, b) = sum_ij d2b/dq_i dq_j a_i b_j, from which S_dot q_dot = Gamma(q_dot, q_dot) and
S_dot[:, i] = Gamma(e_i, q_dot).

Backends: ``backend="numpy"`` is the reference written with small dense arrays;
``"numba"`` runs the closure, Z, S and S_dot through the kernels of ``fast_kernels`` /
``closure_kernels`` (same results to round-off, test_backend_agreement.py).  The backend is
bound once, at construction (``_solve``, ``_first``, ``_gamma``); the default (``None``) is
numba when it is importable, unless the environment variable FLEXOBS_BACKEND says otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexobs_core.kernels import closure_kernels as ck
from flexobs_core.kernels import fast_kernels as fk
from flexobs_core.kernels.jit import resolve_backend
from flexobs_core.model.closure import MAX_CONTINUATION, KinematicsError, LoopClosure
from flexobs_core.model.mechanism import Mechanism

__all__ = ["MAX_CONTINUATION", "KinState", "Kinematics", "KinematicsError"]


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
        self.closure = LoopClosure(mech)
        self.n_links = len(mech.links)
        self.n_z, self.n_q = self.closure.n_z, self.closure.n_q
        self.E = self.closure.E
        self.z_ref = self.closure.z_ref
        # nodes
        self.node_link = np.ascontiguousarray(mech.node_link, np.int64)
        self.node_s = np.ascontiguousarray(mech.node_s, float)
        self.n_nodes = mech.n_nodes
        self._last: KinState | None = None
        self._last_key: bytes | None = None
        ints, floats = self.closure.kernel_fields()
        # structure pack of the numba kernels (fast_kernels.KIN_INTS / KIN_FLOATS order)
        self._pack = fk.pack(ints + [self.node_link], floats + [self.node_s])
        if self.backend == "numba":
            # the compiled closure's warm start (closure_kernels.W), updated in place
            self._warm = ck.warm_init(self.closure.q_of_z(self.z_ref), self.z_ref)
            self._solve, self._first, self._gamma = self._solve_nb, self._first_nb, self._gamma_nb
        else:
            self._solve, self._first, self._gamma = self._solve_np, self._first_np, self._gamma_np

    # ------------------------------------------------------------ closure
    def q_of_z(self, z: np.ndarray) -> np.ndarray:
        return self.closure.q_of_z(z)

    def residual(self, z: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.closure.residual(z, q)

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        """Phi_z (n_z x n_z)."""
        return self.closure.jacobian(z)

    def solve(self, q: np.ndarray, z_guess: np.ndarray | None = None, tol: float = 1e-12,
              max_iter: int = 30) -> np.ndarray:
        """Solution z of Phi(z, q) = 0, continued from the last solution (LoopClosure.solve)."""
        return self._solve(self._q(q), z_guess, tol, max_iter)

    def _q(self, q) -> np.ndarray:
        """q as a float array of the right shape (finiteness: checked by the closure)."""
        q = np.ascontiguousarray(q, float)
        if q.shape != (self.n_q,):
            raise ValueError(f"q must be {self.n_q} finite values, got {q!r}")
        return q

    def _solve_np(self, q, z_guess, tol, max_iter):
        return self.closure.solve(q, z_guess, tol, max_iter)

    def _first_np(self, q, z_guess):
        z, Pz, Z = self.closure.solve(q, z_guess, first_order=True)
        return z, Pz, Z, self.D(z) @ Z

    def _guess(self, q, z_guess):
        if z_guess is None:
            return q, False
        zg = np.ascontiguousarray(z_guess, float)
        if zg.shape != (self.n_z,):
            raise ValueError(f"z_guess must have shape ({self.n_z},), got {zg.shape}")
        return zg, True

    def _solve_nb(self, q, z_guess, tol, max_iter):
        zg, use = self._guess(q, z_guess)
        z, status, res, qf = fk.solve_closure(q, self._warm, zg, use, tol, max_iter, *self._pack)
        if status:
            self._raise(status, res, qf, q)
        return z

    def _first_nb(self, q, z_guess):
        zg, use = self._guess(q, z_guess)
        z, Pz, Z, S, status, res, qf = fk.kin_state(q, self._warm, zg, use, 1e-12, 30,
                                                    *self._pack)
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
        z, Pz, Z, S = self._first(self._q(q), z_guess)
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
        return self.closure.convective(st.z, st.Phi_z, za, zb)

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
        qd = self._vec(qd)
        return self._gamma(st, qd[:, None], qd)[:, 0]

    def Sdot(self, st: KinState, qd: np.ndarray) -> np.ndarray:
        """Time derivative of S (3N x n_q): column i = Gamma(e_i, q_dot)."""
        return self._gamma(st, np.eye(self.n_q), self._vec(qd))

    def _gamma_np(self, st: KinState, a: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Gamma(a[:, i], q_dot) for the columns of a (3N x m)."""
        return self.gamma_b(st, a, np.repeat(qd[:, None], a.shape[1], axis=1))

    def _gamma_nb(self, st: KinState, a: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return fk.gamma_b_global(st.z, st.Phi_z, st.Z, np.ascontiguousarray(a), qd, *self._pack)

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
