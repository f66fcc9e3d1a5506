"""The one numba shim of the compiled backend, and the one backend choice.

``njit``: a kernel callable from Python; ``njit_internal``: called from numba code only (no
CPython wrapper to compile).  Both ``cache=True`` (compiled once per machine into
``__pycache__``; :mod:`flexobs_core.kernels` clears those caches when any kernel source
changes) and ``nogil``; no fastmath (strict IEEE order: the same bits wherever a kernel is
compiled).  Without numba the decorators are the identity, ``HAVE_NUMBA`` is False and every
model uses its numpy path.
"""
from __future__ import annotations

import os

try:  # pragma: no cover - exercised by the environment, not by a test
    import numba

    HAVE_NUMBA = True
    njit = numba.njit(cache=True, nogil=True)
    njit_internal = numba.njit(cache=True, nogil=True, no_cpython_wrapper=True)
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(f):
        return f

    njit_internal = njit

BACKENDS = ("numpy", "numba")


def resolve_backend(backend: str | None = None) -> str:
    """"numpy" or "numba" from a request: None/"auto" = $FLEXOBS_BACKEND, else numba if present.

    Raises ValueError for an unknown name, ImportError for "numba" without numba."""
    if backend is None or backend == "auto":
        backend = os.environ.get("FLEXOBS_BACKEND", "auto").strip().lower() or "auto"
        if backend == "auto":
            return "numba" if HAVE_NUMBA else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS} or 'auto', got {backend!r}")
    if backend == "numba" and not HAVE_NUMBA:
        raise ImportError("backend='numba' needs the numba package (pip install numba)")
    return backend
