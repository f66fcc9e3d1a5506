"""Time integrators.

- ``rk4_step``: classic fourth-order Runge-Kutta (the paper's discretisation of the
  observer model, sec. 4.2).  Explicit: stable only for omega_max h <= 2.78.
- ``Newmark``: the truth integrator.  The full model's highest elastic frequencies are
  tens of kHz, so RK4 at 0.1 ms would blow up; the trapezoidal Newmark rule
  (beta = 1/4, gamma = 1/2) is unconditionally stable and conserves energy for linear
  systems.  It is made *linearly implicit*: eq. 2's matrices are evaluated at the
  explicit prediction x_p = x_n + h v_n + h^2/2 a_n (second-order accurate since the
  matrices vary on the slow rigid-motion time scale), then one linear solve
  (M + gamma h C + beta h^2 K) a_{n+1} = F tau - C v~ - K x~  gives a_{n+1}.
  ``corrector_iterations`` re-evaluates the matrices at the new state (fixed point).
"""
from __future__ import annotations

import numpy as np


def rk4_step(f, t: float, y: np.ndarray, h: float, u) -> np.ndarray:
    """One RK4 step of y' = f(t, y, u) with u held constant over the step."""
    k1 = f(t, y, u)
    k2 = f(t + h / 2, y + h / 2 * k1, u)
    k3 = f(t + h / 2, y + h / 2 * k2, u)
    k4 = f(t + h, y + h * k3, u)
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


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

    def step(self, tau: np.ndarray) -> None:
        """Advance one step h with the actuator torques tau held over the step."""
        h, b, g, nq = self.h, self.beta, self.gamma, self.nq
        x, v, a = self.x, self.v, self.a
        x_t = x + h * v + (0.5 - b) * h * h * a      # parts of x_{n+1}, v_{n+1} known now
        v_t = v + (1 - g) * h * a
        x_p, v_p = x + h * v + 0.5 * h * h * a, v + h * a  # explicit prediction
        for _ in range(self.iters + 1):
            M, C, K, F = self.model.matrices(x_p[:nq], v_p[:nq])
            A = M + g * h * C + b * h * h * K
            rhs = F @ tau - C @ v_t - K @ x_t
            a_new = np.linalg.solve(A, rhs)
            x_p = x_t + b * h * h * a_new
            v_p = v_t + g * h * a_new
        if not (np.all(np.isfinite(x_p)) and np.all(np.isfinite(v_p))):
            raise FloatingPointError(f"integration diverged at t={self.t:.6f}")
        self.x, self.v, self.a = x_p, v_p, a_new
        self.t += h
