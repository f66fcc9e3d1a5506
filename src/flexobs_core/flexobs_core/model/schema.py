"""Validation helpers of the mechanism file schema (SCHEMA.md), shared by the mechanism and
its motion: required keys, unknown keys, positive numbers, vectors; :class:`MechanismError`
names the file and the key at fault."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml


class MechanismError(ValueError):
    """A mechanism file is malformed; the message says what and where."""


# ---------------------------------------------------------------------- loading
def _req(d: dict, key: str, where: str):
    if key not in d:
        raise MechanismError(f"{where}: missing key '{key}'")
    return d[key]


def _check_keys(d, allowed: set[str], where: str) -> None:
    if not isinstance(d, dict):
        raise MechanismError(f"{where}: expected a mapping, got {type(d).__name__}")
    unknown = set(d) - allowed
    if unknown:
        raise MechanismError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")


def _positive(x, where: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise MechanismError(f"{where}: expected a number, got {x!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise MechanismError(f"{where}: must be a positive finite number, got {x!r}")
    return v


def _read_yaml(path: Path, what: str):
    """The parsed YAML of ``path``; MechanismError naming the file when absent or malformed."""
    if not path.is_file():
        raise MechanismError(f"{what} file not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise MechanismError(f"{path}: not valid YAML: {exc}") from None


def _vector(v, n: int, where: str, positive: bool = False) -> list[float]:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise MechanismError(f"{where}: expected {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        kind = "positive finite" if positive else "finite"
        raise MechanismError(f"{where}: expected {n} {kind} numbers (one per coordinate), got {v!r}")
    return a.tolist()
