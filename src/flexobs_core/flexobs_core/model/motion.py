"""The ``motion:`` section of a mechanism file (or a motion file of its own): the reference
motion's type and parameters, validated (SCHEMA.md; paper sec. 4.2's semicircle of the tip)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flexobs_core.model.schema import (
    MechanismError,
    _check_keys,
    _positive,
    _read_yaml,
    _req,
    _vector,
)

if TYPE_CHECKING:   # the mechanism parses its motion with this module
    from flexobs_core.model.mechanism import Mechanism

#: keys of each motion type (SCHEMA.md "Motion"); every type takes ``duration`` [s]
MOTION_TYPES = {"task": {"path", "radius", "delta", "hold"},
                "joint": {"waypoints"},
                "periodic": {"amplitude", "frequency_hz"}}


TASK_PATHS = ("semicircle", "line")


def parse_motion(d, q_names: list[str], where: str) -> dict:
    """Validate a motion spec (SCHEMA.md "Motion") against the coordinates ``q_names``;
    returns a plain dict (type, duration and the type's keys, held coordinates as indices)."""
    if not isinstance(d, dict):
        raise MechanismError(f"{where}: expected a mapping, got {type(d).__name__}")
    typ = d.get("type")
    if typ not in MOTION_TYPES:
        raise MechanismError(f"{where}: type must be one of {sorted(MOTION_TYPES)}, got {typ!r}")
    _check_keys(d, MOTION_TYPES[typ] | {"type", "duration"}, f"{where} (type {typ})")
    out = {"type": typ, "duration": _positive(_req(d, "duration", where), f"{where}: duration")}
    n = len(q_names)
    if typ == "task":
        path = d.get("path", "semicircle")
        if path not in TASK_PATHS:
            raise MechanismError(f"{where}: path must be one of {list(TASK_PATHS)}, got {path!r}")
        hold = d.get("hold", [])
        if isinstance(hold, str) or not isinstance(hold, list):
            raise MechanismError(f"{where}: hold must be a list of coordinate names, got {hold!r}")
        for h in hold:
            if h not in q_names:
                raise MechanismError(f"{where}: hold: '{h}' is not an ERLS coordinate ({q_names})")
        if len(set(hold)) != len(hold):
            raise MechanismError(f"{where}: hold: a coordinate is listed twice: {hold}")
        if n - len(hold) != 2:
            raise MechanismError(f"{where}: a tip (x, y) path needs exactly 2 free coordinates: "
                                 f"{n} coordinates - {len(hold)} held = {n - len(hold)}; hold "
                                 f"{n - 2} of {q_names}" if n >= 2 else
                                 f"{where}: a tip (x, y) path needs >= 2 coordinates, the mechanism "
                                 f"has {n}: use a 'joint' or 'periodic' motion")
        out.update(path=path, hold=[q_names.index(h) for h in hold])
        if path == "semicircle":
            out["radius"] = _positive(_req(d, "radius", where), f"{where}: radius")
            if "delta" in d:
                raise MechanismError(f"{where}: 'delta' belongs to path 'line', not 'semicircle'")
        else:
            out["delta"] = _vector(_req(d, "delta", where), 2, f"{where}: delta")
            if not np.hypot(*out["delta"]) > 0:
                raise MechanismError(f"{where}: delta must not be zero")
            if "radius" in d:
                raise MechanismError(f"{where}: 'radius' belongs to path 'semicircle', not 'line'")
    elif typ == "joint":
        wp = _req(d, "waypoints", where)
        if not isinstance(wp, list) or len(wp) < 2:
            raise MechanismError(f"{where}: waypoints must be a list of >= 2 configurations")
        out["waypoints"] = [_vector(w, n, f"{where}: waypoints[{i}]") for i, w in enumerate(wp)]
    else:
        out["amplitude"] = _vector(_req(d, "amplitude", where), n, f"{where}: amplitude")
        out["frequency_hz"] = _vector(_req(d, "frequency_hz", where), n, f"{where}: frequency_hz",
                                      positive=True)
        periods = np.asarray(out["frequency_hz"]) * out["duration"]
        if np.any(np.abs(periods - np.round(periods)) > 1e-9 * np.maximum(1.0, periods)):
            raise MechanismError(f"{where}: duration x frequency_hz must be whole numbers of periods "
                                 f"(rest at q* at both ends), got {periods.tolist()}")
    return out


def load_motion(path: str | Path, mech: Mechanism) -> dict:
    """A motion file (``--motion FILE``): a YAML mapping, the spec itself or ``{motion: spec}``."""
    path = Path(path)
    data = _read_yaml(path, "motion")
    if isinstance(data, dict) and set(data) == {"motion"}:
        data = data["motion"]
    return parse_motion(data, mech.q_names, f"{path}: motion")
