"""Compile (or load from numba's cache) every kernel of the full model and of the truth's
Newmark steps, ahead of a real-time loop: ``python -m flexobs_core.simulation.warmup``."""
from __future__ import annotations

import time

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.integrators import Newmark


def warmup(mechanism=None) -> float:
    """Compile (first run on a machine) or load from the cache every kernel the full model
    uses, so that a real-time loop never pays it; returns the seconds it took.  The plant
    node can call this at start-up; ``python -m flexobs_core.simulation.warmup`` does it from a
    shell (e.g. in a setup step)."""
    t0 = time.perf_counter()
    fm = FullModel(mechanism, backend="numba")
    q = np.array(fm.mech.q_star, float)
    qd = np.full(fm.n_q, 0.1)
    x = np.r_[q, np.zeros(fm.n_u)]
    xd = np.r_[qd, np.zeros(fm.n_u)]
    tau = np.zeros(fm.A_act.shape[1])
    fm.matrices(q, qd)
    fm.matrices(q, qd)                    # cached-state path
    fm.accel(x + 1e-9, xd, tau)
    fm.accel(x + 1e-9, xd, tau)
    st = fm.kin.state(q + 1e-9)
    fm.kin.Sdot(st, qd)
    fm.kin.Sdot_qdot(st, qd)
    fm.kin.solve(q)
    fm.kin.solve(q, z_guess=st.z)
    integ = Newmark(fm, 1e-4, x0=x, v0=xd, tau0=tau)
    integ.step(tau)
    integ.advance(tau, 2)
    return time.perf_counter() - t0


if __name__ == "__main__":  # pragma: no cover
    from flexobs_core.kernels.jit import HAVE_NUMBA
    if not HAVE_NUMBA:
        raise SystemExit("numba is not installed: nothing to compile (numpy backend)")
    print(f"flexobs_core.simulation.warmup: kernels ready in {warmup():.2f} s")
