"""The truth's time integrator (the RK4 of the observer model, sec. 4.2, is
``estimation/discretisation.py``: the tree's one RK4).

- ``Newmark``: the truth integrator.  The full model's highest elastic frequencies are
  tens of kHz, so RK4 at 0.1 ms would blow up; the trapezoidal Newmark rule
  (beta = 1/4, gamma = 1/2) is unconditionally stable and conserves energy for linear
  systems.  It is made *linearly implicit*: eq. 2's matrices are evaluated at the
  explicit prediction x_p = x_n + h v_n + h^2/2 a_n (second-order accurate since the
  matrices vary on the slow rigid-motion time scale), then one linear solve
  (M + gamma h C + beta h^2 K) a_{n+1} = F tau - C v~ - K x~  gives a_{n+1}.
  ``corrector_iterations`` re-evaluates the matrices at the new state (fixed point).

Speed (the plant runs this in real time): a model may offer ``fast_newmark_step(x, v, a,
tau, h, beta, gamma, iters, n_steps) -> (x, v, a, steps_done, error)`` doing these same
steps in one call (FullModel with the numba backend: one kernel that assembles
M + gamma h C + beta h^2 K directly from the nodal matrices).  Otherwise (numpy backend,
other models) the step below runs with preallocated work vectors and a LAPACK dgesv
solve.  ``advance(tau, n)`` = n calls of ``step(tau)`` (same numbers), in one kernel call
when the model has the fast path: a 500 Hz plant holding the torque over 20 steps of
0.1 ms pays the Python overhead once per sample.  The state arrays ``x``, ``v``, ``a``
are fresh arrays after every step (safe to keep a reference).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv


class Newmark:
    """Linearly implicit Newmark integrator for M(x) a + C(x, v) v + K(x) x = F(x) tau.

    ``model`` provides ``matrices(q, q_dot) -> (M, C, K, F)`` and ``accel(x, v, tau)``
    (FullModel does).  State: t, x, v, a.
    """

    def __init__(self, model, h: float = 1e-4, x0=None, v0=None, tau0=None,
                 beta: float = 0.25, gamma: float = 0.5, corrector_iterations: int = 0, t0: float = 0.0):
        if not (np.isfinite(h) and h > 0):
            raise ValueError(f"step h must be positive, got {h}")
        if gamma < 0.5 or beta < 0.25 * (gamma + 0.5) ** 2 - 1e-12:
            raise ValueError("Newmark parameters not unconditionally stable (need gamma >= 1/2, "
                             "beta >= (gamma + 1/2)^2 / 4)")
        self.model, self.h, self.beta, self.gamma = model, float(h), beta, gamma
        self.iters = int(corrector_iterations)
        n, nq = model.n, model.n_q
        self.nq = nq
        self.x = np.zeros(n) if x0 is None else np.array(x0, float)
        self.v = np.zeros(n) if v0 is None else np.array(v0, float)
        if self.x.shape != (n,) or self.v.shape != (n,):
            raise ValueError(f"x0 and v0 must have shape ({n},)")
        tau0 = np.zeros(model.F_size if hasattr(model, "F_size") else len(model.mech.actuators)) \
            if tau0 is None else np.asarray(tau0, float)
        self.t = float(t0)
        self.a = model.accel(self.x, self.v, tau0)
        self._fast = getattr(model, "fast_newmark_step", None)
        self._buf = [np.empty(n) for _ in range(4)]  # x~, v~ and work for the generic step

    def step(self, tau: np.ndarray) -> None:
        """Advance one step h with the actuator torques tau held over the step."""
        self.advance(tau, 1)

    def advance(self, tau: np.ndarray, n_steps: int) -> None:
        """n_steps steps of h with tau held (the same numbers as n_steps calls of step).

        On a failure the state is the one after the steps that succeeded and the error is
        raised (FloatingPointError for a diverged step)."""
        h, b, g = self.h, self.beta, self.gamma
        n_steps = int(n_steps)
        if self._fast is not None:
            x, v, a, done, err = self._fast(self.x, self.v, self.a, tau, h, b, g, self.iters,
                                            n_steps)
            if done:
                self.x, self.v, self.a = x, v, a
            for _ in range(done):
                self.t += h
            if err is not None:
                if isinstance(err, FloatingPointError):
                    raise FloatingPointError(f"integration diverged at t={self.t:.6f}")
                raise err
            return
        tau = np.asarray(tau, float)
        for _ in range(n_steps):
            x, v, a, ok = self._step_generic(tau)
            if not ok:
                raise FloatingPointError(f"integration diverged at t={self.t:.6f}")
            self.x, self.v, self.a = x, v, a
            self.t += h

    def _step_generic(self, tau):
        h, b, g, nq = self.h, self.beta, self.gamma, self.nq
        x, v, a = self.x, self.v, self.a
        x_t, v_t, x_p, v_p = self._buf   # parts of x_{n+1}, v_{n+1} known now; prediction
        np.add(x, h * v, out=x_p)
        np.add(x_p, (0.5 - b) * h * h * a, out=x_t)
        np.add(x_p, 0.5 * h * h * a, out=x_p)
        np.add(v, (1 - g) * h * a, out=v_t)
        np.add(v, h * a, out=v_p)
        cg, cb = g * h, b * h * h
        for _ in range(self.iters + 1):
            M, C, K, F = self.model.matrices(x_p[:nq], v_p[:nq])
            A = M + cg * C + cb * K
            rhs = F @ tau - C @ v_t - K @ x_t
            _, _, a_new, info = _dgesv(A, rhs, overwrite_a=1, overwrite_b=1)
            if info > 0:
                raise np.linalg.LinAlgError("Singular matrix (Newmark iteration matrix)")
            x_p = x_t + cb * a_new
            v_p = v_t + cg * a_new
        ok = bool(np.isfinite(x_p).all() and np.isfinite(v_p).all())
        return x_p, v_p, a_new, ok
