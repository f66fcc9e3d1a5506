"""The constant per-link superelement basis of the fast reduced model (module docstring of
:mod:`.reduced_model`, "Fast evaluation"): W(q) = Basis c(q), the links' static condensation of
their interior, the boundary rotation entries and the precomputed K x K products that eq. 7's
M~, C~, K~, F~ are assembled from; and their packing into the flat arrays of the compiled
twin (``kernels.reduction_kernels`` / ``kernels.reduced_matrices``)."""
from __future__ import annotations

import numpy as np

from flexobs_core.kernels import closure_kernels as ck
from flexobs_core.kernels import reduction_kernels as rk
from flexobs_core.model import beam
from flexobs_core.model.full_model import FullModel
from flexobs_core.reduction import ReductionError


# --------------------------------------------------------------------------- helpers
def _rot_pairs(v: np.ndarray, pairs: np.ndarray, ang: np.ndarray, inverse: bool = False):
    """Rotate row pairs (x, y) of v (vector or matrix) by ang (one angle per pair)."""
    out = v.copy()
    c, s = np.cos(ang), np.sin(ang)
    if inverse:
        s = -s
    if v.ndim == 2:
        c, s = c[:, None], s[:, None]
    x, y = v[pairs[:, 0]], v[pairs[:, 1]]
    out[pairs[:, 0]] = c * x - s * y
    out[pairs[:, 1]] = s * x + c * y
    return out


def _curvature_rows(full: FullModel) -> np.ndarray:
    """C_loc (n_sens x 3N): kappa = C_loc (T P u), the Hermite curvature rows in link axes."""
    mech = full.mech
    sens = [s for s in mech.sensors if s.type == "curvature"]
    C = np.zeros((len(sens), 3 * full.n_nodes))
    for i, sensor in enumerate(sens):
        li = mech.link_index(sensor.link)
        s = sensor.at * mech.links[li].length
        rows = []
        for (eli, a, b, Le) in full.elements:
            if eli != li:
                continue
            xi = (s - mech.node_s[a]) / Le
            if -1e-9 <= xi <= 1 + 1e-9:
                _, B = beam.shape_functions(min(max(xi, 0.0), 1.0), Le)
                rows.append((a, b, B))
        for a, b, B in rows:
            idx = np.r_[3 * a: 3 * a + 3, 3 * b: 3 * b + 3]
            C[i, idx] += B / len(rows)
    return C


class SuperelementBasis:
    """Mixin of :class:`~flexobs_core.reduction.reduced_model.ReducedModel`: builds the fast
    path's constants (``_setup_fast``) and the compiled path's packed arrays (``_setup_numba``)."""

    # ------------------------------------------------------------------ fast setup
    def _setup_fast(self) -> None:
        full, mech, part = self.full, self.mech, self.part
        L = len(mech.links)
        N = full.n_nodes
        ne = self.n_eta
        # global boundary dofs g: masters then shared (junction) slave translations
        junction = [int(k) for k in self.slave_u if part.u_shared[k]]
        g_u = list(map(int, self.master_u)) + junction
        g_index = {k: i for i, k in enumerate(g_u)}
        self.n_g, self.n_J = len(g_u), len(junction)
        slave_pos = {int(k): i for i, k in enumerate(self.slave_u)}
        b_rows, b_link, b_g, b_comp = [], [], [], []
        i_rows, i_link, i_u, i_comp = [], [], [], []
        for li, lk in enumerate(mech.links):
            for nd in lk.nodes:
                for c in range(3):
                    k = mech.udof(int(nd), c)
                    if k < 0:
                        continue
                    if k in g_index:
                        b_rows.append(3 * nd + c)
                        b_link.append(li)
                        b_g.append(g_index[k])
                        b_comp.append(c)
                    else:
                        i_rows.append(3 * nd + c)
                        i_link.append(li)
                        i_u.append(k)
                        i_comp.append(c)
        b_rows, b_link, b_g, b_comp = map(np.array, (b_rows, b_link, b_g, b_comp))
        self._b_rows = b_rows
        i_rows, i_link, i_u, i_comp = map(np.array, (i_rows, i_link, i_u, i_comp))
        nb, ni = len(b_rows), len(i_rows)
        self.n_b = nb
        # per-link static condensation (superelements) in link axes
        Gam = np.zeros((ni, nb))
        Sb = np.zeros((nb, nb))
        for li in range(L):
            bi = np.nonzero(b_link == li)[0]
            ii = np.nonzero(i_link == li)[0]
            Kbb = full.Kloc[np.ix_(b_rows[bi], b_rows[bi])]
            if ii.size:
                Kii = full.Kloc[np.ix_(i_rows[ii], i_rows[ii])]
                Kib = full.Kloc[np.ix_(i_rows[ii], b_rows[bi])]
                try:
                    G_l = -np.linalg.solve(Kii, Kib)
                except np.linalg.LinAlgError:
                    raise ReductionError(f"link {mech.links[li].name}: its interior is not "
                                         "restrained by its joints and masters") from None
                if not np.all(np.isfinite(G_l)) or np.linalg.cond(Kii) > 1e14:
                    raise ReductionError(f"link {mech.links[li].name}: interior stiffness singular")
                Gam[np.ix_(ii, bi)] = G_l
                Sb[np.ix_(bi, bi)] = Kbb + Kib.T @ G_l
            else:
                Sb[np.ix_(bi, bi)] = Kbb
        # Tb(q): boundary (link axes) <- g (global); entries (row, col, link, kind)
        t_r, t_c, t_l, t_k = [], [], [], []
        node_of_row = b_rows // 3
        for j in range(nb):
            if b_comp[j] == 2:
                t_r.append(j)
                t_c.append(b_g[j])
                t_l.append(b_link[j])
                t_k.append(3)
                continue
            nd = node_of_row[j]
            gx = g_index[mech.udof(int(nd), 0)]
            gy = g_index[mech.udof(int(nd), 1)]
            kinds = (0, 1) if b_comp[j] == 0 else (2, 0)  # x: [c, s]; y: [-s, c]
            for col, kd in zip((gx, gy), kinds, strict=True):
                t_r.append(j)
                t_c.append(col)
                t_l.append(b_link[j])
                t_k.append(kd)
        self._tb = tuple(np.array(a) for a in (t_r, t_c, t_l, t_k))
        self._Sb = Sb
        # junction pairs in g (for Psi) and their owner links
        jp = []
        for k in junction:
            if part.u_comp[k] == 0:
                ky = mech.udof(int(part.u_node[k]), 1)
                jp.append((g_index[k], g_index[ky], slave_pos[k], slave_pos[ky], part.u_owner[k]))
        jp = np.array(jp, int).reshape(-1, 5)
        self._jp = jp
        self._J_rot = np.array([g_index[k] for k in junction if part.u_comp[k] == 2], int)
        self._J_rot_s = np.array([slave_pos[k] for k in junction if part.u_comp[k] == 2], int)
        # Basis (3N x K): [G | JG | N | Eb | EPhi]
        K = 6 * L + 2 * nb + ne
        self.K_basis = K
        Bs = np.zeros((3 * N, K))
        for li, lk in enumerate(mech.links):
            for nd in lk.nodes:
                s_n = mech.node_s[nd]
                Bs[3 * nd, 3 * li] = 1.0
                Bs[3 * nd + 1, 3 * li + 1] = 1.0
                Bs[3 * nd + 1, 3 * li + 2] = s_n
                Bs[3 * nd + 2, 3 * li + 2] = 1.0
                o = 3 * L + 3 * li  # J G: J (a, b) = (-b, a) on translations
                Bs[3 * nd + 1, o] = 1.0
                Bs[3 * nd, o + 1] = -1.0
                Bs[3 * nd, o + 2] = -s_n
        oN, oE, oP = 6 * L, 6 * L + nb, 6 * L + 2 * nb
        Bs[b_rows, oN + np.arange(nb)] = 1.0
        Bs[np.ix_(i_rows, oN + np.arange(nb))] = Gam
        Bs[b_rows, oE + np.arange(nb)] = 1.0
        # interior part of the kept modes in link axes (constant)
        if ne:
            ph = self.Phi[[slave_pos[int(k)] for k in i_u]]       # global components at q*
            ip = []
            for a in range(ni):
                if i_comp[a] == 0:
                    ya = np.nonzero((i_rows == i_rows[a] + 1))[0][0]
                    ip.append((a, ya))
            ip = np.array(ip, int).reshape(-1, 2)
            ph = _rot_pairs(ph, ip, self.theta_star[i_link[ip[:, 0]]], inverse=True)
            Bs[i_rows, oP: oP + ne] = ph
        self.Basis = Bs
        self._o = (oN, oE, oP)
        self._i = (i_rows, i_link, i_u, i_comp)
        self._Gam = Gam
        # constant products
        self.Mhat = Bs.T @ full.Mloc @ Bs
        self.Khat = Bs.T @ full.Kloc @ Bs
        self.Dhat = Bs.T @ full.Dloc @ Bs
        self.What = np.zeros((L, K, K))
        for li in range(L):
            rows = np.concatenate([np.arange(3 * nd, 3 * nd + 3) for nd in mech.links[li].nodes])
            self.What[li] = Bs[rows].T @ full.Wloc[np.ix_(rows, rows)] @ Bs[rows]
        self._What2 = self.What.reshape(L * K, K)
        self.Ahat = Bs.T @ full.A_act
        self.Ckhat = _curvature_rows(full) @ Bs
        self.n_links = L
        # fixed part of c
        c0 = np.zeros((K, self.r))
        if ne:
            c0[oP:oP + ne, self.m:] = np.eye(ne)
        self._c0 = c0
        self._b_link = b_link
        self._nb_off = np.searchsorted(b_link, np.arange(L + 1)) if nb else np.zeros(L + 1, int)
        if nb and not np.all(np.diff(b_link) >= 0):
            raise ReductionError("internal: boundary dofs not grouped by link")
        self._curv_loc = _curvature_rows(full)

    def _link_blocks(self):
        """Per link l: rows of its nodes, its basis columns [G_l, N_l, Eb_l, EPhi] and J G_l."""
        L, ne = self.n_links, self.n_eta
        oN, oE, oP = self._o
        for li in range(L):
            b0, b1 = self._nb_off[li], self._nb_off[li + 1]
            rows = np.concatenate([np.arange(3 * nd, 3 * nd + 3) for nd in self.mech.links[li].nodes])
            cols = np.r_[3 * li + np.arange(3), oN + np.arange(b0, b1), oE + np.arange(b0, b1),
                         oP + np.arange(ne)].astype(int)
            yield li, rows, cols, (3 * L + 3 * li + np.arange(3)).astype(int)

    def _setup_numba(self) -> None:
        """Flat constant arrays of the numba kernels (reduction_kernels)."""
        full, cl = self.full, self.closure
        if not np.allclose(full.Dloc, full.alpha * full.Mloc + full.beta * full.Kloc, rtol=1e-12,
                           atol=0.0):
            raise ReductionError("backend 'numba' needs Rayleigh damping D = alpha M + beta K")
        Mh, Kh, Wh, MJ, MG, Ah, Ck, MWK = [], [], [], [], [], [], [], []
        nact = full.A_act.shape[1]
        ns = self._curv_loc.shape[0]
        off = [[0, 0, 0, 0, 0]]
        for _, rows, cols, jg in self._link_blocks():
            Bx = self.Basis[np.ix_(rows, cols)]
            Mr = full.Mloc[np.ix_(rows, rows)]
            # K, W and the curvature rows act on the elastic motion only (c_el): their rigid
            # (G) columns are zeroed (K and C_kappa annihilate rigid motion up to round-off)
            Mh.append(Bx.T @ Mr @ Bx)
            Kh.append(Bx.T @ full.Kloc[np.ix_(rows, rows)] @ Bx)
            Kh[-1][:3] = 0.0
            Kh[-1][:, :3] = 0.0
            Wh.append(Bx.T @ full.Wloc[np.ix_(rows, rows)] @ Bx)
            Wh[-1][:, :3] = 0.0
            MJ.append(Bx.T @ Mr @ self.Basis[np.ix_(rows, jg)])
            MG.append(np.ascontiguousarray(Mh[-1][:, :3]))
            Ah.append(Bx.T @ full.A_act[rows])
            Ck.append(self._curv_loc[:, rows] @ Bx)
            Ck[-1][:, :3] = 0.0
            MWK.append(np.hstack([Mh[-1], Wh[-1], Kh[-1]]))
            k = len(cols)
            o = off[-1]
            off.append([o[0] + k * k, o[1] + 3 * k, o[2] + nact * k, o[3] + ns * k, o[4] + 3 * k * k])
        jp = self._jp
        ne = self.n_eta
        PJx = self.Phi[jp[:, 2]] if len(jp) else np.zeros((0, ne))
        PJy = self.Phi[jp[:, 3]] if len(jp) else np.zeros((0, ne))

        def cat(xs):
            return np.concatenate([x.ravel() for x in xs]) if xs else np.zeros(0)

        ff = [None] * rk.N_FFIELDS
        ff[rk.F_TS], ff[rk.F_TG], ff[rk.F_CONST] = cl.t_s, cl.t_sign, cl.const
        ff[rk.F_SB], ff[rk.F_THS], ff[rk.F_PJX], ff[rk.F_PJY] = self._Sb, self.theta_star, PJx, PJy
        ff[rk.F_AB] = np.array([full.alpha, full.beta])
        ff[rk.F_MH], ff[rk.F_KH], ff[rk.F_WH], ff[rk.F_MJ] = cat(Mh), cat(Kh), cat(Wh), cat(MJ)
        ff[rk.F_AH], ff[rk.F_CK], ff[rk.F_MWK], ff[rk.F_MG] = cat(Ah), cat(Ck), cat(MWK), cat(MG)
        ff[rk.F_MKW] = cat([np.vstack([m, k, w]) for m, k, w in zip(Mh, Kh, Wh, strict=True)])
        tr, tc, tl, tk = self._tb
        fi = [None] * rk.N_IFIELDS
        fi[rk.I_TL], fi[rk.I_TP] = cl.t_link, cl.t_pair
        fi[rk.I_DRV], fi[rk.I_REF] = cl.drv_link, cl.drv_ref
        fi[rk.I_NBOFF] = self._nb_off
        fi[rk.I_TBR], fi[rk.I_TBC], fi[rk.I_TBL], fi[rk.I_TBK] = tr, tc, tl, tk
        fi[rk.I_JP], fi[rk.I_BLINK], fi[rk.I_OFF] = jp, self._b_link, np.array(off)
        ff += self._geo.float_fields()     # geometric stiffness (reduced_geometric_kernels)
        fi += self._geo.int_fields()
        self._ff, self._fo = rk.pack(ff, np.float64)
        self._fi, self._io = rk.pack(fi, np.int64)
        dims = np.zeros(rk.N_DIMS, np.int64)
        dims[rk.D_L], dims[rk.D_NQ], dims[rk.D_NMU] = self.n_links, self.n_q, len(self.master_u)
        dims[rk.D_NE], dims[rk.D_NG], dims[rk.D_NJ], dims[rk.D_NB] = ne, self.n_g, self.n_J, self.n_b
        dims[rk.D_NP], dims[rk.D_NZ], dims[rk.D_NT] = cl.n_pairs, cl.n_z, len(cl.t_link)
        dims[rk.D_NTB], dims[rk.D_NJP], dims[rk.D_NACT] = len(tr), len(jp), nact
        dims[rk.D_NS] = ns
        self._dims = dims
        # the compiled closure's warm start (closure_kernels.W) from the reference assembly
        self._st = ck.warm_init(cl.q_of_z(cl.z_ref), cl.z_ref)
        self._nb_args = (self._st, self._ff, self._fo, self._fi, self._io, self._dims)
