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

Eq. 7 has one numpy implementation and one compiled twin, plus its definition:

- ``matrices_reference``: the *definition* H^T M_bar H ... from the full model's matrices
  (slow: for the tests, which check both fast paths against it, and the ``"constant"``
  method's matrices, whose H is constant);
- backend ``"numpy"``: ``_core`` / ``_Ct_fast`` (the superelement basis above), the reference;
- backend ``"numba"`` (default when installed): ``kernels/reduced_matrices.evaluate`` /
  ``combine`` / ``accel``, the same products compiled (agreement: test_backend_agreement.py).
The backend chosen at construction binds the implementations once (``_bind_backend``: the
matrices, accelerations, curvature rows and the RK4 run); no method branches on it.
C~ is exactly linear in q_dot, C~ = C_0(q) + sum_j q_dot_j C_j(q): the numba path caches
(LRU, ``cache_size`` entries) the q-dependent M~, K~, F~, C_j per q, so calls that change only
q_dot (the EKF's finite differences) cost a few microseconds.  Returned arrays are fresh copies.

Geometric stiffness (issue #21, ``reduction.reduced_geometric``): with
``geometric_stiffness=True`` K~ = H^T K_bar H includes K~_G(q, q_dot) of the full model's eq. G5
(off by default: docs/geometric_stiffness.md); the cached q-dependent K~ is then completed per call.

Sizes and stability (six-bar, defaults): automatic IMR selection keeps 2 interior modes
(r = 10; the paper's r = 13 is ``n_interior=5``); the reduced model's highest natural
frequency is 324 Hz (r = 10) / 1652 Hz (r = 13) at q*, far below the 4.4 kHz RK4 limit at
0.1 ms: the Guyan constraint modes of these masters are not stiff.  ``max_frequency_hz``
and ``rk4_max_step`` report it for any configuration.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy import linalg as sla

from flexobs_core.kernels import jit
from flexobs_core.kernels import reduced_matrices as rm
from flexobs_core.kernels import reduction_kernels as rk
from flexobs_core.model.closure import KinematicsError, LoopClosure
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.indices import Partition, make_partition
from flexobs_core.reduction import ReductionError, imr
from flexobs_core.reduction.reduced_geometric import ReducedGeometric
from flexobs_core.reduction.superelements import SuperelementBasis, _rot_pairs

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


def _f64(a) -> np.ndarray:
    """a as a float64 ndarray (itself when it is one: the kernels' hot calls)."""
    return a if type(a) is np.ndarray and a.dtype == np.float64 else np.asarray(a, float)


def resolve_backend(backend: str | None = None) -> str:
    """:func:`flexobs_core.kernels.jit.resolve_backend`, its errors as :class:`ReductionError`."""
    try:
        return jit.resolve_backend(backend)
    except (ValueError, ImportError) as e:
        raise ReductionError(str(e)) from None


# --------------------------------------------------------------------------- model
class ReducedModel(SuperelementBasis):
    """Reduced ERLS model (eqs. 5-9) with p = [q; u_m; eta]; see the module docstring.

    Parameters: ``full`` FullModel; ``q_star`` reduction configuration (default mech.q_star);
    ``masters`` master list (default mech.masters); ``n_interior`` number of top-ranked interior
    modes (None: automatic IMR selection at q*: fewest modes such that every full mode below
    ``band_hz`` has NCO >= ``nco_min`` and eps_f <= ``eps_max`` [%]); ``method`` one of
    ``METHODS``.
    """

    def __init__(self, full: FullModel, q_star=None, masters=None, n_interior=None,
                 band_hz: float | None = None, nco_min: float | None = None, eps_max: float | None = None,
                 method: str = "modified", backend: str | None = None, cache_size: int = 8,
                 geometric_stiffness: bool | None = None):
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
        # its own warm start (not the full model's); Newton only: the observer differentiates it
        self.closure = LoopClosure(self.mech, chord=False)
        self._cache: OrderedDict = OrderedDict()      # numpy path: q -> core dict
        self._nb_cache: OrderedDict = OrderedDict()   # numba path: q -> (M, C basis, K, F)
        self._cache_size = int(cache_size)

        # ---- q*: full matrices, Guyan, interior modes, ranking
        zs, _, _ = self._close(self.q_star)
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
        # geometric stiffness K~_G(q, q_dot) = H^T K_bar_G H (issue #21, reduced_geometric):
        # opt-in (geometric_stiffness=True, and the full model's on): an EKF on the spin-up beam
        # with it diverges (docs/geometric_stiffness.md); the model itself is right
        self._geo = ReducedGeometric(self, bool(geometric_stiffness) and full.geometric_stiffness)
        #: the reduced model has the geometric stiffness of eq. G5 (reduced_geometric)
        self.geometric_stiffness = self._geo.on
        if method == "constant":
            self._H_const = self._H_modified(self.q_star)
        self._bind_backend()

    def _bind_backend(self) -> None:
        """Bind the implementation of the chosen backend and method, once: ``_matrices``
        (eq. 7), ``_accel``, ``_rhs`` (eq. 9), ``_curvature`` (C_kappa~), ``_rk4`` (RK4 run)."""
        if self.backend == "numba":
            self._setup_numba()      # the packed arrays (also read by the Observer's kernels)
        generic = (self._accel_solve, self._rhs_generic, self._rk4_numpy)
        if self.method == "constant":    # H = H(q*): eq. 7 is its definition
            impl = (self.matrices_reference, self._curvature_constant, *generic)
        elif self.backend == "numba":
            impl = (self._matrices_numba, self._curvature_numba, self._accel_numba,
                    self._rhs_numba, self._rk4_numba)
        else:
            impl = (self._matrices_numpy, self._curvature_numpy, *generic)
        self._matrices, self._curvature, self._accel, self._rhs, self._rk4 = impl

    def _close(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(z, Phi_z, Z) at q by the loop closure (eq. 1), its warm start kept between calls."""
        try:
            return self.closure.solve(q, first_order=True)
        except KinematicsError as e:
            raise ReductionError(str(e)) from None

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
        """The numba evaluation of eq. 7 without K~_G: the q-dependent part cached (LRU), C~
        linear in q_dot."""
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
        z, J, Z = self._close(q)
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
        z, _, _ = self._close(np.asarray(q, float))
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
        """Eq. 7 by its definition: H^T (M_bar, C_bar, K_bar) H, H^T F_bar from the full model's
        matrices (slow).  The tests check both backends' fast matrices against it; the
        ``"constant"`` method (H = H(q*)) uses it as its matrices."""
        H = self.H(q)
        # K_bar with the geometric stiffness when the reduced model has it (issue #21)
        M, C, K, F = self.full.matrices(np.asarray(q, float), np.asarray(qd, float),
                                        geometric=self.geometric_stiffness)
        return H.T @ M @ H, H.T @ C @ H, H.T @ K @ H, H.T @ F

    def matrices(self, q: np.ndarray, qd: np.ndarray):
        """(M~, C~, K~, F~) of eq. 7 at (q, q_dot): r x r, r x r, r x r, r x n_act."""
        return self._matrices(np.asarray(q, float), np.asarray(qd, float))

    def _matrices_numpy(self, q, qd):
        core = self._core(q)
        return (core["M"].copy(), self._Ct_fast(core, qd), core["K"] + self._geo.matrix(self, core, qd),
                core["F"].copy())

    def _matrices_numba(self, q, qd):
        M, C, K, F = self._nb_matrices(q, qd)
        return M, C, K + self._geo.numba_matrix(self, q, qd), F

    def accel(self, p: np.ndarray, pd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """p_ddot = M~^{-1} (F~ tau - C~ p_dot - K~ p)."""
        return self._accel(p, pd, tau)

    def _accel_solve(self, p, pd, tau):
        M, C, K, F = self.matrices(p[: self.n_q], pd[: self.n_q])
        return np.linalg.solve(M, F @ tau - C @ pd - K @ p)

    def _accel_numba(self, p, pd, tau, out=None):
        out = np.empty(self.r) if out is None else out
        if rm.accel(_f64(p), _f64(pd), _f64(tau), *self._nb_args, out) != rk.OK:
            raise ReductionError(f"loop closure did not converge at q={p[: self.n_q]}")
        return out

    def rhs(self, t: float, z: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Eq. 9: z = [p; p_dot] (2r) -> z_dot (time-invariant: ``t`` is not read)."""
        return self._rhs(z, tau)

    def _rhs_generic(self, z, tau):
        r = self.r
        return np.concatenate([z[r:], self.accel(z[:r], z[r:], tau)])

    def _rhs_numba(self, z, tau):
        r = self.r
        z = _f64(z)
        out = np.empty(2 * r)
        out[:r] = z[r:]
        self._accel_numba(z[:r], z[r:], tau, out[r:])
        return out

    # ------------------------------------------------------------------ outputs, modes
    def curvature_matrix(self, q: np.ndarray) -> np.ndarray:
        """C_kappa~(q) (n_sens x r): kappa = full.curvature_matrix(q) H_u(q) p."""
        return self._curvature(np.asarray(q, float))

    def _curvature_constant(self, q):
        return self.full.curvature_matrix(q) @ self._H_const[self.n_q:]

    def _curvature_numba(self, q):
        return self._nb_eval(q, rk.WANT_CK, self._curv_loc.shape[0])[4]

    def _curvature_numpy(self, q):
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


    # ------------------------------------------------------------------ time response
    def _rk4_numpy(self, y, taus, h, ratio, n_s):
        """RK4 of eq. 9 (discretisation.rk4_integrate, one step per held torque), every
        ``ratio`` steps a sample: (n_s x 2r)."""
        from flexobs_core.estimation.discretisation import rk4_integrate
        out = np.empty((n_s, 2 * self.r))
        out[0] = y
        for k in range(1, n_s):
            for tau in taus[(k - 1) * ratio:k * ratio]:
                y = rk4_integrate(self._rhs, y, tau, h, 1)
            if not np.all(np.isfinite(y)):
                raise FloatingPointError(f"reduced model diverged at t={k * ratio * h:.4f}")
            out[k] = y
        return out

    def _rk4_numba(self, y, taus, h, ratio, n_s):
        """The same run by the compiled twin (kernels/reduced_matrices.rk4_run)."""
        out = np.zeros((n_s, 2 * self.r))
        got = rm.rk4_run(y, taus, float(h), ratio, *self._nb_args, out)
        if got != n_s or not np.all(np.isfinite(out)):
            raise FloatingPointError("reduced model integration failed (diverged or closure)")
        return out


# --------------------------------------------------------------------------- time response
def integrate_reduced(model: ReducedModel, torque, t_end: float, q0: np.ndarray, h: float = 1e-4,
                      sample_dt: float = 2e-3):
    """RK4 of eq. 9 from rest at q0 under torque(t) (held over each step; sampled at the
    step midpoint like simulate_open_loop). Returns t, P (n_s x r), Pd."""
    ratio = int(round(sample_dt / h))
    n_s = int(round(t_end / sample_dt)) + 1
    y = np.zeros(2 * model.r)
    y[: model.n_q] = q0
    n_steps = (n_s - 1) * ratio
    taus = np.array([np.asarray(torque((k + 0.5) * h), float) for k in range(n_steps)])
    taus = taus.reshape(n_steps, -1)
    out = model._rk4(y, taus, float(h), ratio, n_s)
    return np.arange(n_s) * sample_dt, out[:, : model.r], out[:, model.r:]
