"""Modified Craig-Bampton reduction of the ERLS model (paper sec. 2.2, eqs. 3-9; sec. 4.1).

x = [q; u] (n) is approximated by x = H(q, q*) p with p = [q; u_m; eta] (r = m + n_eta):

    H(q, q*) = [[I, 0], [B(q), Psi~(q, q*)]]        (eq. 5, rows [x_m; x_s])
    B(q) = -K_ss(q)^{-1} K_sm(q)                      (Guyan; its q columns vanish)
    Psi~(q, q*) = R(q, q*) Phi~(q*)                    (eq. 6)
    M~ = H^T M_bar H, C~ = H^T C_bar H, K~ = H^T K_bar H, F~ = H^T F_bar   (eq. 7, H_dot dropped)

Phi~: interior modes K_ss(q*) phi = w^2 M_ss(q*) phi (masters clamped), mass-normalised, the
ones kept chosen by the interior mode ranking (``imr``).  R(q, q*) (method notes sec. 3,
*derived*): per slave translation pair blockdiag(Rot(dtheta_l), 1), dtheta_l = theta_l(q) -
theta_l(q*) of the owner link l (a joint's shared translations are owned by the first link
listed in the joint, see ``indices``); rotations are unchanged.

Methods: ``"modified"`` (the paper), ``"constant"`` (standard CB: H(q*) for every q, no R),
``"guyan"`` (no interior modes).

Fast evaluation (``"modified"``/``"guyan"``), exact, independent of the mesh size.
In link axes the element matrices are constant (M = T^T M_loc T, full_model), so the nodal
motion per unit p, W(q) = T(q) X(q) H(q) (X = [S, P]), is written on a constant basis:

    W(q) = Basis c(q),   Basis = [G | J G | N | E_b | E_Phi]  (3N x K, K independent of refinement)

- G: each link's 3 rigid motions in its axes (T S = G Y(q), Y = blockdiag(Rot_l^T, 1) Z(q),
  Z = dz/dq of the loop closure), J G their 90 degree turns (T S_dot = G Y_dot + theta_dot J G Y);
- N, E_b: per link, the link's *boundary* elastic dofs (internal-joint translations and
  masters, in link axes) with the link's constant static condensation of its interior
  (superelement: Gamma_l = -K_ii^{-1} K_ib), and the boundary unit vectors;
- E_Phi: the kept interior modes on each link's interior, constant in link axes
  (Rot(theta_l*)^T phi).
The Guyan matrix is exact: B(q) comes from the condensed boundary stiffness
K_g(q) = sum_l Tb_l^T S_l Tb_l (size: boundary dofs, 11 for the six-bar) and
M~ = c^T (Basis^T M_loc Basis) c etc. with precomputed K x K products.

Backends: ``"numpy"`` (the reference, above) and ``"numba"`` (default when installed,
``reduction_kernels``; same results to round-off).  C~ is exactly linear in q_dot,
C~ = C_0(q) + sum_j q_dot_j C_j(q): the numba path caches (LRU, ``cache_size`` entries) the
q-dependent M~, K~, F~, C_j per q, so calls that change only q_dot (the EKF's finite
differences) cost a few microseconds.  Returned arrays are fresh copies.

Sizes and stability (six-bar, defaults): automatic IMR selection keeps 2 interior modes
(r = 10; the paper's r = 13 is ``n_interior=5``); the reduced model's highest natural
frequency is 324 Hz (r = 10) / 1652 Hz (r = 13) at q*, far below the 4.4 kHz RK4 limit at
0.1 ms: the Guyan constraint modes of these masters are not stiff.  ``max_frequency_hz``
and ``rk4_max_step`` report it for any configuration.
"""
from __future__ import annotations

import argparse
import json
import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
from scipy import linalg as sla

from flexobs_core.kernels import jit
from flexobs_core.kernels import reduced_matrices as rm
from flexobs_core.kernels import reduction_kernels as rk
from flexobs_core.model import beam
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.indices import Partition, make_partition
from flexobs_core.model.mechanism import Mechanism
from flexobs_core.reduction import imr

METHODS = ("modified", "constant", "guyan")
BACKENDS = jit.BACKENDS
RK4_LIMIT = 2.785  # omega h stability limit of classic RK4 on the imaginary axis
#: the EKF's RK4 predictor aims at omega_max h <= RK4_TARGET: 28 % below RK4_LIMIT, room for the
#: highest reduced mode to rise along the motion (the six-bar's: 324 Hz at q*, at most 1.05x
#: that on its path) and for the q-dependence the frozen-coefficient step ignores
RK4_TARGET = 2.0


#: default reduction settings (a file's ``reduction:`` overrides each): every full free mode at
#: q* below DEFAULT_BAND_HZ (0.8 x the 250 Hz Nyquist frequency of the 500 Hz measurements: a
#: faster mode cannot be followed from the samples), widened to DEFAULT_BAND_FIRST x the first
#: free mode when that lies above (a stiff mechanism keeps its first mode); the thresholds of
#: the IMR selection as for the six-bar (NCO >= 0.99, eps_f <= 2 %)
DEFAULT_BAND_HZ = 200.0
DEFAULT_BAND_FIRST = 1.2
DEFAULT_NCO_MIN = 0.99
DEFAULT_EPS_MAX = 2.0


def reduction_settings(full: FullModel, band_hz=None, nco_min=None, eps_max=None, n_interior=None) -> dict:
    """band_hz, nco_min, eps_max, n_interior: the argument, else the file's ``reduction:``, else
    the defaults above (n_interior None = automatic IMR selection); ``band_source`` says which."""
    f = full.mech.reduction
    out = {"nco_min": nco_min if nco_min is not None else f.get("nco_min", DEFAULT_NCO_MIN),
           "eps_max": eps_max if eps_max is not None else f.get("eps_max", DEFAULT_EPS_MAX),
           "n_interior": n_interior if n_interior is not None else f.get("n_interior")}
    if band_hz is not None:
        out["band_hz"], out["band_source"] = float(band_hz), "argument"
    elif "band_hz" in f:
        out["band_hz"], out["band_source"] = float(f["band_hz"]), "file"
    else:
        f1 = float(full.modes(full.mech.q_star)[0][0])
        out["band_hz"] = max(DEFAULT_BAND_HZ, DEFAULT_BAND_FIRST * f1)
        out["band_source"] = (f"default: free modes below {DEFAULT_BAND_HZ:g} Hz, at least "
                              f"{DEFAULT_BAND_FIRST:g} x the first ({f1:.1f} Hz)")
    return out


def rk4_plan(f_max_hz: float, dt: float = 2e-3, n_substeps: int = 20) -> dict:
    """Substeps of the EKF's RK4 predictor over a measurement interval ``dt`` for a model whose
    highest mode is ``f_max_hz``: the configured ``n_substeps`` when that keeps omega h <=
    RK4_TARGET, else the fewest that do (the reduced model of a stiff mechanism)."""
    w = 2 * np.pi * float(f_max_hz)
    n = max(int(n_substeps), int(np.ceil(w * dt / RK4_TARGET)))
    return {"method": "rk4", "substeps": n, "h_s": dt / n, "omega_h": w * dt / n,
            "limit": RK4_LIMIT, "dt_s": dt}


def describe_plan(plan: dict) -> str:
    """One line of a predictor plan: 'rk4, 20 x 0.1 ms substeps (omega h 0.20 <= 2.785)'."""
    return (f"{plan['method']}, {plan['substeps']} x {1e3 * plan['h_s']:.4g} ms substeps per "
            f"{1e3 * plan['dt_s']:.4g} ms (omega_max h {plan['omega_h']:.2f}, limit {plan['limit']:.3f})")


class ReductionError(ValueError):
    """The reduction cannot be built as asked (bad method, singular partition, ...)."""


def resolve_backend(backend: str | None = None) -> str:
    """:func:`flexobs_core.kernels.jit.resolve_backend`, its errors as :class:`ReductionError`."""
    try:
        return jit.resolve_backend(backend)
    except (ValueError, ImportError) as e:
        raise ReductionError(str(e)) from None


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


# --------------------------------------------------------------------------- model
class ReducedModel:
    """Reduced ERLS model (eqs. 5-9) with p = [q; u_m; eta]; see the module docstring.

    Parameters: ``full`` FullModel; ``q_star`` reduction configuration (default mech.q_star);
    ``masters`` master list (default mech.masters); ``n_interior`` number of top-ranked interior
    modes (None: automatic IMR selection at q*: fewest modes such that every full mode below
    ``band_hz`` has NCO >= ``nco_min`` and eps_f <= ``eps_max`` [%]); ``method`` one of
    ``METHODS``.
    """

    def __init__(self, full: FullModel, q_star=None, masters=None, n_interior=None,
                 band_hz: float | None = None, nco_min: float | None = None, eps_max: float | None = None,
                 method: str = "modified", backend: str | None = None, cache_size: int = 8):
        if method not in METHODS:
            raise ReductionError(f"method must be one of {METHODS}, got {method!r}")
        st = reduction_settings(full, band_hz, nco_min, eps_max, n_interior)
        band_hz, nco_min, eps_max, n_interior = st["band_hz"], st["nco_min"], st["eps_max"], st["n_interior"]
        #: where the band came from: "argument", "file" or the default rule (reduction_settings)
        self.band_source = st["band_source"]
        if not (band_hz > 0 and 0 < nco_min <= 1 and eps_max > 0):
            raise ReductionError("band_hz and eps_max must be positive, 0 < nco_min <= 1")
        self.full, self.mech, self.method = full, full.mech, method
        self.backend = resolve_backend(backend)
        self.band_hz, self.nco_min, self.eps_max = float(band_hz), float(nco_min), float(eps_max)
        self.n_q, self.n_u, self.n = full.n_q, full.n_u, full.n
        self.q_star = np.array(self.mech.q_star if q_star is None else q_star, float)
        if self.q_star.shape != (self.n_q,):
            raise ReductionError(f"q_star must have {self.n_q} values")
        self.part: Partition = make_partition(self.mech, masters)
        self.master_u = self.part.master_u.copy()
        self.slave_u = self.part.slave_u.copy()
        self.xm, self.xs = self.part.x_master, self.part.x_slave
        self.m, self.s = self.part.m, self.part.s
        self.closure = LinkClosure(self.mech, full.kin.z_ref)
        self._cache: OrderedDict = OrderedDict()      # numpy path: q -> core dict
        self._nb_cache: OrderedDict = OrderedDict()   # numba path: q -> (M, C basis, K, F)
        self._cache_size = int(cache_size)

        # ---- q*: full matrices, Guyan, interior modes, ranking
        zs, _, _ = self.closure.solve(self.q_star)
        self.theta_star = zs[2::3].copy()
        M, _, K, _ = full.matrices(self.q_star, np.zeros(self.n_q))
        self._M_star, self._K_star = M, K
        Kss, Ksm = K[np.ix_(self.xs, self.xs)], K[np.ix_(self.xs, self.xm)]
        if self.s == 0:
            raise ReductionError("no slave dofs: nothing to reduce")
        try:
            self._B_star = -np.linalg.solve(Kss, Ksm)
        except np.linalg.LinAlgError:
            raise ReductionError("K_ss is singular: the masters do not restrain the slaves") from None
        w2, Phi = sla.eigh(Kss, M[np.ix_(self.xs, self.xs)])
        self.pairs = self.part.slave_pairs
        self.pair_owner = self.part.u_owner[self.slave_u[self.pairs[:, 0]]] if len(self.pairs) \
            else np.zeros(0, int)
        # sign: largest component in link axes positive (invariant under a rigid rotation)
        loc = _rot_pairs(Phi, self.pairs, self.theta_star[self.pair_owner], inverse=True)
        sg = np.sign(loc[np.argmax(np.abs(loc), axis=0), np.arange(loc.shape[1])])
        self.Phi_all = Phi * np.where(sg == 0, 1.0, sg)
        self.w2_interior = w2
        self.interior_hz = np.sqrt(np.clip(w2, 0, None)) / (2 * np.pi)
        self.full_modes_star = imr.free_modes(K, M, self.n_q)
        self.scores = imr.imr_scores(M, K, self.xm, self.xs, self._B_star, self.Phi_all, w2,
                                     self.band_hz, self.n_q, self.full_modes_star)
        self.ranking = imr.rank_interior(self.scores)

        if method == "guyan":
            if n_interior not in (None, 0):
                raise ReductionError("method 'guyan' keeps no interior modes (n_interior must be 0)")
            sel = np.zeros(0, int)
            self.selection_met = imr.meets(self._accuracy_star(sel), nco_min, eps_max)
        elif n_interior is None:
            sel, _, self.selection_met = imr.select_interior(
                self.ranking, self._accuracy_star, self.nco_min, self.eps_max)
        else:
            n_interior = int(n_interior)
            if not 0 <= n_interior <= self.s:
                raise ReductionError(f"n_interior must be in [0, {self.s}], got {n_interior}")
            sel = np.sort(self.ranking[:n_interior])
            self.selection_met = imr.meets(self._accuracy_star(sel), nco_min, eps_max)
        self.selected_modes = np.array(sel, int)
        self.n_eta = len(sel)
        self.Phi = self.Phi_all[:, sel]
        self.r = self.m + self.n_eta
        self.table_star = self._accuracy_star(sel)
        self.p_names = (list(self.mech.q_names) + list(self.part.master_names)
                        + [f"eta{k + 1}({self.interior_hz[i]:.1f}Hz)" for k, i in enumerate(sel)])
        # tip
        tip_u = full.tip_u
        pos = {int(k): i for i, k in enumerate(self.master_u)}
        if any(int(k) not in pos for k in tip_u):
            raise ReductionError(f"the tip translations ({self.mech.tip}) are not masters: "
                                 "tip_p undefined")
        self.tip_p = np.array([self.n_q + pos[int(k)] for k in tip_u], int)
        self._setup_fast()
        if self.backend == "numba":
            self._setup_numba()
        if method == "constant":
            self._H_const = self._H_modified(self.q_star)

    # ------------------------------------------------------------------ q* helpers
    def _H_star(self, sel) -> np.ndarray:
        H = np.zeros((self.n, self.m + len(sel)))
        H[self.xm, np.arange(self.m)] = 1.0
        H[np.ix_(self.xs, np.arange(self.m))] = self._B_star
        H[np.ix_(self.xs, self.m + np.arange(len(sel)))] = self.Phi_all[:, sel]
        return H

    def _accuracy_star(self, sel) -> list[dict]:
        return imr.modal_accuracy(self._M_star, self._K_star, self._H_star(sel), self.band_hz,
                                  self.n_q, self.full_modes_star)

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
        ff[rk.F_TS], ff[rk.F_TG], ff[rk.F_CONST], ff[rk.F_J0] = cl.ts, cl.tg, cl.const, cl.J0
        ff[rk.F_SB], ff[rk.F_THS], ff[rk.F_PJX], ff[rk.F_PJY] = self._Sb, self.theta_star, PJx, PJy
        ff[rk.F_AB] = np.array([full.alpha, full.beta])
        ff[rk.F_MH], ff[rk.F_KH], ff[rk.F_WH], ff[rk.F_MJ] = cat(Mh), cat(Kh), cat(Wh), cat(MJ)
        ff[rk.F_AH], ff[rk.F_CK], ff[rk.F_MWK], ff[rk.F_MG] = cat(Ah), cat(Ck), cat(MWK), cat(MG)
        ff[rk.F_MKW] = cat([np.vstack([m, k, w]) for m, k, w in zip(Mh, Kh, Wh, strict=True)])
        tr, tc, tl, tk = self._tb
        fi = [None] * rk.N_IFIELDS
        fi[rk.I_TL], fi[rk.I_TP], fi[rk.I_DRV], fi[rk.I_REF] = cl.tl, cl.tp, cl.drv, cl.ref
        fi[rk.I_NBOFF] = self._nb_off
        fi[rk.I_TBR], fi[rk.I_TBC], fi[rk.I_TBL], fi[rk.I_TBK] = tr, tc, tl, tk
        fi[rk.I_JP], fi[rk.I_BLINK], fi[rk.I_OFF] = jp, self._b_link, np.array(off)
        self._ff, self._fo = rk.pack(ff, np.float64)
        self._fi, self._io = rk.pack(fi, np.int64)
        dims = np.zeros(rk.N_DIMS, np.int64)
        dims[rk.D_L], dims[rk.D_NQ], dims[rk.D_NMU] = self.n_links, self.n_q, len(self.master_u)
        dims[rk.D_NE], dims[rk.D_NG], dims[rk.D_NJ], dims[rk.D_NB] = ne, self.n_g, self.n_J, self.n_b
        dims[rk.D_NP], dims[rk.D_NZ], dims[rk.D_NT] = cl.n_pairs, cl.n_z, len(cl.tl)
        dims[rk.D_NTB], dims[rk.D_NJP], dims[rk.D_NACT] = len(tr), len(jp), nact
        dims[rk.D_NS] = ns
        self._dims = dims
        nz, nq = cl.n_z, self.n_q
        self._st = np.zeros(nz + nq + nz * nq + 1)
        self._st[:nz] = cl.z0
        self._st[nz:nz + nq] = cl.q0
        self._nb_args = (self._st, self._ff, self._fo, self._fi, self._io, self._dims)

    def _nb_eval(self, q, flags, ns=0):
        r, nact = self.r, self.full.A_act.shape[1]
        M = np.empty((r, r))
        Cb = np.empty((self.n_q + 1, r, r))
        K = np.empty((r, r))
        F = np.empty((r, nact))
        CK = np.empty((ns, r))
        st = rm.evaluate(q, flags, *self._nb_args, M, Cb, K, F, CK)
        if st != rk.OK:
            raise ReductionError(f"loop closure did not converge at q={q}")
        return M, Cb, K, F, CK

    def _nb_matrices(self, q, qd):
        """numba path of matrices(): the q-dependent part cached (LRU), C~ linear in q_dot."""
        key = q.tobytes()
        cache = self._nb_cache
        hit = cache.get(key)
        if hit is None:
            hit = self._nb_eval(q, rk.WANT_MF | rk.WANT_K | rk.WANT_C)[:4]
            cache[key] = hit
            if len(cache) > self._cache_size:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        M, Cb, K, F = hit
        C = np.empty((self.r, self.r))
        rm.combine(Cb, qd, C)
        return M.copy(), C, K.copy(), F.copy()

    # ------------------------------------------------------------------ fast core
    def _core(self, q: np.ndarray) -> dict:
        """Everything that depends on q only (cached): c(q), M~, K~, F~, products for C~."""
        key = q.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        nq, L = self.n_q, self.n_links
        nmu = len(self.master_u)
        z, Z, J = self.closure.solve(q)
        th = z[2::3]
        ct, st = np.cos(th), np.sin(th)
        # rigid: Y = blockdiag(Rot^T, 1) Z
        Zx, Zy, Zt = Z[0::3], Z[1::3], Z[2::3]
        Y = np.empty_like(Z)
        Y[0::3] = ct[:, None] * Zx + st[:, None] * Zy
        Y[1::3] = -st[:, None] * Zx + ct[:, None] * Zy
        Y[2::3] = Zt
        # boundary rotation Tb(q) and condensed boundary stiffness
        tr, tc, tl, tk = self._tb
        trig = np.stack([ct, st, -st, np.ones_like(ct)])
        Tb = np.zeros((self.n_b, self.n_g))
        Tb[tr, tc] = trig[tk, tl]
        gG = np.zeros((self.n_g, nmu))
        gG[:nmu] = np.eye(nmu)
        if self.n_J:
            Kg = Tb.T @ self._Sb @ Tb
            gG[nmu:] = -np.linalg.solve(Kg[nmu:, nmu:], Kg[nmu:, :nmu])
        c = self._c0.copy()
        c[: 3 * L, :nq] = Y
        oN, oE, oP = self._o
        c[oN:oE, nq:nq + nmu] = Tb @ gG
        if self.n_eta:
            gP = np.zeros((self.n_g, self.n_eta))
            jp = self._jp
            if len(jp):
                ang = th[jp[:, 4]] - self.theta_star[jp[:, 4]]
                ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
                px, py = self.Phi[jp[:, 2]], self.Phi[jp[:, 3]]
                gP[jp[:, 0]] = ca * px - sa * py
                gP[jp[:, 1]] = sa * px + ca * py
            if len(self._J_rot):
                gP[self._J_rot] = self.Phi[self._J_rot_s]
            c[oE:oP, self.m:] = Tb @ gP
        cT_M = c.T @ self.Mhat
        c_el = c.copy()
        c_el[: 3 * L] = 0.0
        el = c_el[:, nq:]
        out = {"z": z, "Z": Z, "J": J, "Y": Y, "c": c, "c_el": c_el, "gG": gG, "Tb": Tb,
               "M": cT_M @ c, "K": c.T @ (self.Khat @ c), "F": c.T @ self.Ahat, "cT_M": cT_M,
               "Wc": np.matmul(c.T, (self._What2 @ el).reshape(L, self.K_basis, -1)),
               "Dc": c.T @ (self.Dhat @ el)}
        self._cache[key] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def _Ct_fast(self, core: dict, qd: np.ndarray) -> np.ndarray:
        nq, L = self.n_q, self.n_links
        z, Z, J, Y = core["z"], core["Z"], core["J"], core["Y"]
        zd = Z @ qd
        thd = zd[2::3]
        Zd = self.closure.convective(z, J, Z, np.repeat(zd[:, None], nq, axis=1))
        th = z[2::3]
        ct, st = np.cos(th)[:, None], np.sin(th)[:, None]
        Zdx, Zdy = Zd[0::3], Zd[1::3]
        cSd = np.zeros((self.K_basis, nq))
        Yd = cSd[: 3 * L]
        Yd[0::3] = thd[:, None] * Y[1::3] + ct * Zdx + st * Zdy
        Yd[1::3] = -thd[:, None] * Y[0::3] - st * Zdx + ct * Zdy
        Yd[2::3] = Zd[2::3]
        cSd[3 * L: 6 * L] = np.repeat(thd, 3)[:, None] * Y
        C = np.empty((self.r, self.r))
        C[:, :nq] = core["cT_M"] @ cSd
        C[:, nq:] = 2.0 * np.tensordot(thd, core["Wc"], axes=1) + core["Dc"]
        return C

    # ------------------------------------------------------------------ H and R
    def R(self, q: np.ndarray) -> np.ndarray:
        """R(q, q*) (s x s, eq. 6): owner-link rotation since q* on each slave translation pair."""
        z, _, _ = self.closure.solve(np.asarray(q, float))
        ang = z[2::3][self.pair_owner] - self.theta_star[self.pair_owner]
        return _rot_pairs(np.eye(self.s), self.pairs, ang)

    def B(self, q: np.ndarray) -> np.ndarray:
        """Guyan matrix B(q) (s x m) = -K_ss^{-1} K_sm (q columns zero), from the superelements."""
        q = np.asarray(q, float)
        core = self._core(q)
        nq, nmu = self.n_q, len(self.master_u)
        i_rows, i_link, i_u, i_comp = self._i
        Bs = np.zeros((self.s, self.m))
        pos = {int(k): i for i, k in enumerate(self.slave_u)}
        gG = core["gG"]
        # junction slaves (global): g rows after the masters
        junction = [int(k) for k in self.slave_u if self.part.u_shared[k]]
        for a, k in enumerate(junction):
            Bs[pos[k], nq:] = gG[nmu + a]
        loc = self._Gam @ (core["Tb"] @ gG)           # interior, link axes
        th = core["z"][2::3]
        idx = np.array([pos[int(k)] for k in i_u], int)
        tmp = np.zeros((self.s, nmu))
        tmp[idx] = loc
        sp = self.pairs
        own = self.part.u_owner[self.slave_u]
        interior = np.zeros(self.s, bool)
        interior[idx] = True
        ip = sp[interior[sp[:, 0]]] if len(sp) else sp
        tmp = _rot_pairs(tmp, ip, th[own[ip[:, 0]]]) if len(ip) else tmp
        Bs[idx, nq:] = tmp[idx]
        return Bs

    def _H_modified(self, q: np.ndarray) -> np.ndarray:
        H = np.zeros((self.n, self.r))
        H[self.xm, np.arange(self.m)] = 1.0
        H[np.ix_(self.xs, np.arange(self.m))] = self.B(q)
        if self.n_eta:
            H[np.ix_(self.xs, self.m + np.arange(self.n_eta))] = self.R(q) @ self.Phi
        return H

    def H(self, q: np.ndarray) -> np.ndarray:
        """H(q, q*) (n x r), eq. 5, in the full ordering x = [q; u]."""
        if self.method == "constant":
            return self._H_const.copy()
        return self._H_modified(np.asarray(q, float))

    def H_u(self, q: np.ndarray) -> np.ndarray:
        """The u rows of H (n_u x r): u = H_u p."""
        return self.H(q)[self.n_q:]

    def expand(self, p: np.ndarray) -> np.ndarray:
        """Full coordinates x = H(q) p (q = p[:n_q])."""
        p = np.asarray(p, float)
        return self.H(p[: self.n_q]) @ p

    # ------------------------------------------------------------------ eq. 7 and 9
    def matrices_reference(self, q: np.ndarray, qd: np.ndarray):
        """H^T (M_bar, C_bar, K_bar) H, H^T F_bar from the full matrices (slow; for checks)."""
        H = self.H(q)
        # the linear ERLS model: the reduction has no geometric stiffening (issue #21)
        M, C, K, F = self.full.matrices(np.asarray(q, float), np.asarray(qd, float), geometric=False)
        return H.T @ M @ H, H.T @ C @ H, H.T @ K @ H, H.T @ F

    def matrices(self, q: np.ndarray, qd: np.ndarray):
        """(M~, C~, K~, F~) of eq. 7 at (q, q_dot): r x r, r x r, r x r, r x n_act."""
        q = np.asarray(q, float)
        qd = np.asarray(qd, float)
        if self.method == "constant":
            return self.matrices_reference(q, qd)
        if self.backend == "numba":
            return self._nb_matrices(q, qd)
        core = self._core(q)
        return core["M"].copy(), self._Ct_fast(core, qd), core["K"].copy(), core["F"].copy()

    def accel(self, p: np.ndarray, pd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """p_ddot = M~^{-1} (F~ tau - C~ p_dot - K~ p)."""
        if self.backend == "numba" and self.method != "constant":
            out = np.empty(self.r)
            st = rm.accel(np.asarray(p, float), np.asarray(pd, float), np.asarray(tau, float),
                          *self._nb_args, out)
            if st != rk.OK:
                raise ReductionError(f"loop closure did not converge at q={p[: self.n_q]}")
            return out
        M, C, K, F = self.matrices(p[: self.n_q], pd[: self.n_q])
        return np.linalg.solve(M, F @ tau - C @ pd - K @ p)

    def rhs(self, t: float, z: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Eq. 9: z = [p; p_dot] (2r) -> z_dot."""
        r = self.r
        if self.backend == "numba" and self.method != "constant":
            out = np.empty(2 * r)
            out[:r] = z[r:]
            if type(z) is not np.ndarray or z.dtype != np.float64:
                z = np.asarray(z, float)
            if type(tau) is not np.ndarray or tau.dtype != np.float64:
                tau = np.asarray(tau, float)
            if rm.accel(z[:r], z[r:], tau, *self._nb_args, out[r:]) != rk.OK:
                raise ReductionError(f"loop closure did not converge at q={z[: self.n_q]}")
            return out
        return np.concatenate([z[r:], self.accel(z[:r], z[r:], tau)])

    # ------------------------------------------------------------------ outputs, modes
    def curvature_matrix(self, q: np.ndarray) -> np.ndarray:
        """C_kappa~(q) (n_sens x r): kappa = full.curvature_matrix(q) H_u(q) p."""
        q = np.asarray(q, float)
        if self.method == "constant":
            return self.full.curvature_matrix(q) @ self._H_const[self.n_q:]
        if self.backend == "numba":
            return self._nb_eval(q, rk.WANT_CK, self._curv_loc.shape[0])[4]
        return self.Ckhat @ self._core(q)["c_el"]

    def tip_elastic(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(p)[self.tip_p]

    def frequencies(self, q: np.ndarray | None = None) -> np.ndarray:
        """Natural frequencies [Hz] of the reduced model at q (default q*), rigid ones dropped."""
        q = self.q_star if q is None else np.asarray(q, float)
        M, _, K, _ = self.matrices(q, np.zeros(self.n_q))
        return imr.free_modes(K, M, self.n_q)[0]

    def max_frequency_hz(self, q: np.ndarray | None = None) -> float:
        f = self.frequencies(q)
        return float(f.max()) if f.size else 0.0

    def rk4_max_step(self, q: np.ndarray | None = None) -> float:
        """Largest RK4 step [s] stable for the undamped reduced model (omega_max h <= 2.785)."""
        return RK4_LIMIT / (2 * np.pi * max(self.max_frequency_hz(q), 1e-12))

    def summary(self) -> dict:
        return {"method": self.method, "r": self.r, "m": self.m, "n_interior": self.n_eta,
                "selected_modes": self.selected_modes.tolist(),
                "selected_hz": self.interior_hz[self.selected_modes].tolist(),
                "p_names": self.p_names, "selection_met": bool(self.selection_met)}


# --------------------------------------------------------------------------- accuracy report
def path_configurations(full: FullModel, n: int = 25, ref=None) -> tuple[np.ndarray, np.ndarray]:
    """(t, Q): n configurations of the reference motion (ReferenceMotion.Q: the mechanism's), evenly in time."""
    from flexobs_core.simulation.trajectory import ReferenceMotion
    ref = ReferenceMotion(full) if ref is None else ref
    idx = np.unique(np.linspace(0, len(ref.t) - 1, n).round().astype(int))
    return ref.t[idx], ref.Q[idx]


def accuracy_report(full: FullModel, reduced: ReducedModel | None = None, band_hz: float | None = None,
                    n_path: int = 25, ref=None, methods=METHODS, png: str | Path | None = None,
                    dt: float = 2e-3, **kwargs) -> dict:
    """Table 2 at q*, the IMR ranking, sizes and the path indices of each method.

    ``reduced``: the modified model (built with ``kwargs`` if None).  The other methods use
    the same masters, q* and interior modes (Guyan: none).  Path: ``n_path`` configurations of
    the reference motion; at each, every full mode below band_hz is paired with its best reduced mode
    (all indices from H^T M_bar H, H^T K_bar H at that q).
    """
    if reduced is None:
        reduced = ReducedModel(full, band_hz=band_hz, **kwargs)
    band_hz = reduced.band_hz if band_hz is None else band_hz
    models = {}
    for meth in methods:
        if meth == reduced.method:
            models[meth] = reduced
        else:
            models[meth] = ReducedModel(full, q_star=reduced.q_star, masters=_masters_of(reduced),
                                        n_interior=0 if meth == "guyan" else reduced.n_eta,
                                        band_hz=band_hz, nco_min=reduced.nco_min,
                                        eps_max=reduced.eps_max, method=meth)
            if meth != "guyan":
                assert np.array_equal(models[meth].selected_modes, reduced.selected_modes)
    t, Q = path_configurations(full, n_path, ref)
    path, detail = {}, {m: {"min_nco": [], "max_eps_f_percent": [], "n_band": []} for m in methods}
    for q in Q:
        M, _, K, _ = full.matrices(q, np.zeros(full.n_q))
        fm = imr.free_modes(K, M, full.n_q)
        for meth, mdl in models.items():
            rows = imr.modal_accuracy(M, K, mdl.H(q), band_hz, full.n_q, fm)
            s = imr.summarize(rows)
            detail[meth]["min_nco"].append(s["min_nco"])
            detail[meth]["max_eps_f_percent"].append(s["max_eps_f_percent"])
            detail[meth]["n_band"].append(len(rows))
    for meth in methods:
        path[meth] = {"min_nco": float(np.min(detail[meth]["min_nco"])),
                      "max_eps_f_percent": float(np.max(detail[meth]["max_eps_f_percent"]))}
    table = [{k: r[k] for k in ("f_full_hz", "f_reduced_hz", "nco", "eps_f_percent")}
             for r in reduced.table_star]
    star = {meth: imr.summarize(models[meth].table_star if meth != "constant"
                                else reduced.table_star) for meth in methods}
    fmax = reduced.max_frequency_hz()
    fmax_path = max(reduced.max_frequency_hz(q) for q in Q)
    rep = {
        "mechanism": full.mech.name,
        "q_star": reduced.q_star.tolist(),
        "band_hz": band_hz,
        "band_source": reduced.band_source,
        "n_full": int(full.n),
        "n_reduced": int(reduced.r),
        "n_masters": int(reduced.m),
        "n_interior": int(reduced.n_eta),
        "p_names": reduced.p_names,
        "selected_modes": reduced.selected_modes.tolist(),
        "selection_met": bool(reduced.selection_met),
        "thresholds": {"nco_min": reduced.nco_min, "eps_max_percent": reduced.eps_max},
        "max_frequency_hz": fmax,
        "max_frequency_path_hz": fmax_path,
        "rk4": {"h": 1e-4, "omega_h": 2 * np.pi * max(fmax, fmax_path) * 1e-4, "limit": RK4_LIMIT,
                "stable": bool(2 * np.pi * max(fmax, fmax_path) * 1e-4 <= RK4_LIMIT),
                "h_max": RK4_LIMIT / (2 * np.pi * max(fmax, fmax_path))},
        # the EKF's predictor for this model at a measurement interval dt (observer.Observer)
        "predictor": rk4_plan(max(fmax, fmax_path), dt),
        "table": table,
        "ranking": [{"mode": int(k), "f_hz": float(reduced.interior_hz[k]),
                     "score": float(reduced.scores[k])} for k in reduced.ranking],
        "at_q_star": star,
        "path": path,
        "path_detail": {"t": t.tolist(), "Q": Q.tolist(),
                        **{m: {k: [float(x) for x in v] for k, v in d.items()} for m, d in detail.items()}},
        "sizes": {m: int(mdl.r) for m, mdl in models.items()},
    }
    if png is not None:
        plot_path(rep, png)
        rep["png"] = str(png)
    return rep


def _masters_of(reduced: ReducedModel) -> list[dict]:
    """Master list equivalent to the model's (from its names x_P@link)."""
    out = []
    for name in reduced.part.master_names:
        comp, rest = name.split("_", 1)
        point, link = rest.rsplit("@", 1)
        if out and out[-1]["link"] == link and out[-1]["point"] == point:
            out[-1]["dofs"].append(comp)
        else:
            out.append({"link": link, "point": point, "dofs": [comp]})
    return out


def plot_path(rep: dict, png: str | Path) -> None:
    """PNG of min NCO and max eps_f along the path for each method (matplotlib Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = rep["path_detail"]
    t = np.array(d["t"])
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    style = {"modified": ("C0", "o-"), "constant": ("C3", "s--"), "guyan": ("C2", "^:")}
    for meth in rep["path"]:
        col, ls = style.get(meth, ("k", "x-"))
        lab = f"{meth} (r={rep['sizes'][meth]})"
        ax[0].plot(t, d[meth]["min_nco"], ls, color=col, ms=3, label=lab)
        ax[1].semilogy(t, np.maximum(d[meth]["max_eps_f_percent"], 1e-4), ls, color=col, ms=3,
                       label=lab)
    ax[0].axhline(0.98, color="gray", lw=0.8, ls="--")
    ax[1].axhline(5.0, color="gray", lw=0.8, ls="--")
    ax[0].set_ylabel("min NCO over band")
    ax[0].set_ylim(-0.05, 1.05)
    ax[1].set_ylabel("max eps_f over band [%]")
    ax[1].set_xlabel("time along the motion [s]")
    ax[0].legend(loc="lower left", fontsize=8)
    ax[0].set_title(f"{rep['mechanism']}: modes below {rep['band_hz']:g} Hz, q* = "
                    + ", ".join(f"{x:.4f}" for x in rep["q_star"]), fontsize=9)
    ax[0].grid(alpha=0.3)
    ax[1].grid(alpha=0.3, which="both")
    # zoom inset for the modified method
    ins = ax[0].inset_axes([0.55, 0.12, 0.42, 0.4])
    ins.plot(t, d["modified"]["min_nco"], "o-", color="C0", ms=2)
    ins.set_title("modified (zoom)", fontsize=7)
    ins.tick_params(labelsize=6)
    fig.tight_layout()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- time response
def integrate_reduced(model: ReducedModel, torque, t_end: float, q0: np.ndarray, h: float = 1e-4,
                      sample_dt: float = 2e-3):
    """RK4 of eq. 9 from rest at q0 under torque(t) (held over each step; sampled at the
    step midpoint like simulate_open_loop). Returns t, P (n_s x r), Pd."""
    from flexobs_core.simulation.integrators import rk4_step
    ratio = int(round(sample_dt / h))
    n_s = int(round(t_end / sample_dt)) + 1
    y = np.zeros(2 * model.r)
    y[: model.n_q] = q0
    if model.backend == "numba" and model.method != "constant":
        n_steps = (n_s - 1) * ratio
        taus = np.array([np.asarray(torque((k + 0.5) * h), float) for k in range(n_steps)])
        taus = taus.reshape(n_steps, -1)
        out = np.zeros((n_s, 2 * model.r))
        got = rm.rk4_run(y, taus, float(h), ratio, *model._nb_args, out)
        if got != n_s or not np.all(np.isfinite(out)):
            raise FloatingPointError("reduced model integration failed (diverged or closure)")
        return np.arange(n_s) * sample_dt, out[:, : model.r], out[:, model.r:]
    T, Ps, Pd = [], [], []
    t = 0.0
    for k in range(n_s):
        T.append(t)
        Ps.append(y[: model.r].copy())
        Pd.append(y[model.r:].copy())
        if k == n_s - 1:
            break
        for _ in range(ratio):
            y = rk4_step(model.rhs, t, y, h, torque(t + 0.5 * h))
            t += h
        if not np.all(np.isfinite(y)):
            raise FloatingPointError(f"reduced model diverged at t={t:.4f}")
    return np.array(T), np.array(Ps), np.array(Pd)


# --------------------------------------------------------------------------- CLI
def add_reduce_parser(subparsers, common=None) -> argparse.ArgumentParser:
    """Register ``reduce`` on an argparse subparsers object (``common(p)`` adds --mechanism)."""
    p = subparsers.add_parser("reduce", help="modified Craig-Bampton reduced model and its accuracy",
                              description="Build the reduced model (paper sec. 2.2, 4.1) and print "
                                          "Table 2 at q*, the interior mode ranking, the sizes and "
                                          "the accuracy along the reference motion for the modified CB, "
                                          "the constant CB and Guyan.")
    if common is not None:
        common(p)
    else:
        p.add_argument("--mechanism", metavar="FILE", default=None,
                       help="mechanism YAML (default: the paper's six-bar)")
    p.add_argument("--q-star", nargs="+", type=float, default=None, metavar="Q",
                   help="reduction configuration q* [rad] (default: the file's q_star)")
    p.add_argument("--band", type=float, default=None, metavar="HZ",
                   help="band [Hz] (default: the file's reduction.band_hz, else the SCHEMA.md rule)")
    p.add_argument("--n-interior", type=int, default=None,
                   help="interior modes to keep (default: automatic IMR selection)")
    p.add_argument("--nco-min", type=float, default=None, help="NCO threshold (default: file, else 0.99)")
    p.add_argument("--eps-max", type=float, default=None, help="eps_f threshold [%%] (default: file, else 2)")
    p.add_argument("--path-points", type=int, default=25,
                   help="configurations along the motion (default 25)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write DIR/reduction.json and DIR/reduction_path.png")
    p.set_defaults(func=cmd_reduce)
    return p


def cmd_reduce(args) -> int:
    """``./flexobs reduce``: Table 2 at q*, ranking, sizes, path summary (human or --json).

    Bad input: one line ``flexobs reduce: error: ...`` on stderr, exit code 2 (printed here
    rather than raised as cli.UserError: under ``python -m flexobs_core.studies.cli`` the cli module
    runs as __main__ and a UserError imported from flexobs_core.studies.cli is another class)."""
    import sys

    from flexobs_core.model.indices import PartitionError
    from flexobs_core.model.mechanism import MechanismError, load_mechanism, load_motion
    from flexobs_core.simulation.trajectory import MotionError, ReferenceMotion
    png = Path(args.out) / "reduction_path.png" if args.out else None
    try:
        mech = load_mechanism(args.mechanism)
        full = FullModel(mech)
        if args.q_star is not None:
            if len(args.q_star) != full.n_q or not np.all(np.isfinite(args.q_star)):
                raise ReductionError(f"--q-star needs {full.n_q} finite values, got {args.q_star}")
        if args.path_points < 2:
            raise ReductionError("--path-points must be >= 2")
        red = ReducedModel(full, q_star=args.q_star, n_interior=args.n_interior,
                           band_hz=args.band, nco_min=args.nco_min, eps_max=args.eps_max)
        ref = ReferenceMotion(full, motion=load_motion(args.motion, mech) if getattr(args, "motion", None)
                              else None)
        rep = accuracy_report(full, red, n_path=args.path_points, png=png, ref=ref)
    except (MechanismError, ReductionError, PartitionError, MotionError) as exc:
        print(f"flexobs reduce: error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "reduction.json").write_text(json.dumps(rep, indent=1))
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(format_report(rep))
        if args.out:
            print(f"\nwrote {Path(args.out) / 'reduction.json'} and {png}")
    return 0


def format_report(rep: dict) -> str:
    L = [f"modified Craig-Bampton reduction of {rep['mechanism']} at q* = "
         + " ".join(f"{x:.4f}" for x in rep["q_star"]),
         f"sizes: full n = {rep['n_full']}, reduced r = {rep['n_reduced']} "
         f"= {rep['n_masters']} masters + {rep['n_interior']} interior modes "
         f"(selected {rep['selected_modes']}, thresholds NCO >= {rep['thresholds']['nco_min']}, "
         f"eps_f <= {rep['thresholds']['eps_max_percent']} %: "
         f"{'met' if rep['selection_met'] else 'NOT met'})",
         "reduced coordinates p: " + ", ".join(rep["p_names"]),
         "",
         f"Table 2 equivalent (full modes below {rep['band_hz']:g} Hz at q*; band: {rep['band_source']}):",
         f"  {'f full [Hz]':>12} {'f reduced [Hz]':>15} {'NCO':>8} {'eps_f [%]':>10}"]
    for r in rep["table"]:
        L.append(f"  {r['f_full_hz']:12.2f} {r['f_reduced_hz']:15.2f} {r['nco']:8.4f} "
                 f"{r['eps_f_percent']:10.4f}")
    L += ["", "interior mode ranking (IMR score = max energy share over the band's modes):"]
    for k, r in enumerate(rep["ranking"][:10]):
        mark = "*" if r["mode"] in rep["selected_modes"] else " "
        L.append(f"  {k + 1:2d}{mark} interior mode {r['mode']:2d} {r['f_hz']:9.2f} Hz  "
                 f"score {r['score']:.3e}")
    rk = rep["rk4"]
    L += ["", f"highest reduced natural frequency: {rep['max_frequency_hz']:.1f} Hz at q*, "
          f"{rep['max_frequency_path_hz']:.1f} Hz along the path "
          f"(RK4 at h = 0.1 ms: omega h = {rk['omega_h']:.3f}, limit {rk['limit']:.3f}: "
          f"{'stable' if rk['stable'] else 'UNSTABLE'}; max stable h = {1e3 * rk['h_max']:.3f} ms)",
          f"EKF predictor: {describe_plan(rep['predictor'])}",
          "", f"along the motion ({len(rep['path_detail']['t'])} configurations):",
          f"  {'method':>9} {'r':>3} {'min NCO':>9} {'max eps_f [%]':>14}"]
    for meth, s in rep["path"].items():
        L.append(f"  {meth:>9} {rep['sizes'][meth]:3d} {s['min_nco']:9.4f} "
                 f"{s['max_eps_f_percent']:14.3f}")
    return "\n".join(L)


def main(argv=None) -> int:
    """Stand-alone entry (``python -m flexobs_core.reduction.reduced_model reduce ...``); ./flexobs uses cli.py."""
    ap = argparse.ArgumentParser(prog="flexobs")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_reduce_parser(sub)
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
