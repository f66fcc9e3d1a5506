"""Mechanism description: YAML schema, validation, mesh and dof numbering.

A planar mechanism of straight flexible beams joined by revolute joints (paper
sec. 2.1, method notes sec. 1).  The schema is documented in
``data/SCHEMA.md``; ``data/six_bar.yaml`` is the paper's six-bar.

Numbering (used everywhere in the core):
- links in file order; each link has its own nodes (joint nodes are duplicated on
  every link they join), ordered by the arc length ``s`` from the link's first point;
- nodal vector b (3 N): [x, y, theta] per node, global axes;
- elastic vector u (n_u): the nodal dofs that are free, with the translations of
  coincident joint nodes shared (owned by the first link listed in the joint), the
  translations of ground-joint nodes fixed, and the rotation of each ERLS coordinate's
  node fixed (that is what defines the ERLS, method notes sec. 1).
  ``P`` (3N x n_u) is the 0/1 incidence matrix b_elastic = P u.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexobs_core.model.motion import parse_motion
from flexobs_core.model.schema import (
    MechanismError,
    _check_keys,
    _positive,
    _read_yaml,
    _req,
)

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
DEFAULT_MECHANISM = DATA_DIR / "six_bar.yaml"


_TOP_KEYS = {"name", "description", "material", "points", "links", "joints", "coordinates",
             "actuators", "masses", "payload", "tip", "sensors", "damping", "q_star", "masters",
             "adc", "motion", "reduction", "geometric_stiffness"}
_LINK_KEYS = {"name", "points", "elements", "diameter", "E", "rho", "area", "second_moment"}
_JOINT_KEYS = {"name", "point", "links", "ground"}
_COORD_KEYS = {"name", "type", "link", "point", "relative_to"}
_ACT_KEYS = {"name", "link", "point", "reaction_link", "torque_limit", "sigma", "gain"}
_MASS_KEYS = {"link", "point", "mass", "inertia", "label"}
_SENSOR_KEYS = {"name", "type", "coordinate", "link", "at", "sigma", "gain"}
_DAMP_KEYS = {"type", "zeta", "f_low_hz", "f_high_hz", "alpha", "beta"}
_MASTER_KEYS = {"link", "point", "dofs"}
_ADC_KEYS = {"bits", "range_v", "gains"}
_GAIN_KINDS = {"torque", "angle", "curvature"}
#: the ADC of the paper (sec. 4.2: 24 bit over +-10 V) and the default gains to volts per kind
#: (V per SI unit: torques +-20 N m, angles +-6.67 rad, curvatures +-0.1 1/m full scale)
DEFAULT_ADC = {"bits": 24, "range_v": 10.0, "gains": {"torque": 0.5, "angle": 1.5, "curvature": 100.0}}
_REDUCTION_KEYS = {"band_hz", "nco_min", "eps_max", "n_interior"}


@dataclass
class Link:
    name: str
    points: list[str]
    seg_elements: list[int]
    diameter: float
    E: float
    rho: float
    length: float = 0.0
    point_s: dict[str, float] = field(default_factory=dict)  # arc length of each point
    node_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # global node ids
    angle0: float = 0.0  # angle in the reference assembly
    #: cross-section area [m^2] and second moment of area [m^4] of in-plane bending; None: the
    #: solid circular section of ``diameter`` (which stays the section depth the strain gauges
    #: read: surface strain = kappa diameter / 2)
    area: float | None = None
    second_moment: float | None = None

    def section(self) -> tuple[float, float]:
        """(A, I) of the link's section: ``area``/``second_moment`` where given, else the solid
        circle of ``diameter``."""
        A = np.pi * self.diameter**2 / 4
        I = np.pi * self.diameter**4 / 64
        return (A if self.area is None else self.area,
                I if self.second_moment is None else self.second_moment)


@dataclass
class Joint:
    name: str
    point: str
    links: list[str]
    ground: bool


@dataclass
class Coordinate:
    name: str
    type: str  # "absolute" | "relative"
    link: str
    point: str
    relative_to: str | None


@dataclass
class Actuator:
    name: str
    link: str
    point: str
    reaction_link: str | None
    #: saturation of the drive [N m] (|T| <= this); None = not given: the plant uses the full
    #: scale of its torque sensor channel (``plant.Plant.torque_limits``, SCHEMA.md)
    torque_limit: float | None = None
    #: noise std of the torque measurement [N m]; None: the default rule (sensors.noise_sigma)
    sigma: float | None = None
    #: gain of the torque channel to volts [V/(N m)]; None: adc.gains.torque
    gain: float | None = None


@dataclass
class Sensor:
    name: str
    type: str  # "angle" | "curvature"
    coordinate: str | None = None
    link: str | None = None
    at: float | None = None  # fraction of the link length
    sigma: float | None = None  # noise std [rad or 1/m]; None: the default rule (sensors.noise_sigma)
    gain: float | None = None   # V per unit; None: adc.gains of its kind


@dataclass
class Mechanism:
    """Validated mechanism with its mesh and dof numbering (see module docstring)."""

    name: str
    points: dict[str, np.ndarray]
    links: list[Link]
    joints: list[Joint]
    coordinates: list[Coordinate]
    actuators: list[Actuator]
    masses: list[dict]
    payload: dict | None
    tip: tuple[str, str]
    sensors: list[Sensor]
    damping: dict
    q_star: np.ndarray
    masters: list[dict]
    source: str = "<dict>"
    #: ADC: bits, range_v, gains per kind (DEFAULT_ADC where absent)
    adc: dict = field(default_factory=lambda: {**DEFAULT_ADC, "gains": dict(DEFAULT_ADC["gains"])})
    #: the reference motion (validated spec, SCHEMA.md "Motion"); None: the default excursion
    motion: dict | None = None
    #: reduction settings given in the file (band_hz, nco_min, eps_max, n_interior); missing
    #: ones follow reduction.reduction_settings' rules
    reduction: dict = field(default_factory=dict)
    #: geometric (centrifugal) stiffening of the full model (docs/geometric_stiffness.md);
    #: the file's ``geometric_stiffness:``, default True
    geometric_stiffness: bool = True
    # derived
    n_nodes: int = 0
    node_link: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    node_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    P: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    u_labels: list[str] = field(default_factory=list)

    # ------------------------------------------------------------------ lookups
    def link_index(self, name: str) -> int:
        for i, lk in enumerate(self.links):
            if lk.name == name:
                return i
        raise MechanismError(f"{self.source}: unknown link '{name}'")

    def node_at(self, link: str, point: str) -> int:
        """Global node id of ``link``'s node at named point ``point``."""
        lk = self.links[self.link_index(link)]
        if point not in lk.point_s:
            raise MechanismError(f"{self.source}: point '{point}' is not on link '{link}'")
        s = lk.point_s[point]
        k = int(np.argmin(np.abs(lk.node_s - s)))
        return int(lk.nodes[k])

    def udof(self, node: int, comp: int) -> int:
        """Index in u of component comp (0 x, 1 y, 2 theta) of a node, or -1 if fixed."""
        col = np.nonzero(self.P[3 * node + comp])[0]
        return int(col[0]) if col.size else -1

    @property
    def n_q(self) -> int:
        return len(self.coordinates)

    @property
    def n_u(self) -> int:
        return self.P.shape[1]

    @property
    def n_dof(self) -> int:
        return self.n_q + self.n_u

    @property
    def q_names(self) -> list[str]:
        return [c.name for c in self.coordinates]

    def summary(self) -> dict:
        return {"name": self.name, "n_links": len(self.links), "n_nodes": self.n_nodes,
                "n_elements": int(sum(sum(lk.seg_elements) for lk in self.links)),
                "n_rigid": self.n_q, "n_elastic": self.n_u, "n_dof": self.n_dof}


def load_mechanism(path: str | Path | None = None, refine: int = 1) -> Mechanism:
    """Load and validate a mechanism YAML file (default: the paper's six-bar).

    ``refine`` multiplies the number of elements of every segment (mesh refinement).
    """
    path = Path(path) if path is not None else DEFAULT_MECHANISM
    return mechanism_from_dict(_read_yaml(path, "mechanism"), source=str(path), refine=refine)


def mechanism_from_dict(data: dict, source: str = "<dict>", refine: int = 1) -> Mechanism:
    """Validate a mechanism description (parsed YAML) and build its mesh and numbering."""
    _check_keys(data, _TOP_KEYS, source)
    if int(refine) < 1:
        raise MechanismError(f"refine must be >= 1, got {refine}")
    mat = data.get("material", {})
    _check_keys(mat, {"E", "rho"}, f"{source}: material")
    pts_raw = _req(data, "points", source)
    if not isinstance(pts_raw, dict) or not pts_raw:
        raise MechanismError(f"{source}: 'points' must be a non-empty mapping name -> [x, y]")
    points = {}
    for k, v in pts_raw.items():
        arr = np.asarray(v, dtype=float)
        if arr.shape != (2,) or not np.all(np.isfinite(arr)):
            raise MechanismError(f"{source}: point '{k}' must be [x, y] finite, got {v!r}")
        points[str(k)] = arr

    links: list[Link] = []
    for i, ld in enumerate(_req(data, "links", source)):
        where = f"{source}: links[{i}]"
        _check_keys(ld, _LINK_KEYS, where)
        name = str(_req(ld, "name", where))
        where = f"{source}: link '{name}'"
        if any(lk.name == name for lk in links):
            raise MechanismError(f"{where}: duplicate link name")
        lp = list(_req(ld, "points", where))
        if len(lp) < 2:
            raise MechanismError(f"{where}: needs at least 2 points")
        for p in lp:
            if p not in points:
                raise MechanismError(f"{where}: point '{p}' is not defined in 'points'")
        el = ld.get("elements", [1] * (len(lp) - 1))
        if isinstance(el, int):
            el = [el] * (len(lp) - 1)
        if len(el) != len(lp) - 1:
            raise MechanismError(f"{where}: 'elements' needs one entry per segment ({len(lp) - 1})")
        el = [int(_positive(e, f"{where}: elements")) * int(refine) for e in el]
        E = _positive(ld.get("E", mat.get("E")), f"{where}: E (or material.E)")
        rho = _positive(ld.get("rho", mat.get("rho")), f"{where}: rho (or material.rho)")
        diam = _positive(_req(ld, "diameter", where), f"{where}: diameter")
        sec = {k: (None if ld.get(k) is None else _positive(ld[k], f"{where}: {k}"))
               for k in ("area", "second_moment")}
        p0, p1 = points[lp[0]], points[lp[-1]]
        length = float(np.linalg.norm(p1 - p0))
        if length <= 0:
            raise MechanismError(f"{where}: zero length")
        e = (p1 - p0) / length
        point_s = {}
        prev = -1.0
        for p in lp:
            d = points[p] - p0
            s = float(d @ e)
            off = abs(float(d[0] * e[1] - d[1] * e[0]))
            if off > 1e-6 * length:
                raise MechanismError(f"{where}: point '{p}' is {off:.3g} m off the straight line")
            if s <= prev + 1e-9 and p != lp[0]:
                raise MechanismError(f"{where}: points must be ordered along the link")
            prev = s
            point_s[p] = s
        node_s = [0.0]
        for a, b, n in zip(lp[:-1], lp[1:], el, strict=True):
            sa, sb = point_s[a], point_s[b]
            node_s += list(sa + (sb - sa) * np.arange(1, n + 1) / n)
        links.append(Link(name, lp, el, diam, E, rho, length, point_s, np.array(node_s),
                          angle0=float(np.arctan2(e[1], e[0])), **sec))

    link_names = {lk.name for lk in links}

    def _link(name, where):
        if name not in link_names:
            raise MechanismError(f"{where}: names link '{name}', which does not exist")
        return name

    joints = []
    for i, jd in enumerate(_req(data, "joints", source)):
        where = f"{source}: joints[{i}]"
        _check_keys(jd, _JOINT_KEYS, where)
        pt = str(_req(jd, "point", where))
        name = str(jd.get("name", pt))
        jl = [_link(x, f"{source}: joint '{name}'") for x in _req(jd, "links", where)]
        ground = bool(jd.get("ground", False))
        if ground and len(jl) != 1:
            raise MechanismError(f"{source}: joint '{name}': a ground joint joins exactly one link")
        if not ground and len(jl) < 2:
            raise MechanismError(f"{source}: joint '{name}': an internal joint joins >= 2 links")
        for ln in jl:
            if pt not in next(lk for lk in links if lk.name == ln).point_s:
                raise MechanismError(f"{source}: joint '{name}': point '{pt}' is not on link '{ln}'")
        joints.append(Joint(name, pt, jl, ground))

    coords = []
    for i, cd in enumerate(_req(data, "coordinates", source)):
        where = f"{source}: coordinates[{i}]"
        _check_keys(cd, _COORD_KEYS, where)
        typ = cd.get("type", "absolute")
        if typ not in ("absolute", "relative"):
            raise MechanismError(f"{where}: type must be 'absolute' or 'relative', got {typ!r}")
        rel = cd.get("relative_to")
        if typ == "relative":
            rel = _link(_req(cd, "relative_to", where), where)
        coords.append(Coordinate(str(_req(cd, "name", where)), typ, _link(_req(cd, "link", where), where),
                                 str(_req(cd, "point", where)), rel))

    acts = []
    for i, ad in enumerate(data.get("actuators", [])):
        where = f"{source}: actuators[{i}]"
        _check_keys(ad, _ACT_KEYS, where)
        rl = ad.get("reaction_link")
        name = str(_req(ad, "name", where))
        limit = ad.get("torque_limit")
        if limit is not None:
            if isinstance(limit, bool):   # YAML true/false would pass float() as 1/0
                raise MechanismError(f"{where} ({name}): torque_limit: expected a number, got {limit!r}")
            limit = _positive(limit, f"{where} ({name}): torque_limit")
        acts.append(Actuator(name, _link(_req(ad, "link", where), where),
                             str(_req(ad, "point", where)), _link(rl, where) if rl else None, limit,
                             *_noise_fields(ad, f"{where} ({name})")))

    # mobility (Gruebler) must equal the number of ERLS coordinates and of actuators
    mobility = 3 * len(links) - 2 * sum(len(j.links) - (0 if j.ground else 1) for j in joints)
    if mobility != len(coords):
        raise MechanismError(f"{source}: mobility 3*links - 2*joint pairs = {mobility}, "
                             f"but {len(coords)} ERLS coordinates are declared")
    if len(acts) != mobility:
        raise MechanismError(f"{source}: mobility is {mobility} but {len(acts)} actuators are declared")

    masses = []
    for i, md in enumerate(data.get("masses", [])):
        where = f"{source}: masses[{i}]"
        _check_keys(md, _MASS_KEYS, where)
        m = float(_req(md, "mass", where))
        J = float(md.get("inertia", 0.0))
        if not (np.isfinite(m) and m >= 0 and np.isfinite(J) and J >= 0):
            raise MechanismError(f"{where}: mass and inertia must be finite and >= 0")
        masses.append({"link": _link(_req(md, "link", where), where), "point": str(_req(md, "point", where)),
                       "mass": m, "inertia": J, "label": md.get("label", "")})
    payload = data.get("payload")
    if payload is not None:
        _check_keys(payload, {"link", "point", "mass"}, f"{source}: payload")
        payload = {"link": _link(_req(payload, "link", "payload"), "payload"),
                   "point": str(_req(payload, "point", "payload")),
                   "mass": float(_req(payload, "mass", "payload"))}
        if not payload["mass"] >= 0:
            raise MechanismError(f"{source}: payload mass must be >= 0")
    tip = _req(data, "tip", source)
    _check_keys(tip, {"link", "point"}, f"{source}: tip")
    tip = (_link(_req(tip, "link", "tip"), "tip"), str(_req(tip, "point", "tip")))

    sensors = []
    cnames = {c.name for c in coords}
    for i, sd in enumerate(data.get("sensors", [])):
        where = f"{source}: sensors[{i}]"
        _check_keys(sd, _SENSOR_KEYS, where)
        typ = _req(sd, "type", where)
        name = str(_req(sd, "name", where))
        if typ == "angle":
            c = _req(sd, "coordinate", where)
            if c not in cnames:
                raise MechanismError(f"{where}: coordinate '{c}' is not an ERLS coordinate")
            sensors.append(Sensor(name, "angle", coordinate=c, **_noise_kw(sd, f"{where} ({name})")))
        elif typ == "curvature":
            at = float(_req(sd, "at", where))
            if not 0.0 <= at <= 1.0:
                raise MechanismError(f"{where}: 'at' is a fraction of the link length in [0, 1]")
            sensors.append(Sensor(name, "curvature", link=_link(_req(sd, "link", where), where), at=at,
                                  **_noise_kw(sd, f"{where} ({name})")))
        else:
            raise MechanismError(f"{where}: sensor type must be 'angle' or 'curvature', got {typ!r}")

    damping = data.get("damping", {"type": "rayleigh", "alpha": 0.0, "beta": 0.0})
    _check_keys(damping, _DAMP_KEYS, f"{source}: damping")
    q_star = np.asarray(data.get("q_star", [lk.angle0 for lk in links][: len(coords)]), float)
    if q_star.shape != (len(coords),) or not np.all(np.isfinite(q_star)):
        raise MechanismError(f"{source}: q_star must have {len(coords)} finite values")
    masters = data.get("masters", [])
    for i, md in enumerate(masters):
        _check_keys(md, _MASTER_KEYS, f"{source}: masters[{i}]")
        _link(_req(md, "link", f"masters[{i}]"), f"{source}: masters[{i}]")

    names = [a.name for a in acts] + [s.name for s in sensors]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MechanismError(f"{source}: actuator/sensor name(s) {dup} used twice (each names one "
                             "measured channel)")
    adc = _parse_adc(data.get("adc", {}), f"{source}: adc")
    reduction = _parse_reduction(data.get("reduction", {}), f"{source}: reduction")
    gs = data.get("geometric_stiffness", True)
    if not isinstance(gs, bool):
        raise MechanismError(f"{source}: geometric_stiffness must be true or false, got {gs!r}")
    motion = None
    if data.get("motion") is not None:
        motion = parse_motion(data["motion"], [c.name for c in coords], f"{source}: motion")
    mech = Mechanism(str(data.get("name", "mechanism")), points, links, joints, coords, acts, masses,
                     payload, tip, sensors, damping, q_star, masters, source=source, adc=adc,
                     motion=motion, reduction=reduction, geometric_stiffness=gs)
    _number(mech)
    for j in mech.joints:  # validate point lookups early
        for ln in j.links:
            mech.node_at(ln, j.point)
    for c in coords:
        mech.node_at(c.link, c.point)
    for a in acts:
        mech.node_at(a.link, a.point)
        if a.reaction_link:
            mech.node_at(a.reaction_link, a.point)
    for m in masses:
        mech.node_at(m["link"], m["point"])
    if payload:
        mech.node_at(payload["link"], payload["point"])
    mech.node_at(*tip)
    return mech


def _number_or_none(d: dict, key: str, where: str) -> float | None:
    v = d.get(key)
    if v is None:
        return None
    if isinstance(v, bool):
        raise MechanismError(f"{where}: {key}: expected a number, got {v!r}")
    return _positive(v, f"{where}: {key}")


def _noise_fields(d: dict, where: str) -> tuple[float | None, float | None]:
    """(sigma, gain) of a measured channel: sigma > 0 [unit], gain > 0 [V/unit], or None."""
    return _number_or_none(d, "sigma", where), _number_or_none(d, "gain", where)


def _noise_kw(d: dict, where: str) -> dict:
    sigma, gain = _noise_fields(d, where)
    return {"sigma": sigma, "gain": gain}


def _parse_adc(d, where: str) -> dict:
    _check_keys(d, _ADC_KEYS, where)
    bits = d.get("bits", DEFAULT_ADC["bits"])
    if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 32:
        raise MechanismError(f"{where}: bits must be an integer in 1..32, got {bits!r}")
    rng = _positive(d.get("range_v", DEFAULT_ADC["range_v"]), f"{where}: range_v")
    g = d.get("gains", {})
    _check_keys(g, _GAIN_KINDS, f"{where}: gains")
    gains = {k: _positive(g.get(k, v), f"{where}: gains: {k}") for k, v in DEFAULT_ADC["gains"].items()}
    return {"bits": int(bits), "range_v": rng, "gains": gains}


def _parse_reduction(d, where: str) -> dict:
    _check_keys(d, _REDUCTION_KEYS, where)
    out = {}
    for k in ("band_hz", "eps_max"):
        if d.get(k) is not None:
            out[k] = _positive(d[k], f"{where}: {k}")
    if d.get("nco_min") is not None:
        v = _positive(d["nco_min"], f"{where}: nco_min")
        if v > 1:
            raise MechanismError(f"{where}: nco_min must be in (0, 1], got {v}")
        out["nco_min"] = v
    if d.get("n_interior") is not None:
        v = d["n_interior"]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise MechanismError(f"{where}: n_interior must be an integer >= 0, got {v!r}")
        out["n_interior"] = v
    return out


def _number(mech: Mechanism) -> None:
    """Global node numbering and the elastic incidence matrix P."""
    nid = 0
    node_link, node_s = [], []
    for i, lk in enumerate(mech.links):
        n = len(lk.node_s)
        lk.nodes = np.arange(nid, nid + n)
        nid += n
        node_link += [i] * n
        node_s += list(lk.node_s)
    mech.n_nodes = nid
    mech.node_link = np.array(node_link)
    mech.node_s = np.array(node_s)
    N = nid
    owner = np.arange(3 * N)       # nodal dof -> representative nodal dof
    fixed = np.zeros(3 * N, bool)
    for j in mech.joints:
        nodes = [mech.node_at(ln, j.point) for ln in j.links]
        if j.ground:
            fixed[3 * nodes[0]: 3 * nodes[0] + 2] = True
        else:
            for nd in nodes[1:]:
                owner[3 * nd: 3 * nd + 2] = [3 * nodes[0], 3 * nodes[0] + 1]
    for c in mech.coordinates:
        fixed[3 * mech.node_at(c.link, c.point) + 2] = True
    cols: dict[int, int] = {}
    labels = []
    rows = []
    for d in range(3 * N):
        if fixed[d] or fixed[owner[d]]:
            continue
        rep = owner[d]
        if rep not in cols:
            cols[rep] = len(cols)
            nd, comp = divmod(rep, 3)
            lk = mech.links[mech.node_link[nd]]
            labels.append(f"{('x', 'y', 'theta')[comp]}[{lk.name}@{mech.node_s[nd]:.4f}]")
        rows.append((d, cols[rep]))
    P = np.zeros((3 * N, len(cols)))
    for d, c in rows:
        P[d, c] = 1.0
    mech.P = P
    mech.u_labels = labels
