"""The compiled (numba) backend: twins of the numpy reference functions of ``model``,
``reduction`` and ``estimation``, checked against them by the agreement tests.

======================  ===================================================================
``jit``                 the numba shim (``njit``, ``njit_internal``), ``resolve_backend``
``linalg``              the one small dense LU (lu_factor, lu_solve_vec, lu_solve), solve, spd_solve
``closure_kernels``     the one loop closure (eq. 1): warm start, solve, Z, convective terms
``fast_kernels``        Kinematics structure packs, S, S_dot (eq. 1) on ``closure_kernels``
``model_kernels``       the full model's eq. 2 (M_bar, C_bar, K_bar, F_bar, accelerations)
``newmark_kernels``     n Newmark steps of the truth in one call
``reduction_kernels``   reduced model layout, its closure call, boundary rotation
``reduced_matrices``    eq. 7 (M~, C~, K~, F~), eq. 9 accelerations, RK4 run
``observer_kernels``    the EKF interval: predict (eqs. 10-12), update (eqs. 13-15), tip
======================  ===================================================================

Stale machine code: numba keys a module's cache on that file alone, but these modules call
(and inline) each other, so an edit of one could leave the others' cached code stale.  On
import, this package compares the SHA-256 of all its sources with the one recorded next to
the caches (``__pycache__/flexobs-kernels.sha256``); when they differ it removes every cache
file of the package (``*.nbi``/``*.nbc``) and records the new hash: any kernel edit recompiles
all kernels, and an unchanged tree loads them all from the cache.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

_HERE = Path(__file__).resolve().parent
STAMP = _HERE / "__pycache__" / "flexobs-kernels.sha256"


def sources_digest() -> str:
    """SHA-256 of every ``.py`` file of this package (names and bytes)."""
    h = hashlib.sha256()
    for f in sorted(_HERE.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def clear_stale_caches() -> int:
    """Remove the package's numba cache files when its sources changed; their count."""
    digest = sources_digest()
    try:
        if STAMP.read_text().strip() == digest:
            return 0
    except OSError:
        pass
    n = 0
    try:
        STAMP.parent.mkdir(exist_ok=True)
        for f in list(STAMP.parent.glob("*.nbi")) + list(STAMP.parent.glob("*.nbc")):
            f.unlink(missing_ok=True)
            n += 1
        tmp = STAMP.with_suffix(f".{digest[:8]}.tmp")
        tmp.write_text(digest + "\n")
        tmp.replace(STAMP)
    except OSError:   # a read-only install: numba then cannot cache there either
        pass
    return n


clear_stale_caches()
