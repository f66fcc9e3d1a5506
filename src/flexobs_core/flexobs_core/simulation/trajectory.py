"""Reference motions as data (mechanism file ``motion:``, SCHEMA.md "Motion"); the paper's (sec.
4.2, the six-bar file's): the tip tracks a semicircle of radius 0.15 m in 3 s.

- ``quintic(tau)``: smooth time law s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity
  and acceleration at both ends).
- ``Semicircle``: tip path c + r [cos phi, sin phi], phi from pi to 0 (over the top); the
  apex is the tip position at q*, so q* lies on the path (the paper chooses q* "belonging
  to the desired trajectory").
- ``Line``: tip path through the tip at q* (at mid-time), tip* + delta (s - 1/2).
- ``inverse_kinematics``: n_q coordinates, 2 tip tasks: the coordinates ``hold`` (the
  six-bar: q3, link 5 keeps its orientation) keep their q* values, so the task Jacobian
  [J_tip; e_hold] is square.  Newton on q.
- joint-space motions: ``joint`` (waypoints of q, rest-to-rest quintic per segment),
  ``periodic`` (q* + a (1 - cos 2 pi f t) / 2, whole periods), and the default for a file
  without ``motion:``, the *excursion* q* + a sin(2 pi s(t / T)) of every coordinate, its
  amplitude sized by :func:`default_motion` to keep clear of singular configurations.
- ``ReferenceMotion``: q(t), q_dot(t), q_ddot(t) on a grid, and the computed torques of
  the *rigid-body* ERLS model (u = 0 rows of eq. 2):  S^T M S q_ddot + S^T M S_dot q_dot =
  S^T A tau;  cubic splines give them at any t.  The grid is cached on disk (cache.py).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from flexobs_core.cache import cached_arrays
from flexobs_core.model.full_model import FullModel


def quintic(tau):
    """s, ds/dtau, d2s/dtau2 of the quintic rest-to-rest law (tau clipped to [0, 1])."""
    t = np.clip(tau, 0.0, 1.0)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    ds = 30 * t**2 - 60 * t**3 + 30 * t**4
    dds = 60 * t - 180 * t**2 + 120 * t**3
    return s, ds, dds


@dataclass
class Semicircle:
    center: np.ndarray
    radius: float = 0.15
    duration: float = 3.0
    phi0: float = np.pi
    phi1: float = 0.0

    def __call__(self, t: float):
        """Tip position, velocity and acceleration at time t [s]."""
        T = self.duration
        s, ds, dds = quintic(t / T)
        dphi = self.phi1 - self.phi0
        phi = self.phi0 + dphi * s
        w = dphi * ds / T
        a = dphi * dds / T**2
        r = self.radius
        e = np.array([np.cos(phi), np.sin(phi)])
        n = np.array([-np.sin(phi), np.cos(phi)])
        return self.center + r * e, r * w * n, r * a * n - r * w**2 * e


@dataclass
class Line:
    """Tip path mid + delta (s - 1/2), s the quintic law over ``duration``."""

    mid: np.ndarray
    delta: np.ndarray
    duration: float

    def __call__(self, t: float):
        T = self.duration
        s, ds, dds = quintic(t / T)
        return self.mid + self.delta * (s - 0.5), self.delta * ds / T, self.delta * dds / T**2


def tip_jacobian(model: FullModel, q: np.ndarray):
    st = model.kin.state(q)
    Dz = model.kin.point_Dz(st.z, model.tip_link, model.tip_s)
    return st, Dz @ st.Z


def tip_convective(model: FullModel, st, qd: np.ndarray) -> np.ndarray:
    """d/dt(J_tip) q_dot: tip acceleration at q_ddot = 0."""
    zd = st.Z @ qd
    zc = model.kin.gamma_z(st, zd, zd)
    link, s = model.tip_link, model.tip_s
    th, w = st.z[3 * link + 2], zd[3 * link + 2]
    Dz = model.kin.point_Dz(st.z, link, s)
    return Dz @ zc - s * w**2 * np.array([np.cos(th), np.sin(th)])


def rigid_tip(model: FullModel, q: np.ndarray) -> np.ndarray:
    st = model.kin.state(q)
    return model.kin.point(st.z, model.tip_link, model.tip_s)


class MotionError(ValueError):
    """The mechanism cannot follow its motion (singular or unreachable configuration, bad
    spec); the message names the motion's source and the time."""


def inverse_kinematics(model: FullModel, tip: np.ndarray, hold_value, hold=2,
                       q_guess: np.ndarray | None = None, tol: float = 1e-12) -> np.ndarray:
    """q such that the rigid tip is at ``tip`` and q[hold] = hold_value (Newton on q);
    ``hold``: one index or a list of them (n_q - 2 held coordinates)."""
    q = np.array(model.mech.q_star if q_guess is None else q_guess, float)
    q[hold] = hold_value
    held = set(np.atleast_1d(hold).tolist())
    free = [i for i in range(model.n_q) if i not in held]
    for _ in range(50):
        st, J = tip_jacobian(model, q)
        r = model.kin.point(st.z, model.tip_link, model.tip_s) - tip
        if np.max(np.abs(r)) < tol:
            return q
        q[free] -= np.linalg.solve(J[:, free], r)
        if not np.all(np.isfinite(q)):
            break
    raise RuntimeError(f"inverse kinematics did not converge for tip {tip}")


def _model_fingerprint(model: FullModel, q: np.ndarray) -> tuple:
    """What the reference motion depends on, as numbers: the model's matrices and tip at ``q``
    (geometry, masses, stiffness, closure all enter them) and its tip definition.  Evaluated on
    a copy: the model's loop-closure warm start (and so the last bits of what it computes next)
    stays as the caller left it."""
    model = copy.deepcopy(model)
    qd = np.full(model.n_q, 0.1)
    M, C, K, F = model.matrices(q, qd)
    return (model.n_q, model.n, model.tip_link, float(model.tip_s), M, C, K, F, rigid_tip(model, q))


#: the default motion of a file without ``motion:`` (SCHEMA.md "Motion"): every coordinate
#: makes the excursion q* + a sin(2 pi s(t / T)) (out, through q*, to the other side, back, rest
#: to rest) in DEFAULT_DURATION s; a starts at DEFAULT_AMPLITUDE rad and is halved (at most
#: DEFAULT_HALVINGS times) until the loop closure converges on every point of a 121-point check
#: grid with cond(Phi_z) <= DEFAULT_COND_FACTOR x its value at q*, and, where the tip task is
#: square (n_q = 2), cond(J_tip) <= the same factor x its value at q* (clear of singularities)
DEFAULT_DURATION = 3.0
DEFAULT_AMPLITUDE = 0.4
DEFAULT_HALVINGS = 6
DEFAULT_COND_FACTOR = 10.0
#: a task Jacobian or closure Jacobian with a larger condition number on the grid is singular
#: for our purpose (the torques blow up): the motion is refused
MAX_COND = 1e6


def _excursion(spec, t):
    s, ds, dds = quintic(t / spec["duration"])
    a, T, w = np.asarray(spec["amplitude"], float), spec["duration"], 2 * np.pi
    return (a * np.sin(w * s), a * np.cos(w * s) * w * ds / T,
            a * (np.cos(w * s) * w * dds / T**2 - np.sin(w * s) * (w * ds / T) ** 2))


def joint_law(spec: dict, q_star: np.ndarray, t: float):
    """q, q_dot, q_ddot at t of a joint-space motion (``joint``, ``periodic``, ``excursion``)."""
    T = spec["duration"]
    if spec["type"] == "excursion":
        dq, dqd, dqdd = _excursion(spec, t)
        return q_star + dq, dqd, dqdd
    if spec["type"] == "periodic":
        a = np.asarray(spec["amplitude"], float)
        w = 2 * np.pi * np.asarray(spec["frequency_hz"], float)
        return q_star + a * (1 - np.cos(w * t)) / 2, a * w * np.sin(w * t) / 2, a * w**2 * np.cos(w * t) / 2
    W = np.asarray(spec["waypoints"], float)
    n_seg = len(W) - 1
    Ts = T / n_seg
    j = min(int(t // Ts), n_seg - 1)
    s, ds, dds = quintic((t - j * Ts) / Ts)
    d = W[j + 1] - W[j]
    return W[j] + d * s, d * ds / Ts, d * dds / Ts**2


def _spec_where(model: FullModel, spec: dict) -> str:
    return spec.get("source") or f"{model.mech.source}: motion"


def default_motion(model: FullModel, q_star: np.ndarray | None = None) -> dict:
    """The excursion spec of a file without ``motion:`` (rule above); MotionError if no
    amplitude keeps clear of singularities (q* itself is near one)."""
    mech = model.mech
    q_star = np.array(mech.q_star if q_star is None else q_star, float)
    m = copy.deepcopy(model)       # the caller's warm starts stay as they are
    kin = m.kin
    where = f"{mech.source}: default motion (no 'motion:' section)"

    def conds(q):
        st = kin.state(q)
        c = [np.linalg.cond(st.Phi_z)]
        if m.n_q == 2:
            c.append(np.linalg.cond(tip_jacobian(m, q)[1]))
        return np.array(c)

    try:
        c0 = conds(q_star)
    except RuntimeError as exc:
        raise MotionError(f"{where}: q_star {q_star.tolist()} does not close: {exc}") from None
    if not np.all(c0 < MAX_COND):
        raise MotionError(f"{where}: q_star {q_star.tolist()} is a singular configuration "
                          f"(condition numbers {c0.tolist()})")
    a = DEFAULT_AMPLITUDE
    for _ in range(DEFAULT_HALVINGS + 1):
        spec = {"type": "excursion", "duration": DEFAULT_DURATION, "amplitude": [a] * m.n_q,
                "source": where}
        kin.solve(q_star)
        ok = True
        for t in np.linspace(0.0, DEFAULT_DURATION, 121):
            try:
                c = conds(joint_law(spec, q_star, t)[0])
            except RuntimeError:
                ok = False
                break
            if not np.all(c <= DEFAULT_COND_FACTOR * c0):
                ok = False
                break
        if ok:
            return spec
        a /= 2
    raise MotionError(f"{where}: even an excursion of {2 * a:.3g} rad around q_star comes close "
                      "to a singular configuration: give the file a motion")


def motion_spec(model: FullModel, motion: dict | None = None, radius=None, duration=None,
                hold=None, q_star=None) -> dict:
    """The motion to follow: ``motion`` (a validated spec, mechanism.parse_motion), else the
    mechanism file's, else :func:`default_motion`; ``radius`` / ``duration`` / ``hold`` override
    the semicircle's radius, any motion's duration and a task motion's held coordinates."""
    spec = motion if motion is not None else model.mech.motion
    if spec is None:
        spec = default_motion(model, q_star)
    spec = copy.deepcopy(spec)
    where = _spec_where(model, spec)
    if radius is not None:
        if spec["type"] != "task" or spec["path"] != "semicircle":
            raise MotionError(f"{where}: a radius applies to a semicircle, but this motion is "
                              f"'{spec['type']}'" + (f" ({spec['path']})" if spec["type"] == "task" else ""))
        spec["radius"] = float(radius)
    if hold is not None:
        if spec["type"] != "task":
            raise MotionError(f"{where}: held coordinates apply to a task motion, not '{spec['type']}'")
        spec["hold"] = [int(h) for h in np.atleast_1d(hold)]
    if duration is not None:
        if spec["type"] == "periodic":
            raise MotionError(f"{where}: a periodic motion's duration is its number of periods: "
                              "change it in the file")
        spec["duration"] = float(duration)
    return spec


class ReferenceMotion:
    """Reference: joint trajectories and rigid computed torques (Figs. 3, 4) of a motion spec.

    ``motion``: a spec (``mechanism.parse_motion``; default: the mechanism's ``motion:``, else
    the default excursion); ``radius``, ``duration``, ``hold`` override it (:func:`motion_spec`).
    Attributes: ``spec``, ``duration``, ``t`` and the grid ``Q, Qd, Qdd, Tau``; task motions
    also ``path``, ``hold`` (the held index, or the list when not exactly one), ``hold_value``.
    Raises :class:`MotionError` when the mechanism cannot follow the motion."""

    def __init__(self, model: FullModel, radius: float | None = None, duration: float | None = None,
                 hold=None, dt_grid: float = 1e-3, q_star: np.ndarray | None = None,
                 motion: dict | None = None):
        if not all(x is None or x > 0 for x in (radius, duration)) or not dt_grid > 0:
            raise ValueError("radius, duration and dt_grid must be positive")
        self.model = model
        self.q_star = np.array(model.mech.q_star if q_star is None else q_star, float)
        self.spec = spec = motion_spec(model, motion, radius, duration, hold, self.q_star)
        self.duration = duration = spec["duration"]
        self.where = _spec_where(model, spec)
        self.kind = spec["type"]
        if self.kind == "task":
            tip_star = rigid_tip(model, self.q_star)
            if spec["path"] == "semicircle":
                r = spec["radius"]
                self.path = Semicircle(tip_star - np.array([0.0, r]), r, duration)
            else:
                self.path = Line(tip_star, np.asarray(spec["delta"], float), duration)
            self.holds = list(spec["hold"])
            self.hold = self.holds[0] if len(self.holds) == 1 else self.holds
            self.hold_value = self.q_star[self.hold]
        n = int(round(duration / dt_grid)) + 1
        self.t = np.linspace(0.0, duration, n)
        # the grid is the same numbers for the same model and motion: computed once per
        # machine (flexobs_core.cache; ~2.7 s for the six-bar), loaded bit for bit after
        key = ("ReferenceMotion", _model_fingerprint(model, self.q_star),
               repr(sorted((k, v) for k, v in spec.items() if k != "source")), dt_grid, self.q_star)
        g = cached_arrays("reference-motion", key, lambda: self._solve_grid(n))
        self.Q, self.Qd, self.Qdd, self.Tau = g["Q"], g["Qd"], g["Qdd"], g["Tau"]
        #: condition numbers of the task Jacobian [J_tip; e_hold] (task motions; NaN for joint
        #: motions) and of Phi_z along the grid
        self.cond_task, self.cond_closure = g["cond_task"], g["cond_closure"]
        Q, Qd, Tau = self.Q, self.Qd, self.Tau
        self._sq = CubicSpline(self.t, Q)
        self._sqd = CubicSpline(self.t, Qd)
        self._stau = CubicSpline(self.t, Tau)

    def _solve_grid(self, n: int) -> dict[str, np.ndarray]:
        """Kinematics along the motion and the rigid computed torques on the grid."""
        model = self.model
        nq = model.n_q
        Q, Qd, Qdd, Tau = (np.zeros((n, nq)) for _ in range(4))
        cond_task, cond_closure = np.full(n, np.nan), np.zeros(n)
        points = self._task_points(n, cond_task, cond_closure) if self.kind == "task" \
            else self._joint_points(n, cond_closure)
        for k, q, qd, qdd in points:
            M, C, _, F = model.matrices(q, qd)
            Tau[k] = np.linalg.solve(F[:nq], M[:nq, :nq] @ qdd + C[:nq, :nq] @ qd)
            Q[k], Qd[k], Qdd[k] = q, qd, qdd
        if not (np.all(np.isfinite(Tau)) and np.all(cond_closure < MAX_COND)):
            k = int(np.argmax(~np.isfinite(Tau).all(axis=1) | (cond_closure >= MAX_COND)))
            raise MotionError(f"{self.where}: singular configuration at t={self.t[k]:.3f} s "
                              f"(q = {np.round(Q[k], 4).tolist()}, cond(Phi_z) = {cond_closure[k]:.3g})")
        return {"Q": Q, "Qd": Qd, "Qdd": Qdd, "Tau": Tau, "cond_task": cond_task,
                "cond_closure": cond_closure}

    def _joint_points(self, n, cond_closure):
        kin = self.model.kin
        for k in range(n):
            q, qd, qdd = joint_law(self.spec, self.q_star, self.t[k])
            try:
                st = kin.state(q)
            except RuntimeError as exc:
                raise MotionError(f"{self.where}: the mechanism cannot assemble at t={self.t[k]:.3f} s "
                                  f"(q = {np.round(q, 4).tolist()}): {exc}") from None
            cond_closure[k] = np.linalg.cond(st.Phi_z)
            yield k, q, qd, qdd

    def _task_points(self, n, cond_task, cond_closure):
        """IK along the tip path, joint rates/accelerations (task motions)."""
        model = self.model
        nq = model.n_q
        hold, nh = self.hold, len(self.holds)
        # march backwards from the mid-time (where the path passes through the tip at q*) to
        # the start, then forward: stays on the q* branch
        order = list(range(n // 2, -1, -1)) + list(range(n // 2 + 1, n))
        q = self.q_star.copy()
        Qmid = None
        for k in order:
            if k == n // 2 + 1:
                q = Qmid.copy()
            p, v, a = self.path(self.t[k])
            try:
                q = inverse_kinematics(model, p, self.hold_value, hold, q)
            except RuntimeError as exc:
                raise MotionError(f"{self.where}: the tip cannot follow the path at t={self.t[k]:.3f} s "
                                  f"(tip {np.round(p, 4).tolist()} m): {exc}") from None
            st, J = tip_jacobian(model, q)
            Jt = np.vstack([J, np.eye(nq)[hold]])
            cond_task[k], cond_closure[k] = np.linalg.cond(Jt), np.linalg.cond(st.Phi_z)
            if not cond_task[k] < MAX_COND:
                raise MotionError(f"{self.where}: singular tip task at t={self.t[k]:.3f} s "
                                  f"(q = {np.round(q, 4).tolist()}, cond {cond_task[k]:.3g})")
            qd = np.linalg.solve(Jt, np.r_[v, np.zeros(nh)])
            st = model.kin.state(q)
            qdd = np.linalg.solve(Jt, np.r_[a - tip_convective(model, st, qd), np.zeros(nh)])
            if k == n // 2:
                Qmid = q
            yield k, q, qd, qdd

    def q(self, t):
        return self._sq(np.clip(t, 0, self.duration))

    def qd(self, t):
        return self._sqd(np.clip(t, 0, self.duration)) * (0 <= t <= self.duration)

    def torque(self, t: float) -> np.ndarray:
        """Computed torque at t; after the motion the rest torque (zero for a horizontal plane)."""
        if t >= self.duration:
            return self.Tau[-1].copy()
        return self._stau(max(t, 0.0))

    def tip(self, t: float) -> np.ndarray:
        """The reference tip position at t: the path's (task motions), else the rigid tip of q(t)."""
        t = min(max(t, 0.0), self.duration)
        if self.kind == "task":
            return self.path(t)[0]
        if getattr(self, "_tip_model", None) is None:   # a copy: the model's warm start stays
            self._tip_model = copy.deepcopy(self.model)
        return rigid_tip(self._tip_model, self.q(t))
