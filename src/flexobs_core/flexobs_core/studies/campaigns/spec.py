"""The campaign file of ``./flexobs campaign SPEC.yaml``: a sweep over study parameters.

```yaml
name: noise_and_payload          # free text (default: the file's stem)
description: ...                 # free text
seeds: {start: 0, count: 10}     # the runs of every point: seeds start .. start+count-1
                                 # (or a list of seeds: [0, 1, 2, 7])
fixed:                           # parameters of every point (default: PARAMETERS below)
  duration: 1.5
grid:                            # the cartesian product of these lists ...
  payload_factor: [1.0, 1.5, 2.0]
  noise_scale: [0.5, 1.0, 2.0]
points:                          # ... and/or an explicit list of points (each a mapping)
  - {payload_factor: 1.0, q_model: 1.0e-5}
```

A point = ``fixed`` updated by one grid combination, or by one entry of ``points`` (with both
``grid`` and ``points``: the grid's points, then the listed ones).  Run (point, seed) is one
``run_study`` with that noise seed: the same seed at every point (common random numbers: the
points differ only by their parameters).  Unknown keys and parameters, values of the wrong
type or range are :class:`CampaignSpecError` naming the file and the item.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from flexobs_core.model.mechanism import DATA_DIR


class CampaignSpecError(ValueError):
    """A campaign file that cannot be run: the message names the file and the item."""


def _number(lo: float, lo_open: bool):
    def check(v, where):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (v <= lo if lo_open else v < lo):
            rel = ">" if lo_open else ">="
            raise CampaignSpecError(f"{where}: must be a finite number {rel} {lo:g}, got {v!r}")
        return float(v)
    return check


def _choice(*options):
    def check(v, where):
        if v not in options:
            raise CampaignSpecError(f"{where}: must be one of {', '.join(map(repr, options))}, got {v!r}")
        return v
    return check


def _duration(v, where):
    return None if v is None else _number(0.0, True)(v, where)


def _mechanism(v, where):
    if v is None:
        return None
    if not isinstance(v, str) or not v:
        raise CampaignSpecError(f"{where}: must be a mechanism file (path, or a shipped name such as "
                                f"'four_bar'), got {v!r}")
    return v


@dataclass(frozen=True)
class Parameter:
    name: str
    default: object
    check: object
    doc: str


#: every study parameter a campaign may set (``fixed``, ``grid``, ``points``)
PARAMETERS = {p.name: p for p in (
    Parameter("payload_factor", 1.0, _number(0.0, False),
              "plant tip payload x this (the observer keeps the nominal payload: eq. 21, Fig. 11)"),
    Parameter("noise_scale", 1.0, _number(0.0, False),
              "plant: every sensor's noise std x this (the observer's R keeps the nominal sigma)"),
    Parameter("noise_scale_torque", 1.0, _number(0.0, False), "plant: torque sensors' noise std x this"),
    Parameter("noise_scale_angle", 1.0, _number(0.0, False), "plant: encoders' noise std x this"),
    Parameter("noise_scale_curvature", 1.0, _number(0.0, False), "plant: strain gauges' noise std x this"),
    Parameter("q_model", None, _number(0.0, True),
              "observer: model-error spectral density on the elastic accelerations (ObserverConfig; "
              "default: its 1e-6)"),
    Parameter("q_model_rigid", None, _number(0.0, True),
              "observer: same on the ERLS accelerations (default: ObserverConfig's 1e-6)"),
    Parameter("sigma_scale_R", None, _number(0.0, True), "observer: R = (this x Table 3's sigma)^2"),
    Parameter("torque_input", "measured", _choice("measured", "applied"),
              "observer input: the torque sensors' readings (paper) or the applied torques, exact"),
    Parameter("applied_torque_sigma_scale", 0.05, _number(0.0, False),
              "torque_input 'applied': Sigma_T = (this x Table 3's sigma_T)^2 (EstimatorConfig's)"),
    Parameter("filter", "reduced", _choice("reduced", "full"), "observer model: reduced (eq. 9) or full"),
    Parameter("mechanism", None, _mechanism,
              "mechanism file (relative to the campaign file, or a shipped name); default: the six-bar"),
    Parameter("duration", None, _duration, "motion time [s] (default: the motion's own)"),
    Parameter("settle", 0.5, _number(0.0, False), "time after the motion [s]"),
)}

_TOP_KEYS = {"name", "description", "seeds", "fixed", "grid", "points"}


@dataclass
class CampaignSpec:
    name: str
    source: str
    seeds: list[int]
    points: list[dict]                 # explicit parameters of each point (no defaults filled)
    varied: list[str]                  # parameters that differ between points (PARAMETERS order)
    description: str = ""
    mechanisms: dict = field(default_factory=dict)   # name as written -> resolved path

    def resolved(self, point: dict) -> dict:
        """All parameters of a point, defaults filled."""
        out = {k: p.default for k, p in PARAMETERS.items()}
        out.update(point)
        return out


def point_id(point: dict) -> str:
    """Stable short id of a point's parameters (per-run file names; a resume after an edit of
    the file recomputes exactly the points whose parameters changed)."""
    text = json.dumps(point, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def _seeds(v, where) -> list[int]:
    def integer(x, w):
        if isinstance(x, bool) or not isinstance(x, int) or x < 0:
            raise CampaignSpecError(f"{w}: a seed must be an integer >= 0, got {x!r}")
        return x
    if isinstance(v, dict):
        unknown = sorted(set(v) - {"start", "count"})
        if unknown:
            raise CampaignSpecError(f"{where}: unknown key(s) {unknown}; expected start, count")
        start = integer(v.get("start", 0), f"{where}.start")
        count = v.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise CampaignSpecError(f"{where}.count: must be an integer >= 1, got {count!r}")
        return list(range(start, start + count))
    if isinstance(v, list) and v:
        out = [integer(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if len(set(out)) != len(out):
            raise CampaignSpecError(f"{where}: seeds repeat: {out}")
        return out
    raise CampaignSpecError(f"{where}: must be {{start: N, count: M}} or a non-empty list of seeds, got {v!r}")


def _params(d, where: str) -> dict:
    if not isinstance(d, dict):
        raise CampaignSpecError(f"{where}: must be a mapping parameter -> value, got {d!r}")
    out = {}
    for k, v in d.items():
        if k not in PARAMETERS:
            raise CampaignSpecError(f"{where}: unknown parameter {k!r} (known: {', '.join(PARAMETERS)})")
        out[k] = PARAMETERS[k].check(v, f"{where}.{k}")
    return out


def parse_spec(data, source: str = "<spec>", base: Path | None = None) -> CampaignSpec:
    """Validate a parsed campaign file (mapping) and expand its points."""
    if not isinstance(data, dict):
        raise CampaignSpecError(f"{source}: a campaign file is a mapping (keys: {', '.join(sorted(_TOP_KEYS))})")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise CampaignSpecError(f"{source}: unknown key(s) {unknown} (known: {', '.join(sorted(_TOP_KEYS))}; "
                                f"study parameters go under fixed, grid or points)")
    if "seeds" not in data:
        raise CampaignSpecError(f"{source}: 'seeds' is missing (e.g. seeds: {{start: 0, count: 10}})")
    seeds = _seeds(data["seeds"], f"{source}: seeds")
    fixed = _params(data.get("fixed") or {}, f"{source}: fixed")
    combos = []
    grid = data.get("grid")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise CampaignSpecError(f"{source}: grid: must be a mapping parameter -> list of values")
        axes = []
        for k, vals in grid.items():
            if k not in PARAMETERS:
                raise CampaignSpecError(f"{source}: grid: unknown parameter {k!r} (known: {', '.join(PARAMETERS)})")
            if not isinstance(vals, list) or not vals:
                raise CampaignSpecError(f"{source}: grid.{k}: must be a non-empty list of values, got {vals!r}")
            checked = [PARAMETERS[k].check(v, f"{source}: grid.{k}[{i}]") for i, v in enumerate(vals)]
            if len({json.dumps(c) for c in checked}) != len(checked):
                raise CampaignSpecError(f"{source}: grid.{k}: values repeat: {vals}")
            axes.append((k, checked))
        for vals in itertools.product(*(v for _, v in axes)):
            combos.append(dict(zip((k for k, _ in axes), vals, strict=True)))
    pts = data.get("points")
    if pts is not None:
        if not isinstance(pts, list) or not pts:
            raise CampaignSpecError(f"{source}: points: must be a non-empty list of mappings")
        combos += [_params(p, f"{source}: points[{i}]") for i, p in enumerate(pts)]
    if not combos:
        combos = [{}]   # one point: fixed alone
    points = [{**fixed, **c} for c in combos]
    seen = {}
    for i, p in enumerate(points):
        pid = point_id(p)
        if pid in seen:
            raise CampaignSpecError(f"{source}: point {i} repeats point {seen[pid]}: {p}")
        seen[pid] = i
    # mechanism names: a path relative to the campaign file, else a shipped example's name
    mechs = {}
    for p in points:
        m = p.get("mechanism")
        if m is None or m in mechs:
            continue
        cands = [Path(m)] if Path(m).is_absolute() else [(base or Path.cwd()) / m]
        cands += [DATA_DIR / m, DATA_DIR / f"{m}.yaml"]
        found = next((c for c in cands if c.is_file()), None)
        if found is None:
            raise CampaignSpecError(f"{source}: mechanism {m!r}: no such file (looked for "
                                    f"{', '.join(str(c) for c in cands)})")
        mechs[m] = str(found)
    order = list(PARAMETERS)
    varied = [k for k in order if len({json.dumps(p.get(k, PARAMETERS[k].default)) for p in points}) > 1]
    name = data.get("name") or Path(source).stem
    return CampaignSpec(name=str(name), source=source, seeds=seeds, points=points, varied=varied,
                        description=str(data.get("description") or ""), mechanisms=mechs)


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign file (CampaignSpecError naming the file and the item)."""
    import yaml
    p = Path(path)
    if not p.is_file():
        raise CampaignSpecError(f"campaign file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise CampaignSpecError(f"{p}: not valid YAML: {' '.join(str(exc).split())}") from None
    return parse_spec(data, source=str(p), base=p.resolve().parent)
