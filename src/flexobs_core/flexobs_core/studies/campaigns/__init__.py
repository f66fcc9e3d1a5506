"""Campaigns of seeded offline studies on one machine or a Dask cluster (issue 19).

``engines``: where the runs execute (local processes, Dask); ``spec``: the sweep file
(``./flexobs campaign SPEC.yaml``: a grid or list over study parameters x a seed range);
``run``: the worker function of one run, the summary table and the plots.  The payload
sensitivity (``flexobs_core.studies.sensitivity``, eq. 21) runs on the same engines.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

_PKG = Path(__file__).resolve().parents[2]   # the flexobs_core package


def code_digest() -> str:
    """sha256 (16 hex) of this flexobs_core's Python sources: two processes with the same
    digest run the same code (the basis of 'same seeds, same numbers' across machines)."""
    h = hashlib.sha256()
    for p in sorted(_PKG.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        h.update(str(p.relative_to(_PKG)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def worker_probe() -> dict:
    """What a worker must share with the client: flexobs_core's code and numpy's version."""
    import numpy
    return {"flexobs_core": code_digest(), "numpy": numpy.__version__}


def mechanism_ref(path: str | None):
    """A mechanism file as data for a worker (no shared file system needed): ``None`` (the
    default six-bar, the package's own) or ``(source, sha, parsed YAML)``; MechanismError
    naming the file when it is absent or invalid."""
    if path is None:
        return None
    import yaml

    from flexobs_core.model.mechanism import MechanismError, mechanism_from_dict
    p = Path(path)
    if not p.is_file():
        raise MechanismError(f"mechanism file not found: {p}")
    text = p.read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MechanismError(f"{p}: not valid YAML: {exc}") from None
    mechanism_from_dict(data, source=str(path))  # validate here, in one line, not in every worker
    return (str(path), hashlib.sha256(text.encode()).hexdigest()[:16], data)


_MECH = {}


def resolve_mechanism(ref):
    """(cache key, Mechanism or None) of a :func:`mechanism_ref` (or a plain path, or None)."""
    if ref is None:
        return None, None
    if isinstance(ref, str):
        from flexobs_core.model.mechanism import load_mechanism
        if ("path", ref) not in _MECH:
            _MECH["path", ref] = load_mechanism(ref)
        return ("path", ref), _MECH["path", ref]
    source, sha, data = ref
    if sha not in _MECH:
        from flexobs_core.model.mechanism import mechanism_from_dict
        _MECH[sha] = mechanism_from_dict(data, source=source)
    return sha, _MECH[sha]
