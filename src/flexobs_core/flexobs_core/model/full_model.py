"""Full-order ERLS model of a planar flexible-link mechanism (paper eq. 2).

State x = [q; u] (n = n_q + n_u).  With the nodal vector b = r(q) + P u and the
matrix X = [S(q), P] (so that b_dot = X x_dot), eq. 2 reads

    M_bar = X^T M X,      K_bar = [[0, 0], [0, P^T K P]],
    C_bar = X^T [ M S_dot,  (2 M_G + C) P ],     F_bar tau = X^T A tau,

where M, K are the assembled consistent element matrices plus lumped masses (global
axes), K carrying the geometric stiffness of the rigid motion's axial forces when the
mechanism's ``geometric_stiffness`` is on (below), M_G = sum_l theta_dot_l T_l^T W_l T_l (beam.gyro_matrix), C = alpha M + beta K
(Rayleigh) and A maps actuator torques to nodal moments (+T on the driven link's node,
-T on the reaction link's node).  Because every node of a link rotates with the link
angle, M = T^T M_loc T with a *constant* block-diagonal M_loc; we rotate X instead
(X_loc = T X), so no element matrix is rotated at run time.

Geometric (centrifugal) stiffening (docs/geometric_stiffness.md; issue #21).  Element e of
a link carries the axial force N_e(q, q_dot) of the rigid motion's velocity loading: the
quasi-static response of the clamped ERLS structure (q held) to the nodal inertia forces of
the rigid motion's centripetal/convective acceleration S_dot q_dot (eq. G3),

    P_l^T K P_l u_s = -P_l^T M (T S_dot q_dot),    N_e = EA_e (u_s,b - u_s,a) / L_e,

(link axes; joint reactions of closed chains, lumped masses and the payload included), and
its bending dofs the geometric stiffness N_e G_e (beam.geometric_matrix, eqs. G1-G2):

    K_bar(q, q_dot) = diag(0, P_l^T (K + K_G(N(q, q_dot))) P_l)      (eq. G5).

This is the consistent first-order (in u) theory of Kane, Ryan & Banerjee (1987): N is
zeroth order in u, so the model stays linear in u.  Left out: the axial forces of the rigid
*acceleration* q_ddot and of the torques (a pinned link's tangential acceleration loads it
transversally, not axially; a coupler's base acceleration does load it: omitted, documented).
``geometric_stiffness: false`` in the file (or the argument) switches it off; at rest (q_dot
= 0, e.g. ``modes``) K_G = 0 exactly.  Both backends.  The reduced model (``reduction``, the
EKF's) has it as an option, off by default (``reduction.reduced_geometric``; ``ReducedModel(...,
geometric_stiffness=True)``): the plant has it, the observer by default not (for the six-bar
a relative change of 1e-6; why not by default: docs/geometric_stiffness.md).

Backends (``FullModel(..., backend=...)``): ``"numpy"`` is the reference implementation
below; ``"numba"`` evaluates ``matrices``/``accel`` (and the kinematics) with the kernels of
``fast_kernels`` — the same equations, exploiting that M_loc, K_loc, W_loc, D_loc are
banded and P is 0/1 — to round-off agreement.  Default ``None``: $FLEXOBS_BACKEND if set,
else numba when importable.  The numba path reads M_loc, K_loc, W_loc, D_loc, P and A_act
once at construction: after changing any of them in place call ``refresh()``.
"""
from __future__ import annotations

import numpy as np
from scipy import linalg as sla

from flexobs_core.kernels import fast_kernels as fk
from flexobs_core.kernels import model_kernels as mk
from flexobs_core.kernels import newmark_kernels as nk
from flexobs_core.model import beam
from flexobs_core.model.kinematics import Kinematics, KinematicsError, KinState
from flexobs_core.model.mechanism import Mechanism, load_mechanism


def rayleigh_coefficients(zeta: float, f1_hz: float, f2_hz: float) -> tuple[float, float]:
    """alpha, beta of C = alpha M + beta K giving damping ratio zeta at f1 and f2."""
    w1, w2 = 2 * np.pi * f1_hz, 2 * np.pi * f2_hz
    return 2 * zeta * w1 * w2 / (w1 + w2), 2 * zeta / (w1 + w2)


class FullModel:
    """Eq. 2 of the paper for a Mechanism: matrices, accelerations, energy, modes, outputs."""

    def __init__(self, mech: Mechanism | str | None = None, payload_factor: float = 1.0,
                 E_scale: float = 1.0, damping: bool = True, backend: str | None = None,
                 geometric_stiffness: bool | None = None):
        if mech is None or isinstance(mech, str):
            mech = load_mechanism(mech)
        if not np.isfinite(payload_factor) or payload_factor < 0:
            raise ValueError(f"payload_factor must be finite and >= 0, got {payload_factor}")
        if not np.isfinite(E_scale) or E_scale <= 0:
            raise ValueError(f"E_scale must be positive, got {E_scale}")
        self.mech = mech
        self.kin = Kinematics(mech, backend=backend)
        self.backend = self.kin.backend
        self.payload_factor = float(payload_factor)
        self.n_q, self.n_u = mech.n_q, mech.n_u
        self.n = self.n_q + self.n_u
        N = mech.n_nodes
        self.n_nodes = N
        Mloc = np.zeros((3 * N, 3 * N))
        Kloc = np.zeros((3 * N, 3 * N))
        Wloc = np.zeros((3 * N, 3 * N))
        self.elements = []  # (link index, node a, node b, L)
        #: geometric stiffening on (the file's ``geometric_stiffness``, else the argument)
        self.geometric_stiffness = bool(mech.geometric_stiffness if geometric_stiffness is None
                                        else geometric_stiffness)
        ge_nodes, ge_eal, ge_g = [], [], []
        for li, lk in enumerate(mech.links):
            A, I = lk.section()
            for k in range(len(lk.nodes) - 1):
                a, b = int(lk.nodes[k]), int(lk.nodes[k + 1])
                Le = float(lk.node_s[k + 1] - lk.node_s[k])
                idx = np.r_[3 * a: 3 * a + 3, 3 * b: 3 * b + 3]
                Mloc[np.ix_(idx, idx)] += beam.mass_matrix(lk.rho * A, Le)
                Kloc[np.ix_(idx, idx)] += beam.stiffness_matrix(E_scale * lk.E * A, E_scale * lk.E * I, Le)
                Wloc[np.ix_(idx, idx)] += beam.gyro_matrix(lk.rho * A, Le)
                self.elements.append((li, a, b, Le))
                ge_nodes.append((a, b))
                ge_eal.append(E_scale * lk.E * A / Le)
                ge_g.append(beam.geometric_matrix(Le)[np.ix_([1, 2, 4, 5], [1, 2, 4, 5])])
        ne = len(ge_nodes) if self.geometric_stiffness else 0
        #: per element (geometric stiffening): nodes (a, b), EA/L [N/m], G on (v_a, th_a, v_b,
        #: th_b) (4x4); empty when geometric_stiffness is off
        self.ge_nodes = np.array(ge_nodes[:ne], np.int64).reshape(ne, 2)
        self.ge_eal = np.array(ge_eal[:ne], float)
        self.ge_g = np.array(ge_g[:ne], float).reshape(ne, 4, 4)
        for m in mech.masses:
            nd = mech.node_at(m["link"], m["point"])
            Mloc[3 * nd, 3 * nd] += m["mass"]
            Mloc[3 * nd + 1, 3 * nd + 1] += m["mass"]
            Mloc[3 * nd + 2, 3 * nd + 2] += m["inertia"]
        if mech.payload:
            nd = mech.node_at(mech.payload["link"], mech.payload["point"])
            mp = mech.payload["mass"] * self.payload_factor
            Mloc[3 * nd, 3 * nd] += mp
            Mloc[3 * nd + 1, 3 * nd + 1] += mp
        self.Mloc, self.Kloc, self.Wloc = Mloc, Kloc, Wloc
        self.P = mech.P
        # actuators -> nodal moments
        self.A_act = np.zeros((3 * N, len(mech.actuators)))
        for k, a in enumerate(mech.actuators):
            self.A_act[3 * mech.node_at(a.link, a.point) + 2, k] += 1.0
            if a.reaction_link:
                self.A_act[3 * mech.node_at(a.reaction_link, a.point) + 2, k] -= 1.0
        # damping
        d = dict(mech.damping)
        if not damping:
            self.alpha = self.beta = 0.0
        elif "alpha" in d or "beta" in d:
            self.alpha, self.beta = float(d.get("alpha", 0.0)), float(d.get("beta", 0.0))
        else:
            self.alpha, self.beta = rayleigh_coefficients(float(d["zeta"]), float(d["f_low_hz"]),
                                                          float(d["f_high_hz"]))
        self.Dloc = self.alpha * Mloc + self.beta * Kloc
        self.node_link = mech.node_link
        tl, ts = mech.tip
        self.tip_node = mech.node_at(tl, ts)
        self.tip_link = mech.link_index(tl)
        self.tip_s = mech.links[self.tip_link].point_s[ts]
        self.tip_u = np.array([mech.udof(self.tip_node, 0), mech.udof(self.tip_node, 1)])
        self._curv = [self._curvature_stencil(s) for s in mech.sensors if s.type == "curvature"]
        self.refresh()

    def refresh(self) -> None:
        """Re-read M_loc, K_loc, W_loc, D_loc, P, A_act into the numba backend's structures,
        and bind the backend's implementations of eq. 2 (``matrices``, ``accel``) once."""
        if self.backend != "numba":
            self._pack = None
            self.fast_newmark_step = None
            self._matrices_impl, self._accel_impl = self._matrices_numpy, self._accel_numpy
            return
        self._matrices_impl, self._accel_impl = self._matrices_numba, self._accel_numba
        mats = [np.ascontiguousarray(m, float) for m in (self.Mloc, self.Kloc, self.Wloc, self.Dloc)]
        mask = np.zeros(mats[0].shape, bool)
        for m in mats:
            mask |= m != 0.0
        rows, cols = np.nonzero(mask)              # row-major: a CSR pattern shared by all four
        indptr = np.zeros(mask.shape[0] + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=mask.shape[0]), out=indptr[1:])
        indices = cols.astype(np.int64)
        mdat, kdat, wdat, ddat = (np.ascontiguousarray(m[rows, cols]) for m in mats)
        # T P as a column list: entry value = a cos(th) + b sin(th) + d of its node's link
        P = np.asarray(self.P, float)
        ptr, prow, pa, pb, pd = [0], [], [], [], []
        for j in range(P.shape[1]):
            acc: dict[int, list[float]] = {}
            for d in np.nonzero(P[:, j])[0]:
                pv = float(P[d, j])
                nd, comp = divmod(int(d), 3)
                if comp == 0:    # global x: link-axes x gets c, y gets -s
                    parts = [(3 * nd, pv, 0.0, 0.0), (3 * nd + 1, 0.0, -pv, 0.0)]
                elif comp == 1:  # global y: x gets s, y gets c
                    parts = [(3 * nd, 0.0, pv, 0.0), (3 * nd + 1, pv, 0.0, 0.0)]
                else:
                    parts = [(3 * nd + 2, 0.0, 0.0, pv)]
                for r, a, b, c in parts:
                    e = acc.setdefault(r, [0.0, 0.0, 0.0])
                    e[0] += a
                    e[1] += b
                    e[2] += c
            for r in sorted(acc):
                prow.append(r)
                pa.append(acc[r][0])
                pb.append(acc[r][1])
                pd.append(acc[r][2])
            ptr.append(len(prow))
        # P_l^T A P_l = sum over CSR entries k = (r, c) and P_l entries e in row r, f in row c
        # of v_e a_k v_f into the (n x n) output at flat index (n_q + col e) n + n_q + col f
        ecol = np.repeat(np.arange(P.shape[1]), np.diff(ptr))
        by_row: dict[int, list[int]] = {}
        for e, r in enumerate(prow):
            by_row.setdefault(r, []).append(e)
        n, nq = self.n, self.n_q
        tri = []
        for r in range(mask.shape[0]):
            for k in range(indptr[r], indptr[r + 1]):
                for e in by_row.get(r, ()):
                    for f in by_row.get(int(indices[k]), ()):
                        tri.append(((nq + ecol[e]) * n + nq + ecol[f], e, f, k))
        tri = np.array(sorted(tri), np.int64).reshape(-1, 4)
        kin = self.kin
        # geometric stiffening: CSR positions of each element's 4x4 bending block (inside the
        # pattern: K_loc's bending blocks are nonzero there)
        ne = self.ge_nodes.shape[0]
        ge_k = np.zeros((ne, 16), np.int64)
        for e, (a, b) in enumerate(self.ge_nodes):
            dofs = [3 * a + 1, 3 * a + 2, 3 * b + 1, 3 * b + 2]
            for i, r in enumerate(dofs):
                row = indices[indptr[r]:indptr[r + 1]]
                for j, c in enumerate(dofs):
                    pos = np.nonzero(row == c)[0]
                    if pos.size != 1:
                        raise RuntimeError("internal: geometric stiffness entry outside the pattern")
                    ge_k[e, 4 * i + j] = indptr[r] + pos[0]
        ints, floats = kin.closure.kernel_fields()
        self._pack = fk.pack(
            ints + [kin.node_link, indptr, indices, ptr, prow, *tri.T, [self.A_act.shape[1]],
                    self.ge_nodes, ge_k],
            floats + [kin.node_s, mdat, kdat, wdat, ddat, pa, pb, pd, self.A_act, self.ge_eal,
                      self.ge_g])
        self.fast_newmark_step = self._newmark_step_numba

    # ------------------------------------------------------------ helpers
    def rotate_rows(self, z: np.ndarray, X: np.ndarray) -> np.ndarray:
        """T X: express the translation rows of X in the axes of each node's link."""
        th = z[2::3][self.node_link]
        c, s = np.cos(th), np.sin(th)
        Y = X.copy()
        if X.ndim == 1:
            Y[0::3] = c * X[0::3] + s * X[1::3]
            Y[1::3] = -s * X[0::3] + c * X[1::3]
        else:
            Y[0::3] = c[:, None] * X[0::3] + s[:, None] * X[1::3]
            Y[1::3] = -s[:, None] * X[0::3] + c[:, None] * X[1::3]
        return Y

    # ------------------------------------------------------------ geometric stiffness
    def _axial_from(self, Pl: np.ndarray, sdq: np.ndarray) -> np.ndarray:
        """N_e (eq. G3) from P_l (= T P) and S_dot q_dot in link axes."""
        if not self.ge_nodes.shape[0]:
            return np.zeros(0)
        us = np.linalg.solve(Pl.T @ (self.Kloc @ Pl), -(Pl.T @ (self.Mloc @ sdq)))
        ub = Pl @ us
        a, b = self.ge_nodes.T
        return self.ge_eal * (ub[3 * b] - ub[3 * a])

    def axial_forces(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """N_e [N] (tension > 0) of every element, eq. G3: the axial forces of the quasi-static
        response of the clamped ERLS structure to the rigid motion's velocity loading
        -M S_dot q_dot (a link pinned at a fixed hub spinning at w: rho A w^2 (L^2 - s^2) / 2
        + m_tip w^2 L at the element's mid-span, to the mesh's accuracy).  Empty when
        geometric stiffening is off."""
        st = self.kin.state(np.asarray(q, float))
        Pl = self.rotate_rows(st.z, self.P)
        sdq = self.rotate_rows(st.z, self.kin.Sdot_qdot(st, np.asarray(qd, float)))
        return self._axial_from(Pl, sdq)

    def _kg_local(self, N: np.ndarray) -> np.ndarray:
        """K_G = sum_e N_e G_e in link axes (3N x 3N, eq. G4)."""
        KG = np.zeros_like(self.Kloc)
        for (a, b), Ne, G in zip(self.ge_nodes, N, self.ge_g, strict=True):
            idx = [3 * a + 1, 3 * a + 2, 3 * b + 1, 3 * b + 2]
            KG[np.ix_(idx, idx)] += Ne * G
        return KG

    def geometric_stiffness_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """P_l^T K_G(N(q, q_dot)) P_l (n_u x n_u), the geometric part of eq. G5's K_bar."""
        st = self.kin.state(np.asarray(q, float))
        Pl = self.rotate_rows(st.z, self.P)
        sdq = self.rotate_rows(st.z, self.kin.Sdot_qdot(st, np.asarray(qd, float)))
        return Pl.T @ self._kg_local(self._axial_from(Pl, sdq)) @ Pl

    def kin_state(self, q: np.ndarray) -> KinState:
        return self.kin.state(q)

    def theta_dot_rows(self, st: KinState, qd: np.ndarray) -> np.ndarray:
        thd = (st.Z @ qd)[2::3]
        return np.repeat(thd[self.node_link], 3)

    # ------------------------------------------------------------ eq. 2
    def matrices(self, q: np.ndarray, qd: np.ndarray, geometric: bool = True):
        """M_bar(q), C_bar(q, q_dot), K_bar(q, q_dot), F_bar(q) (n x n_act) of eq. 2; K_bar
        with the geometric stiffness of eq. G5 when it is on (it depends on q_dot then).
        ``geometric=False``: without it (the linear ERLS model the reduction projects)."""
        return self._matrices_impl(q, qd, geometric)

    def _matrices_numpy(self, q, qd, geometric):
        st = self.kin.state(q)
        z = st.z
        X = np.hstack([st.S, self.P])
        Xl = self.rotate_rows(z, X)
        Pl = Xl[:, self.n_q:]
        M_bar = Xl.T @ (self.Mloc @ Xl)
        K_bar = np.zeros((self.n, self.n))
        Sd = self.rotate_rows(z, self.kin.Sdot(st, qd))
        Kl = self.Kloc
        if geometric and self.ge_nodes.shape[0]:
            Kl = Kl + self._kg_local(self._axial_from(Pl, Sd @ np.asarray(qd, float)))
        K_bar[self.n_q:, self.n_q:] = Pl.T @ (Kl @ Pl)
        G = 2.0 * self.theta_dot_rows(st, qd)[:, None] * self.Wloc + self.Dloc
        C_bar = Xl.T @ np.hstack([self.Mloc @ Sd, G @ Pl])
        F_bar = Xl.T @ self.A_act
        return M_bar, C_bar, K_bar, F_bar

    def accel(self, x: np.ndarray, xd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """x_ddot from eq. 2: M_bar x_ddot = F_bar tau - C_bar x_dot - K_bar x."""
        return self._accel_impl(x, xd, tau)

    def _accel_numpy(self, x, xd, tau):
        q, qd, u, ud = x[: self.n_q], xd[: self.n_q], x[self.n_q:], xd[self.n_q:]
        st = self.kin.state(q)
        z = st.z
        X = np.hstack([st.S, self.P])
        Xl = self.rotate_rows(z, X)
        Pl = Xl[:, self.n_q:]
        ub = Pl @ u
        udb = Pl @ ud
        sdq = self.rotate_rows(z, self.kin.Sdot_qdot(st, qd))
        thr = self.theta_dot_rows(st, qd)
        nodal = (self.Mloc @ sdq + 2.0 * thr * (self.Wloc @ udb) + self.Dloc @ udb
                 - self.A_act @ tau)
        rhs = -(Xl.T @ nodal)
        ku = self.Kloc @ ub
        if self.ge_nodes.shape[0]:
            ku += self._kg_local(self._axial_from(Pl, sdq)) @ ub
        rhs[self.n_q:] -= Pl.T @ ku
        M_bar = Xl.T @ (self.Mloc @ Xl)
        return np.linalg.solve(M_bar, rhs)

    # ------------------------------------------------------------ numba backend
    def _vec(self, a, n: int, what: str) -> np.ndarray:
        a = np.ascontiguousarray(a, float)
        if a.shape != (n,):
            raise ValueError(f"{what} must have shape ({n},), got {a.shape}")
        return a

    def _matrices_numba(self, q, qd, geometric=True):
        st = self.kin.state(q)            # cached for a repeated q (numba closure kernel)
        out = mk.model_matrices(st.z, st.Z, st.Phi_z, self._vec(qd, self.n_q, "q_dot"),
                                *self._pack)
        if not geometric and self.ge_nodes.shape[0]:
            out[2][self.n_q:, self.n_q:] -= self.geometric_stiffness_matrix(q, qd)
        return out

    def _accel_numba(self, x, xd, tau):
        x = self._vec(x, self.n, "x")
        st = self.kin.state(x[: self.n_q])
        a, info = mk.model_accel(st.z, st.Z, st.Phi_z, x, self._vec(xd, self.n, "x_dot"),
                                 self._vec(tau, self.A_act.shape[1], "tau"), *self._pack)
        if info != 0:
            raise np.linalg.LinAlgError("Singular matrix (M_bar)")
        return a

    def _newmark_step_numba(self, x, v, a, tau, h, beta, gamma, iters, n_steps=1):
        """``n_steps`` integrators.Newmark steps (tau held) in one kernel call
        (``fast_newmark_step``).  Same algorithm as Newmark's generic path (matrices at the
        prediction, one linear solve per pass), but M + gamma h C + beta h^2 K is assembled
        directly from the nodal matrices.  Returns (x, v, a, steps_done, error): the state
        after the steps that succeeded; error None, or the exception the next step raised."""
        n = self.n
        if x.shape != (n,) or v.shape != (n,) or a.shape != (n,):
            raise ValueError(f"x, v, a must have shape ({n},)")
        tau = self._vec(tau, self.A_act.shape[1], "tau")
        kin = self.kin
        x, v, a, done, status, res, qf, info = nk.newmark_steps(
            x, v, a, tau, h, beta, gamma, iters, n_steps, kin._warm, 1e-12, 30,
            *self._pack)
        err = None
        if done < n_steps:
            if status:
                try:
                    kin._raise(status, res, qf, qf)
                except (KinematicsError, ValueError) as e:
                    err = e
            elif info == 1:
                err = np.linalg.LinAlgError("Singular matrix (Newmark iteration matrix)")
            else:
                err = FloatingPointError("integration diverged")
        return x, v, a, done, err

    def rhs(self, t: float, y: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """State-space right-hand side, y = [x; x_dot]."""
        n = self.n
        return np.concatenate([y[n:], self.accel(y[:n], y[n:], tau)])

    # ------------------------------------------------------------ energy, modes
    def energy(self, x: np.ndarray, xd: np.ndarray) -> tuple[float, float]:
        """Kinetic 0.5 x_dot^T M_bar x_dot and elastic 0.5 u^T K u energies."""
        M, _, K, _ = self.matrices(x[: self.n_q], xd[: self.n_q])
        return 0.5 * xd @ M @ xd, 0.5 * x @ K @ x

    def modes(self, q: np.ndarray | None = None, clamped: bool = False, n_modes: int | None = None):
        """Natural frequencies [Hz] and mass-normalised mode shapes at configuration q.

        clamped=False: eigenproblem of (K_bar, M_bar) (n dofs) without its n_q zero-frequency
        rigid modes (what Table 2 of the paper compares); clamped=True: the ERLS coordinates
        are held, eigenproblem of (P^T K P, P^T M P) (n_u dofs).  Mode shapes are columns.
        """
        q = self.mech.q_star if q is None else np.asarray(q, float)
        M, _, K, _ = self.matrices(q, np.zeros(self.n_q))
        if clamped:
            M, K = M[self.n_q:, self.n_q:], K[self.n_q:, self.n_q:]
        w2, V = sla.eigh(K, M)
        if not clamped:
            w2, V = w2[self.n_q:], V[:, self.n_q:]
        f = np.sqrt(np.clip(w2, 0, None)) / (2 * np.pi)
        if n_modes is not None:
            f, V = f[:n_modes], V[:, :n_modes]
        return f, V

    # ------------------------------------------------------------ outputs
    def _curvature_stencil(self, sensor):
        """Elements and Hermite curvature rows for a curvature sensor (method notes sec. 6)."""
        li = self.mech.link_index(sensor.link)
        lk = self.mech.links[li]
        s = sensor.at * lk.length
        rows = []
        for (eli, a, b, Le) in self.elements:
            if eli != li:
                continue
            sa = self.mech.node_s[a]
            xi = (s - sa) / Le
            if -1e-9 <= xi <= 1 + 1e-9:
                _, B = beam.shape_functions(min(max(xi, 0.0), 1.0), Le)
                rows.append((a, b, B))
        if not rows:
            raise ValueError(f"curvature sensor {sensor.name}: no element at s={s}")
        w = 1.0 / len(rows)  # a sensor on a node averages the adjacent elements' end values
        return [(a, b, w * B) for a, b, B in rows]

    def curvature_matrix(self, q: np.ndarray) -> np.ndarray:
        """C_kappa(q) (n_sens x n_u): curvatures kappa = C_kappa(q) u [1/m]."""
        st = self.kin.state(q)
        Pl = self.rotate_rows(st.z, self.P)
        out = np.zeros((len(self._curv), self.n_u))
        for i, stencil in enumerate(self._curv):
            for a, b, B in stencil:
                idx = np.r_[3 * a: 3 * a + 3, 3 * b: 3 * b + 3]
                out[i] += B @ Pl[idx]
        return out

    def tip_position(self, x: np.ndarray) -> np.ndarray:
        """Absolute tip position (rigid ERLS point + elastic displacement), global axes [m]."""
        st = self.kin.state(x[: self.n_q])
        p = self.kin.point(st.z, self.tip_link, self.tip_s)
        return p + self.tip_elastic(x)

    def tip_elastic(self, x: np.ndarray) -> np.ndarray:
        u = x[self.n_q:]
        return np.array([u[i] if i >= 0 else 0.0 for i in self.tip_u])
