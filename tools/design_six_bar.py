"""Design (and calibrate) the paper's six-bar: writes src/flexobs_core/flexobs_core/data/six_bar.yaml.

The paper (Palomba et al. 2018, sec. 4.1) gives no link dimensions.  This script places the
mechanism at q* = {1.0821, 2.6354, 4.7123}, builds the YAML with Table 1's lumped masses and
prints the modes at q*; the chosen numbers and the calibration are recorded in
data/six_bar.md.  Run:  python tools/design_six_bar.py [--write]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src" / "flexobs_core"))

from flexobs_core.model.full_model import FullModel  # noqa: E402
from flexobs_core.model.mechanism import mechanism_from_dict  # noqa: E402

Q_STAR = np.array([1.0821, 2.6354, 4.7123])

# ---- chosen dimensions [m] (see data/six_bar.md) ----
DESIGN = dict(
    O2=(-0.10, 0.0),      # ground pivot of link 2 (link 1's pivot O1 is the origin)
    L1=0.180, L2=0.180,   # driven links
    C=(-0.08, 0.45),      # joint link3-link4 at q* (sets L3 and the B-C part of link 4)
    L_CD=0.233,           # link 4 beyond C, to motor 3 at D
    L5=0.1525,            # link 5 (end effector), along -y at q* (q3* = 3 pi / 2)
    # solid circular sections, calibrated (least squares on log f) to Table 2 at q*
    d1=0.0188, d2=0.0127, d3=0.0081, d4=0.0115, d5=0.0094,
)


def points(p=DESIGN):
    e = lambda a: np.array([np.cos(a), np.sin(a)])  # noqa: E731
    O1 = np.zeros(2)
    O2 = np.array(p["O2"])
    A = O1 + p["L1"] * e(Q_STAR[0])
    B = O2 + p["L2"] * e(Q_STAR[1])
    C = np.array(p["C"])
    u = (C - B) / np.linalg.norm(C - B)
    D = C + p["L_CD"] * u
    E = D + p["L5"] * e(Q_STAR[2])
    return dict(O1=O1, O2=O2, A=A, B=B, C=C, D=D, E=E)


def mechanism_dict(p=DESIGN):
    pts = points(p)
    r = lambda v: [round(float(v[0]), 9), round(float(v[1]), 9)]  # noqa: E731
    return {
        "name": "paper-six-bar",
        "description": "Palomba, Richiedei, Trevisani 2018, sec. 4.1; dimensions chosen, see six_bar.md",
        "material": {"E": 69.0e9, "rho": 2700.0},
        "points": {k: r(v) for k, v in pts.items()},
        "links": [
            {"name": "link1", "points": ["O1", "A"], "elements": [1], "diameter": p["d1"]},
            {"name": "link2", "points": ["O2", "B"], "elements": [1], "diameter": p["d2"]},
            {"name": "link3", "points": ["A", "C"], "elements": [1], "diameter": p["d3"]},
            {"name": "link4", "points": ["B", "C", "D"], "elements": [2, 3], "diameter": p["d4"]},
            {"name": "link5", "points": ["D", "E"], "elements": [1], "diameter": p["d5"]},
        ],
        "joints": [
            {"name": "O1", "point": "O1", "links": ["link1"], "ground": True},
            {"name": "O2", "point": "O2", "links": ["link2"], "ground": True},
            {"name": "A", "point": "A", "links": ["link1", "link3"]},
            {"name": "B", "point": "B", "links": ["link2", "link4"]},
            {"name": "C", "point": "C", "links": ["link4", "link3"]},
            {"name": "D", "point": "D", "links": ["link4", "link5"]},
        ],
        "coordinates": [
            {"name": "q1", "type": "absolute", "link": "link1", "point": "O1"},
            {"name": "q2", "type": "absolute", "link": "link2", "point": "O2"},
            {"name": "q3", "type": "absolute", "link": "link5", "point": "D"},
        ],
        "actuators": [
            # drive saturation [N m]: see six_bar.md "Torque limits"
            {"name": "T1", "link": "link1", "point": "O1", "torque_limit": 20.0, "sigma": 0.2},
            {"name": "T2", "link": "link2", "point": "O2", "torque_limit": 20.0, "sigma": 0.4},
            {"name": "T3", "link": "link5", "point": "D", "reaction_link": "link4", "torque_limit": 2.0,
             "sigma": 0.001},
        ],
        "masses": [],  # filled below from Table 1
        "payload": {"link": "link5", "point": "E", "mass": 0.046},
        "tip": {"link": "link5", "point": "E"},
        "sensors": [
            {"name": "q1", "type": "angle", "coordinate": "q1", "sigma": 0.0031},
            {"name": "q2", "type": "angle", "coordinate": "q2", "sigma": 0.0035},
            {"name": "q3", "type": "angle", "coordinate": "q3", "sigma": 0.01},
            {"name": "gamma1", "type": "curvature", "link": "link1", "at": 0.5, "sigma": 5e-5},
            {"name": "gamma2", "type": "curvature", "link": "link2", "at": 0.5, "sigma": 8e-5},
            {"name": "gamma4", "type": "curvature", "link": "link4", "at": 0.5, "sigma": 1.5e-4},
        ],
        "damping": {"type": "rayleigh", "zeta": 0.01, "f_low_hz": 13.28, "f_high_hz": 159.36},
        "q_star": [float(v) for v in Q_STAR],
        "masters": [
            {"link": "link4", "point": "C", "dofs": ["x", "y"]},
            {"link": "link4", "point": "D", "dofs": ["theta"]},
            {"link": "link5", "point": "E", "dofs": ["x", "y"]},
        ],
        # Table 3 sits in the sensors' and actuators' sigma above; the paper's ADC, motion
        # (sec. 4.2) and our reduction band (six_bar.md)
        "adc": {"bits": 24, "range_v": 10.0, "gains": {"torque": 0.5, "angle": 1.5, "curvature": 100.0}},
        "motion": {"type": "task", "duration": 3.0, "path": "semicircle", "radius": 0.15, "hold": ["q3"]},
        "reduction": {"band_hz": 180.0, "nco_min": 0.99, "eps_max": 2.0},
    }


# Table 1 of the paper -> our nodes (paper node: (link, point or s-fraction), mass, inertia)
TABLE1 = [
    (1, "link1", "O1", 7.644, 1.30e-2, "motor 1"),
    (2, "link1", "A", 0.392, 0.0, "joint A on link 1"),
    (3, "link2", "O2", 9.517, 2.29e-2, "motor 2"),
    (4, "link2", "B", 0.400, 0.0, "joint B on link 2"),
    (5, "link3", "A", 0.648, 0.0, "joint A on link 3"),
    (6, "link3", "C", 0.671, 0.0, "joint C on link 3"),
    (8, "link4", "n8", 0.383, 0.0, "link 4, mid B-C"),
    (9, "link4", "C", 0.658, 0.0, "joint C on link 4"),
    (10, "link4", "n10", 0.308, 0.0, "link 4, first node past C"),
    (12, "link4", "D", 1.537, 0.0, "motor 3 stator"),
    (13, "link5", "D", 0.095, 0.15e-2, "motor 3 rotor"),
]


def build(p=DESIGN):
    d = mechanism_dict(p)
    pts = d["points"]
    B, C, D = (np.array(pts[k]) for k in "BCD")
    # interior mesh points of link 4 carrying Table 1 masses (nodes 8 and 10)
    pts["n8"] = [round(float(v), 9) for v in (B + C) / 2]
    pts["n10"] = [round(float(v), 9) for v in C + (D - C) / 3]
    d["links"][3]["points"] = ["B", "n8", "C", "n10", "D"]
    d["links"][3]["elements"] = [1, 1, 1, 2]
    d["masses"] = [{"link": ln, "point": pt, "mass": m, "inertia": J, "label": f"Table 1 node {n}: {lab}"}
                   for n, ln, pt, m, J, lab in TABLE1]
    return d


def report(d):
    mech = mechanism_from_dict(d, "design")
    fm = FullModel(mech)
    f, _ = fm.modes()
    fc, _ = fm.modes(clamped=True)
    print("dofs", mech.summary())
    print("free modes   [Hz]", np.round(f[:8], 2))
    print("clamped modes[Hz]", np.round(fc[:8], 2))
    return fm


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args()
    d = build()
    report(d)
    if a.write:
        out = ROOT / "src/flexobs_core/flexobs_core/data/six_bar.yaml"
        hdr = ("# The paper's six-bar (Palomba et al. 2018, sec. 4.1). Generated by tools/design_six_bar.py;\n"
               "# dimensions are our choice (the paper gives none): see six_bar.md beside this file.\n"
               "# Schema: SCHEMA.md beside this file. Points are the assembly at q_star [m].\n")
        out.write_text(hdr + yaml.safe_dump(d, sort_keys=False, default_flow_style=None))
        print("wrote", out)
