"""Geometric (centrifugal) stiffness of the reduced model (issue #21; docs/geometric_stiffness.md).

The full model's eq. G5 stiffness K_bar(q, q_dot) = diag(0, P_l^T (K + K_G(N)) P_l) is projected
with the same transformation as the rest of eq. 7 (paper eqs. 5-7):

    K~(q, q_dot) = H^T K_bar H = K~_0(q) + K~_G(q, q_dot),   K~_G = H_u^T P_l^T K_G(N) P_l H_u.

In the reduction's link-axes basis (``reduction`` module docstring) the elastic nodal motion
is T P H_u p = Basis c_el(q) p, and K_G is block-diagonal per link, so

    K~_G = sum_l c_l^T (sum_{e in l} N_e Ghat_e) c_l,    Ghat_e = B_e^T G_e B_e        (R1)

with G_e the unit geometric matrix of the 2-node Euler-Bernoulli element on (v_a, th_a, v_b,
th_b), G_e = 1/(30 L) [[36, 3L, -36, 3L], [3L, 4L^2, -3L, -L^2], [-36, -3L, 36, -3L],
[3L, -L^2, -3L, 4L^2]] (Przemieniecki eq. 15.7; ``beam.geometric_matrix``), B_e the element's
bending rows of the link's basis with the rigid columns zeroed (K_G acts on u only, as in eq. G5):
precomputed (k_l x k_l per element), constant.

The axial forces N_e(q, q_dot) are those of the full model (eq. G3), the quasi-static response
of the clamped structure to the rigid motion's velocity loading, computed *exactly* (not in the
reduced subspace, which has no axial interior modes) by the per-link static condensation the
reduction already uses (superelements, Gamma_l = -K_ii^-1 K_ib, S_l = K_bb + K_bi Gamma_l):

    load of link l (link axes):  f_l = -M_l [G_l | J G_l] a_l,   a_l = [Y_dot_l q_dot; theta_dot_l Y_l q_dot]
    interior:   u_i = Gamma_l u_b + U_l a_l,            U_l = K_ii^-1 f_i / a_l
    boundary:   (Tb^T S_b Tb) u_g = sum_l Tb_l^T L_l a_l,  L_l = f_b + Gamma_l^T f_i (per unit a_l)
    axial:      N_e = EA_e/L_e (u_x,b - u_x,a) = NB_e u_b,l + NA_e a_l                 (R2)

(T S_dot q_dot = G Y_dot q_dot + theta_dot J G Y q_dot, the reduction's eq. for C~).  Equal to
``FullModel.axial_forces`` to round-off (a test).  Cost per evaluation: the 6 L rigid
accelerations, one boundary solve (n_g = 11 for the six-bar), small products.

Structure used for speed: a_l is a quadratic form in q_dot (a_l = B_l(q_dot, q_dot), B_l
symmetric bilinear through the loop closure's convective term Phi_z^-1 c(z_dot, z_dot)), N is
linear in a, K~_G linear in N; so d(K~_G p)/d q_dot_k = sum_e N_e(2 B(q_dot, e_k)) Ghat_e
terms, exact, without differences (the EKF's q_dot Jacobian columns, observer_kernels).  At rest
K~_G = 0 exactly (modes at q*, Table 2 unchanged bit for bit).

Backends: numpy here (``ReducedGeometric.matrix``, the reference), numba in
``kernels.reduced_geometric_kernels`` (in ``kernels.reduced_matrices.accel`` and the EKF's ``predict``).
On when the full model's geometric stiffness is (the mechanism's ``geometric_stiffness``),
or by ``ReducedModel(..., geometric_stiffness=...)``.
"""
from __future__ import annotations

import numpy as np

from flexobs_core.kernels import reduced_geometric_kernels as rgk


class ReducedGeometric:
    """Precomputed per-link data of (R1), (R2) for a ReducedModel (its fast basis)."""

    def __init__(self, red, on: bool = True):
        full = red.full
        self.on = bool(on and full.ge_nodes.shape[0] > 0)
        L = red.n_links
        Bs = red.Basis
        i_rows, i_link = red._i[0], red._i[1]
        b_rows, nboff = red._b_rows, red._nb_off
        self.n_links = L
        self.links = []              # per link: dict of its arrays
        elements = list(enumerate(full.elements)) if self.on else []
        for li, _rows, cols, _ in red._link_blocks():
            bi = np.arange(nboff[li], nboff[li + 1])
            ii = np.nonzero(i_link == li)[0]
            brow, irow = b_rows[bi], i_rows[ii]
            gam = red._Gam[np.ix_(ii, bi)]
            rig = np.r_[3 * li + np.arange(3), 3 * L + 3 * li + np.arange(3)]
            F = -(full.Mloc @ Bs[:, rig])                     # nodal load per unit a_l (3N x 6)
            Ui = np.linalg.solve(full.Kloc[np.ix_(irow, irow)], F[irow]) if ii.size \
                else np.zeros((0, 6))
            Lb = F[brow] + gam.T @ F[irow]
            # link-axes nodal displacement of the static solution per unit (u_b, a_l)
            dB = np.zeros((3 * full.n_nodes, len(brow)))
            dA = np.zeros((3 * full.n_nodes, 6))
            dB[brow, np.arange(len(brow))] = 1.0
            dB[irow], dA[irow] = gam, Ui
            NB, NA, GH = [], [], []
            for e, (el, a, b, _Le) in elements:
                if el != li:
                    continue
                NB.append(full.ge_eal[e] * (dB[3 * b] - dB[3 * a]))      # eq. R2
                NA.append(full.ge_eal[e] * (dA[3 * b] - dA[3 * a]))
                Be = Bs[np.ix_([3 * a + 1, 3 * a + 2, 3 * b + 1, 3 * b + 2], cols)].copy()
                Be[:, :3] = 0.0                               # K_G acts on the elastic motion
                GH.append(Be.T @ full.ge_g[e] @ Be)
            ne, nbl, kp = len(NB), len(brow), len(cols)
            self.links.append({"cols": cols, "rig": rig, "bi": bi, "Lb": Lb,
                               "NB": np.array(NB).reshape(ne, nbl), "NA": np.array(NA).reshape(ne, 6),
                               "GH": np.array(GH).reshape(ne, kp, kp)})
        self.n_elements = sum(lk["NB"].shape[0] for lk in self.links)

    # ------------------------------------------------------------------ numba packing
    def float_fields(self) -> list[np.ndarray]:
        """Extra float fields of reduction_kernels' ``ff`` (order: rgk.GF_*)."""
        cat = [np.concatenate([lk[k].ravel() for lk in self.links]) for k in ("Lb", "NB", "NA", "GH")]
        return cat

    def int_fields(self) -> list[np.ndarray]:
        """Extra int fields of ``fi`` (order: rgk.GI_*): on, element / NB / Ghat offsets per link."""
        ne = [lk["NB"].shape[0] for lk in self.links]
        nbg = [lk["NB"].size for lk in self.links]
        gh = [lk["GH"].size for lk in self.links]
        off = [np.r_[0, np.cumsum(x)].astype(np.int64) for x in (ne, nbg, gh)]
        return [np.array([int(self.on and self.n_elements > 0)], np.int64), *off]

    # ------------------------------------------------------------------ numpy reference
    def rigid_accelerations(self, red, core: dict, qd: np.ndarray) -> np.ndarray:
        """a_l (L x 6): [Y_dot_l q_dot; theta_dot_l Y_l q_dot] of T S_dot q_dot (link axes)."""
        z, Z, J, Y = core["z"], core["Z"], core["J"], core["Y"]
        zd = Z @ qd
        zc = red.closure.convective(z, J, zd[:, None], zd[:, None])[:, 0]
        th, thd = z[2::3], zd[2::3]
        y = (Y @ qd).reshape(-1, 3)
        c, s = np.cos(th), np.sin(th)
        zx, zy, zt = zc[0::3], zc[1::3], zc[2::3]
        a = np.empty((self.n_links, 6))
        a[:, 0] = thd * y[:, 1] + c * zx + s * zy
        a[:, 1] = -thd * y[:, 0] - s * zx + c * zy
        a[:, 2] = zt
        a[:, 3:] = thd[:, None] * y
        return a

    def axial_from(self, red, core: dict, qd: np.ndarray) -> list[np.ndarray]:
        """N_e per link (eq. R2) at the core's q and q_dot."""
        a = self.rigid_accelerations(red, core, qd)
        Tb = core["Tb"]
        fb = np.concatenate([lk["Lb"] @ a[li] for li, lk in enumerate(self.links)])
        ug = np.linalg.solve(Tb.T @ red._Sb @ Tb, Tb.T @ fb)
        ub = Tb @ ug
        return [lk["NB"] @ ub[lk["bi"]] + lk["NA"] @ a[li] for li, lk in enumerate(self.links)]

    def axial_forces(self, red, q, qd) -> np.ndarray:
        """N_e [N] of every element (the full model's element order), eq. R2."""
        if not self.on:
            return np.zeros(0)
        return np.concatenate(self.axial_from(red, red._core(np.asarray(q, float)),
                                              np.asarray(qd, float)))

    def matrix(self, red, core: dict, qd: np.ndarray) -> np.ndarray:
        """K~_G (r x r), eq. R1 (zeros when off or at q_dot = 0)."""
        KG = np.zeros((red.r, red.r))
        if not self.on or not np.any(qd):
            return KG
        N = self.axial_from(red, core, qd)
        c = core["c"]
        for lk, Nl in zip(self.links, N, strict=True):
            cl = c[lk["cols"]]
            KG += cl.T @ np.tensordot(Nl, lk["GH"], axes=1) @ cl
        return KG

    def numba_matrix(self, red, q, qd) -> np.ndarray:
        """K~_G by the numba kernel (the same as ``matrix``)."""
        KG = np.zeros((red.r, red.r))
        if not self.on or not np.any(qd):
            return KG
        DG = np.empty((red.r, red.n_q))
        st = rgk.geometric(np.asarray(q, float), np.asarray(qd, float), np.zeros(red.r),
                           *red._nb_args, KG, DG)
        if st != rgk.rk.OK:
            raise ValueError(f"loop closure did not converge at q={q}")
        return KG


# --------------------------------------------------------------------------- prescribed motion
class _ReducedAsPrescribed:
    """The reduced model with the interface ``simulate.simulate_prescribed`` reads (x = p)."""

    def __init__(self, red):
        self.red = red
        self.n_q, self.n_u = red.n_q, red.r - red.n_q
        self.A_act = np.zeros((0, red.full.A_act.shape[1]))
        self.tip_link = red.full.tip_link
        self.kin = self

    def matrices(self, q, qd):
        return self.red.matrices(q, qd)

    def state(self, q):             # kin.state(q).z: the link coordinates of the loop closure
        class _S:
            pass
        s = _S()
        s.z = self.red.closure.solve(np.asarray(q, float))
        return s

    def tip_elastic(self, x):
        return np.asarray(x)[self.red.tip_p]


def simulate_prescribed_reduced(red, motion, t_end: float, h: float = 5e-3, sample_dt=None, p0=None):
    """``simulate.simulate_prescribed`` on the reduced model (eq. 9 with q(t) prescribed, the
    elastic coordinates [u_m; eta] free, K~ with K~_G when the model has it): the same
    trapezoidal Newmark step and output (x = p; tip_local = the tip masters in the tip link's
    axes).  ``p0``: initial elastic coordinates (default rest)."""
    from flexobs_core.simulation.simulate import simulate_prescribed
    return simulate_prescribed(_ReducedAsPrescribed(red), motion, t_end, h=h, sample_dt=sample_dt, u0=p0)
