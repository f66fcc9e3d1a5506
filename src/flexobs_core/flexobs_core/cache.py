"""A disk cache for derived arrays that are slow to compute and fully determined by their inputs.

Used where start-up time is a user-visible cost (issue #13): the reference motion's inverse
kinematics and computed torques (~2.7 s for the six-bar's 3001-point grid) are the same numbers
every time the plant starts with the same mechanism and motion, so they are computed once per
machine and loaded bit for bit afterwards (``np.save``/``np.load`` keep every bit).

The key of an entry is the SHA-256 of

* the caller's key parts (numbers, strings, arrays: e.g. a model fingerprint, the motion's
  parameters), and
* :func:`source_fingerprint`: the bytes of every ``.py`` file of ``flexobs_core``, so any edit of
  the core invalidates every entry (no stale numbers after a change of the physics).

Location: ``$FLEXOBS_CACHE_DIR``, else ``$XDG_CACHE_HOME/flexobs``, else ``~/.cache/flexobs``;
``FLEXOBS_CACHE_DIR=off`` disables it.  Entries are written atomically (temporary file + rename);
an unreadable or corrupt entry is recomputed and rewritten, never trusted; an unwritable
directory only costs the recomputation.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterable
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["cache_dir", "cached_arrays", "source_fingerprint"]


def cache_dir() -> Path | None:
    """The cache directory, or None when disabled (``FLEXOBS_CACHE_DIR=off``)."""
    env = os.environ.get("FLEXOBS_CACHE_DIR")
    if env:
        return None if env.lower() in ("off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "flexobs"


@lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """SHA-256 of every ``.py`` file of the flexobs_core package (names and bytes)."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _digest(parts: Iterable) -> str:
    h = hashlib.sha256(source_fingerprint().encode())
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"array{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"\x00")
    return h.hexdigest()


def cached_arrays(kind: str, key_parts: Iterable, compute: Callable[[], dict[str, np.ndarray]]
                  ) -> dict[str, np.ndarray]:
    """``compute()`` (a dict of arrays), or its saved result for the same ``kind`` and key.

    ``kind`` names the entry's family (a file-name prefix); the arrays must be numeric (no
    object arrays: they are loaded with ``allow_pickle=False``).
    """
    d = cache_dir()
    if d is None:
        return compute()
    f = d / f"{kind}-{_digest(key_parts)[:32]}.npz"
    if f.is_file():
        try:
            with np.load(f, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass   # corrupt or truncated: recompute and overwrite below
    out = compute()
    with contextlib.suppress(OSError):
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{kind}-", suffix=".npz", dir=d)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **out)
            os.replace(tmp, f)
        except OSError:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return out
