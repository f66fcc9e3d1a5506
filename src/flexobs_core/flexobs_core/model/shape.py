"""Deformed shape of a planar flexible-link mechanism: what the markers and the animation draw.

From a state of the full model x = [q; u] (the plant's truth, the full-order filter) or of the
reduced model p = [q; u_m; eta] (through x = H(q, q*) p, ``ReducedModel.expand``), the centre
line of every link is

    rigid ERLS position (Kinematics.nodal_positions, straight between the nodes)
    + scale x elastic displacement: the nodal b_elastic = P u, in link axes (FullModel.rotate_rows),
      interpolated inside each element by its shape functions (beam.shape_functions: linear
      axial, cubic Hermite transverse: exact for end-loaded beams), turned back to global axes.

``scale`` magnifies the elastic part only (displacements are micrometres to millimetres on
links of decimetres); at the nodes the points are the model's own nodal positions
r(q) + scale P u. Joints are drawn at their node of the first link the joint lists (the owner
of the shared translations); the tip is the tip node. Nothing here imports ROS.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from flexobs_core.model import beam
from flexobs_core.model.full_model import FullModel

#: points per element along each link's centre line (the cubic's shape is smooth at 8)
DEFAULT_SAMPLES = 8


class ShapeError(ValueError):
    """A state that does not fit the mechanism; the message says what and where."""


@dataclass
class Shape:
    """One drawn configuration, global axes [m]."""

    links: list[np.ndarray]      # per link: (k, 2) centre-line points from the link's first point
    joints: np.ndarray           # (n_joints, 2), in mech.joints order
    tip: np.ndarray              # (2,)
    nodes: np.ndarray            # (N, 3): x, y, theta of every node (rigid + scale x elastic)


def _strip_hz(names) -> list[str]:
    # the reduced model names its modal amplitudes 'eta1(13.2Hz)': the frequency label is a
    # rounding of a computed value, so names are compared without it
    return [re.sub(r"\(.*\)$", "", str(n)) for n in names]


class MechanismShape:
    """Deformed-shape reconstruction for one mechanism (see the module docstring).

    ``full``: the nominal FullModel; ``reduced``: its ReducedModel (needed only for reduced
    states); ``samples_per_element``: centre-line points per element (>= 1)."""

    def __init__(self, full: FullModel, reduced=None, samples_per_element: int = DEFAULT_SAMPLES):
        k = int(samples_per_element)
        if k < 1 or k != samples_per_element:
            raise ShapeError(f"samples_per_element must be an integer >= 1, got {samples_per_element!r}")
        self.full, self.reduced, self.mech = full, reduced, full.mech
        self.name = self.mech.name
        self.n_q, self.n = full.n_q, full.n
        self.link_names = [lk.name for lk in self.mech.links]
        a_, b_, xi_, link_, N_ = [], [], [], [], []
        self._slices = []
        for li, lk in enumerate(self.mech.links):
            start = len(xi_)
            n_el = len(lk.nodes) - 1
            for e in range(n_el):
                a, b = int(lk.nodes[e]), int(lk.nodes[e + 1])
                Le = float(lk.node_s[e + 1] - lk.node_s[e])
                xis = np.arange(k + 1 if e == n_el - 1 else k) / k
                for xi in xis:
                    Nm, _ = beam.shape_functions(float(xi), Le)
                    a_.append(a)
                    b_.append(b)
                    xi_.append(float(xi))
                    link_.append(li)
                    N_.append(Nm)
            self._slices.append(slice(start, len(xi_)))
        self._a, self._b = np.array(a_, int), np.array(b_, int)
        self._xi = np.array(xi_)[:, None]
        self._link = np.array(link_, int)
        self._N = np.array(N_)                                     # (n_samples, 2, 6)
        self._idx6 = np.stack([3 * self._a, 3 * self._a + 1, 3 * self._a + 2,
                               3 * self._b, 3 * self._b + 1, 3 * self._b + 2], axis=1)
        self._joint_nodes = np.array([self.mech.node_at(j.links[0], j.point) for j in self.mech.joints],
                                     int)
        self.joint_names = [j.name for j in self.mech.joints]
        self.tip_node = int(full.tip_node)

    # ---------------------------------------------------------------- states
    def full_state(self, p, names=None, where: str = "state") -> np.ndarray:
        """x = [q; u] of the full model from a FlexState's p: the full coordinates themselves
        (len n: the plant's truth, filter 'full') or reduced ones (len r: x = H(q, q*) p).
        ``names`` (the message's p_names, optional) are checked against the model's."""
        p = np.asarray(p, float).ravel()
        red = self.reduced
        if not np.all(np.isfinite(p)):
            raise ShapeError(f"{where}: p has non-finite values")
        if len(p) == self.n:
            return p.copy()
        if red is not None and len(p) == red.r:
            if names is not None and len(names) and _strip_hz(names) != _strip_hz(red.p_names):
                raise ShapeError(f"{where}: p_names {list(names)} are not those of the reduced model "
                                 f"of '{self.name}' ({red.p_names}): is the mechanism the estimator's?")
            return red.expand(p)
        sizes = f"{self.n} (full)" + (f" or {red.r} (reduced)" if red is not None else "")
        raise ShapeError(f"{where}: p has {len(p)} coordinates; mechanism '{self.name}' has {sizes}: "
                         "is the mechanism the estimator's?")

    # ---------------------------------------------------------------- shape
    def shape(self, x, scale: float = 1.0) -> Shape:
        """The deformed mechanism at full state x with the elastic part times ``scale``."""
        x = np.asarray(x, float)
        if x.shape != (self.n,):
            raise ShapeError(f"x must have {self.n} values (full model of '{self.name}'), got {x.shape}")
        if not np.isfinite(scale):
            raise ShapeError(f"scale must be finite, got {scale}")
        full, kin = self.full, self.full.kin
        z = kin.solve(x[: self.n_q])
        rigid = kin.nodal_positions(z)                       # (3N,) r(q)
        el = full.P @ x[self.n_q:]                           # (3N,) b_elastic = P u, global
        nodes = (rigid + scale * el).reshape(-1, 3)
        d = full.rotate_rows(z, el)[self._idx6]              # (n, 6) element dofs, link axes
        w = np.einsum("nij,nj->ni", self._N, d)              # (n, 2) axial, transverse
        th = z[2::3][self._link]
        c, s = np.cos(th), np.sin(th)
        eg = np.stack([c * w[:, 0] - s * w[:, 1], s * w[:, 0] + c * w[:, 1]], axis=1)
        r2 = rigid.reshape(-1, 3)[:, :2]
        pts = (1.0 - self._xi) * r2[self._a] + self._xi * r2[self._b] + scale * eg
        return Shape(links=[pts[sl] for sl in self._slices], joints=nodes[self._joint_nodes, :2],
                     tip=nodes[self.tip_node, :2].copy(), nodes=nodes)

    def tip_covariance(self, p, cov, scale: float = 1.0, where: str = "state") -> np.ndarray:
        """Covariance (2x2, global axes) of the *drawn* tip, rigid(q) + scale x tip elastic, from
        the covariance of p (``cov``: that of [p; p_dot] as FlexState carries it, or of p): J P J^T
        with J = [d tip/dq, scale on the tip's elastic coordinates]. At scale 1 it is the tip
        position's covariance, the estimator's /flexobs/tip_pose (observer.estimate); at scale S
        the rigid part stays true size and the elastic part is magnified as in the drawing."""
        from flexobs_core.simulation.trajectory import tip_jacobian
        p = np.asarray(p, float).ravel()
        n, nq, red = len(p), self.n_q, self.reduced
        cov = np.asarray(cov, float).ravel()
        for dim in (2 * n, n):
            if cov.size == dim * dim:
                P = cov.reshape(dim, dim)[:n, :n]
                break
        else:
            raise ShapeError(f"{where}: covariance has {cov.size} values, not (2 x {n})^2 or {n}^2")
        if n == self.n:
            el = nq + np.asarray(self.full.tip_u)
        elif red is not None and n == red.r:
            el = np.asarray(red.tip_p)
        else:
            raise ShapeError(f"{where}: p has {n} coordinates; mechanism '{self.name}' has {self.n} (full)"
                             + (f" or {red.r} (reduced)" if red is not None else ""))
        if np.any(el < nq):
            raise ShapeError(f"{where}: the tip of '{self.name}' has a fixed translation: no covariance")
        J = np.zeros((2, n))
        J[:, :nq] = tip_jacobian(self.full, p[:nq])[1]
        J[0, el[0]] += scale
        J[1, el[1]] += scale
        return J @ P @ J.T

    def bounds(self, shapes, margin: float = 0.05) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) around every point of ``shapes``, plus ``margin`` x the span."""
        pts = np.vstack([np.vstack(sh.links) for sh in shapes])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = margin * max(float(np.max(hi - lo)), 1e-9)
        return lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad


def covariance_ellipse(center, cov, k: float = 2.0, n: int = 48) -> np.ndarray | None:
    """(n + 1, 2) closed polygon of the k-sigma ellipse of a 2x2 covariance around ``center``;
    None if the covariance is not finite. Negative eigenvalues (round-off) count as 0."""
    cov = np.asarray(cov, float)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        return None
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    ax = k * np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    circle = np.stack([ax[0] * np.cos(t), ax[1] * np.sin(t)], axis=1)
    return np.asarray(center, float) + circle @ V.T


def load_shape(mechanism: str | None = None, reduced: bool = True,
               samples_per_element: int = DEFAULT_SAMPLES) -> MechanismShape:
    """MechanismShape of a mechanism file ("" / None: the packaged six-bar), with the reduced
    model the estimator builds for it (estimation.observer.make_observer's: ReducedModel(FullModel(mech)))."""
    from flexobs_core.model.mechanism import load_mechanism
    full = FullModel(load_mechanism(mechanism or None))
    red = None
    if reduced:
        from flexobs_core.reduction.reduced_model import ReducedModel
        red = ReducedModel(full)
    return MechanismShape(full, red, samples_per_element)
