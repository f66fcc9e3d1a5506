"""Issue #16: the whole chain on any planar linkage the schema describes.

The shipped examples (single flexible link, flexible four-bar, two-link serial arm) and a file
without ``motion:`` or noise: modes / reduce / simulate / study through the CLI, the study's
accuracy criteria, the noise and motion data, and the one-line errors.  Independent truth: the
single link's clamped and pinned frequencies against Euler-Bernoulli; the six-bar's Table 3
noise and semicircle as data.
"""
import copy
import json

import numpy as np
import pytest
import yaml

from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import (
    DATA_DIR,
    MechanismError,
    load_mechanism,
    mechanism_from_dict,
)
from flexobs_core.simulation.plant import Plant
from flexobs_core.simulation.sensors import DEFAULT_ANGLE_SIGMA, TABLE3_SIGMA, noise_sigma
from flexobs_core.simulation.trajectory import MotionError, ReferenceMotion, rigid_tip
from flexobs_core.studies import cli

EXAMPLES = ("single_link", "four_bar", "two_link_arm")


def _raw(name):
    return yaml.safe_load((DATA_DIR / f"{name}.yaml").read_text())


def _write(tmp_path, data, name="mech.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(p)


def _run(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# ------------------------------------------------------------------ physics: Euler-Bernoulli
def test_single_link_example_matches_euler_bernoulli():
    """The example's rod (its E, rho, d, L) without hub and tip masses, 4x refined (24
    elements): ERLS coordinate held = clamped-free, free = pinned-free (no hub inertia)."""
    d = _raw("single_link")
    d["masses"], d.pop("payload")
    d["masses"] = []
    mech = mechanism_from_dict(d, refine=4)
    fm = FullModel(mech)
    lk = mech.links[0]
    area, inertia = np.pi * lk.diameter**2 / 4, np.pi * lk.diameter**4 / 64
    c = np.sqrt(lk.E * inertia / (lk.rho * area)) / (2 * np.pi * lk.length**2)
    clamped = np.array([1.875104, 4.694091, 7.854757]) ** 2 * c
    pinned = np.array([3.926602, 7.068583, 10.210176]) ** 2 * c
    f_free, _ = fm.modes(mech.q_star)
    f_cl, _ = fm.modes(mech.q_star, clamped=True)
    # bending modes only (the first axial mode is at sqrt(E/rho)/(4L) = 2.1 kHz, above these);
    # 24 cubic elements: ~1e-5 relative on mode 3; 1e-3 leaves room for any BLAS/CPU
    np.testing.assert_allclose(f_cl[:3], clamped, rtol=1e-3)
    np.testing.assert_allclose(f_free[:3], pinned, rtol=1e-3)


# ------------------------------------------------------------------ the six-bar's numbers as data
def test_six_bar_noise_is_table3_bit_for_bit():
    mech = load_mechanism()
    sig = noise_sigma(mech)
    assert list(sig) == list(TABLE3_SIGMA)
    assert all(sig[k] == TABLE3_SIGMA[k] for k in TABLE3_SIGMA)   # exact, not approx


def test_six_bar_motion_is_the_semicircle():
    """The file's motion: the tip on the r = 0.15 m semicircle through the tip at q* (apex at
    mid-time), q3 held; the same grid as the explicit spec and as the radius override."""
    fm = FullModel()
    ref = ReferenceMotion(fm)
    assert ref.spec["path"] == "semicircle" and ref.spec["radius"] == 0.15 and ref.hold == 2
    tip_star = rigid_tip(copy.deepcopy(fm), fm.mech.q_star)
    m = copy.deepcopy(fm)
    for k in (0, 700, 1500, 2300, 3000):
        p = rigid_tip(m, ref.Q[k])
        np.testing.assert_allclose(p, ref.path(ref.t[k])[0], atol=1e-10)
        assert ref.Q[k, 2] == fm.mech.q_star[2]
    np.testing.assert_allclose(ref.path(1.5)[0], tip_star, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(ref.path(0.0)[0] - ref.path(3.0)[0]), 0.3, rtol=1e-12)
    ref2 = ReferenceMotion(fm, radius=0.15, duration=3.0, hold=2)
    assert np.array_equal(ref2.Tau, ref.Tau) and np.array_equal(ref2.Q, ref.Q)


# ------------------------------------------------------------------ the examples, end to end
@pytest.mark.parametrize("name", EXAMPLES)
def test_example_modes_reduce_simulate(name, capsys, tmp_path):
    f = str(DATA_DIR / f"{name}.yaml")
    rc, out, err = _run(capsys, "modes", "--mechanism", f, "--json")
    assert rc == 0, err
    assert len(json.loads(out)["frequencies_hz"]) > 0
    rc, out, err = _run(capsys, "reduce", "--mechanism", f, "--json", "--path-points", "5")
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["selection_met"]
    pred = rep["predictor"]
    assert pred["method"] == "rk4" and pred["omega_h"] <= 2.0 < pred["limit"]
    rc, out, err = _run(capsys, "simulate", "--mechanism", f, "--json", "--duration", "0.4",
                        "--out", str(tmp_path))
    assert rc == 0, err
    sim = json.loads(out)
    assert np.all(np.isfinite(sim["tip_elastic_rms_m"])) and sim["tip_error_max_m"] < 1e-2


def _study_ok(m, angle_sigma):
    """Issue #16's criteria: joint angles better than their sensors, tip elastic displacement
    within 30 % of its true RMS, mean NIS in [0.5, 2] x the measurement dimension."""
    r, true = m["rms_error"], m["rms_true_tip_elastic"]
    for k, s in angle_sigma.items():
        assert r[k] < s, (k, r[k], s)
    for a in "xy":
        assert r[f"tip_{a}"] <= 0.3 * true[f"tip_{a}"], (a, r[f"tip_{a}"], true[f"tip_{a}"])
    assert 0.5 * m["measurement_dim"] <= m["nis_mean"] <= 2.0 * m["measurement_dim"], m["nis_mean"]
    assert not m["diverged"]


def _study(capsys, tmp_path, f, *extra):
    rc, out, err = _run(capsys, "study", "--mechanism", f, "--json", "--out", str(tmp_path), *extra)
    assert rc == 0, err
    return json.loads(out)


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_study_short(name, capsys, tmp_path):
    """A 0.8 s version of each example's motion (faster: larger elastic signal) + 0.3 s settle."""
    f = str(DATA_DIR / f"{name}.yaml")
    m = _study(capsys, tmp_path, f, "--duration", "0.8", "--settle", "0.3")
    mech = load_mechanism(f)
    _study_ok(m, {s.name: s.sigma for s in mech.sensors if s.type == "angle"})


@pytest.mark.slow
@pytest.mark.parametrize("name", EXAMPLES)
def test_example_study_full(name, capsys, tmp_path):
    f = str(DATA_DIR / f"{name}.yaml")
    m = _study(capsys, tmp_path, f)
    mech = load_mechanism(f)
    _study_ok(m, {s.name: s.sigma for s in mech.sensors if s.type == "angle"})


def _bare_four_bar():
    """The four-bar without motion, noise or reduction settings: everything by the defaults."""
    d = _raw("four_bar")
    d.pop("motion")
    for s in d["sensors"] + d["actuators"]:
        s.pop("sigma", None)
    return d


def test_defaults_file_without_motion_or_noise(capsys, tmp_path):
    f = _write(tmp_path, _bare_four_bar())
    mech = load_mechanism(f)
    assert mech.motion is None
    fm = FullModel(mech)
    ref = ReferenceMotion(fm)
    assert ref.spec["type"] == "excursion" and ref.duration == 3.0
    np.testing.assert_allclose(ref.Q[0], mech.q_star, atol=1e-12)
    np.testing.assert_allclose(ref.Q[-1], mech.q_star, atol=1e-12)
    assert np.max(ref.cond_closure) <= 10 * ref.cond_closure[0]
    sig = noise_sigma(mech)
    assert sig["q1"] == DEFAULT_ANGLE_SIGMA
    assert sig["gamma_coupler"] == pytest.approx(1e-6 / 0.004)
    assert sig["T1"] == pytest.approx(0.02 * np.max(np.abs(ref.Tau[:, 0])))
    m = _study(capsys, tmp_path, f, "--duration", "1.0", "--settle", "0.3")
    _study_ok(m, {"q1": DEFAULT_ANGLE_SIGMA})


# ------------------------------------------------------------------ plant without a motion
def test_plant_external_mode_needs_no_motion(monkeypatch):
    """External mode builds no reference motion: it starts at rest at q* (or q0)."""
    import flexobs_core.simulation.plant as plant_mod

    def refuse(*a, **k):
        raise AssertionError("a reference motion was built in external mode")
    mech = load_mechanism(DATA_DIR / "single_link.yaml")
    monkeypatch.setattr(plant_mod, "ReferenceMotion", refuse)
    p = Plant(FullModel(mech), input_mode="external", q0=[0.3])
    assert p.ref is None and p.integ.x[0] == 0.3
    p.command([0.01])
    p.advance()
    assert p.t == pytest.approx(2e-3) and p.measure().x[0] > 0.3


# ------------------------------------------------------------------ errors: one line, exit 2
def _err(capsys, *argv):
    rc, out, err = _run(capsys, *argv)
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"flexobs {argv[0]}: error: "), err
    return lines[0]


def test_errors_name_file_and_item(capsys, tmp_path):
    d = _raw("four_bar")
    d["sensors"][1]["sigma"] = -1.0
    line = _err(capsys, "study", "--mechanism", _write(tmp_path, d), "--out", str(tmp_path))
    assert "mech.yaml" in line and "gamma_coupler" in line and "sigma" in line
    d = _raw("four_bar")
    d["sensors"][1]["noise"] = 1e-4
    line = _err(capsys, "simulate", "--mechanism", _write(tmp_path, d))
    assert "sensors[1]" in line and "noise" in line
    d = _raw("four_bar")
    d["motion"] = {"type": "task", "duration": 1.0, "path": "semicircle", "radius": 0.05}
    line = _err(capsys, "reduce", "--mechanism", _write(tmp_path, d))
    assert "motion" in line and "2 coordinates" in line
    d = _raw("two_link_arm")
    d["motion"]["hold"] = ["q9"]
    line = _err(capsys, "simulate", "--mechanism", _write(tmp_path, d))
    assert "hold" in line and "q9" in line


def test_unfollowable_motion_is_one_line(capsys, tmp_path):
    """A semicircle the two-link arm cannot reach (radius past its 0.7 m span), a line through
    its stretched (singular) configuration, and a --motion file with a bad key."""
    d = _raw("two_link_arm")
    d["motion"]["radius"] = 0.9
    line = _err(capsys, "simulate", "--mechanism", _write(tmp_path, d), "--duration", "0.2")
    assert "mech.yaml: motion" in line and "t=" in line
    d = _raw("two_link_arm")   # a line straight out of the workspace: stretched arm, singular
    d["motion"] = {"type": "task", "duration": 1.0, "path": "line", "delta": [0.0, 1.0], "hold": []}
    line = _err(capsys, "study", "--mechanism", _write(tmp_path, d), "--out", str(tmp_path))
    assert "mech.yaml: motion" in line and "t=" in line
    mf = tmp_path / "motion.yaml"
    mf.write_text("motion: {type: joint, duration: 1.0, waypoints: [[1.2], [1.3]], speed: 2}\n")
    line = _err(capsys, "simulate", "--mechanism", str(DATA_DIR / "four_bar.yaml"), "--motion", str(mf))
    assert "motion.yaml: motion" in line and "speed" in line


def test_motion_file_replaces_the_file_motion(tmp_path):
    from flexobs_core.model.motion import load_motion
    mech = load_mechanism(DATA_DIR / "four_bar.yaml")
    mf = tmp_path / "m.yaml"
    mf.write_text("{type: periodic, duration: 2.0, amplitude: [0.3], frequency_hz: [1.0]}\n")
    spec = load_motion(mf, mech)
    ref = ReferenceMotion(FullModel(mech), motion=spec)
    t = ref.t
    np.testing.assert_allclose(ref.Q[:, 0], 1.2 + 0.3 * (1 - np.cos(2 * np.pi * t)) / 2, atol=1e-15)
    mf.write_text("{type: periodic, duration: 1.5, amplitude: [0.3], frequency_hz: [1.0]}\n")
    with pytest.raises(MechanismError, match="whole numbers of periods"):
        load_motion(mf, mech)


def test_unknown_sigma_name_is_an_error():
    mech = load_mechanism(DATA_DIR / "single_link.yaml")
    with pytest.raises(ValueError, match="unknown channel"):
        Plant(FullModel(mech), input_mode="external", sigma={"T1": 0.1, "q1": 1e-3, "gamma1": 1e-4,
                                                             "gamma9": 1.0})


def test_duplicate_channel_names_rejected():
    d = _raw("single_link")
    d["sensors"][1]["name"] = "T1"
    with pytest.raises(MechanismError, match="used twice"):
        mechanism_from_dict(d)


def test_motion_errors_are_motion_errors():
    assert issubclass(MotionError, ValueError)
