"""Issue #16: ``./flexobs synth MECH.yaml`` (flexobs_core.studies.synth), observer synthesis in one command.

Short consistency runs (0.6 s of the motion at its own speed: 300 samples) on the shipped
four-bar and single link: the issue's criteria hold, the JSON keys, the parameter files load,
name the mechanism and give the live estimator the settings that were checked; a failed
criterion is exit 1 naming it; bad input is one line, exit 2.
"""
import contextlib
import dataclasses
import io
import json
from pathlib import Path

import pytest
import yaml

from flexobs_core.estimation.config import EstimatorConfig, make_core_observer
from flexobs_core.model.mechanism import DATA_DIR, load_mechanism
from flexobs_core.studies import cli, synth

KEYS = {"modes_hz", "reduction", "observability_rank", "state_dim", "predictor", "predictor_cost_ms",
        "consistency", "criteria", "failed", "ok"}
RUN_S = "0.6"   # the quintic motions' first peak of acceleration and speed lie inside it


def _run(capsys, *argv):
    rc = cli.main(["synth", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _params(path):
    return yaml.safe_load(Path(path).read_text())["/**"]["ros__parameters"]


@pytest.fixture(scope="module")
def four_bar(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth4")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):   # module scope: one run for two tests (capsys is per test)
        rc = cli.main(["synth", str(DATA_DIR / "four_bar.yaml"), "--duration", RUN_S, "--out", str(out),
                       "--json"])
    return rc, json.loads(buf.getvalue()), out


def test_four_bar_criteria_keys_and_files(four_bar):
    rc, rep, out = four_bar
    assert rc == 0 and rep["ok"] and rep["failed"] == [], rep["failed"]
    assert KEYS <= set(rep)
    mech = load_mechanism(DATA_DIR / "four_bar.yaml")
    c = rep["consistency"]
    assert c["samples"] == 300 and c["measurement_dim"] == 3 and not c["diverged"]
    assert 0.5 <= c["nis_per_dim"] <= 2.0
    assert set(c["joints"]) == {"q1"} and c["joints"]["q1"]["rms_error_rad"] < c["joints"]["q1"]["sigma_rad"]
    assert c["tip_elastic_rms_error_m"] <= 0.3 * c["tip_elastic_rms_true_m"]
    assert c["tip_elastic_rms_true_m"] > 0
    # the report's numbers are the model's, not copies of constants
    assert rep["modes_hz"][0] == pytest.approx(35.85, abs=0.01)          # four_bar.md
    r = rep["reduction"]
    assert r["r"] == r["n_masters"] + r["n_interior"] and rep["state_dim"] == 2 * r["r"]
    assert len(r["table"]) == sum(f < r["band_hz"] for f in rep["modes_hz"])
    assert r["nco_min_path"] >= 0.99 and r["eps_f_max_path_percent"] <= 2.0
    assert 1 <= rep["observability_rank"] <= rep["state_dim"]
    assert len(rep["observability_ranks"]) == rep["observability_configurations"] > 1
    p = rep["predictor"]
    assert p["method"] == "rk4" and p["omega_max_h"] <= 2.0 < p["limit"]
    assert p["h_s"] * p["substeps"] == pytest.approx(p["dt_s"])
    assert rep["predictor_cost_ms"] > 0
    # the files: the shipped ones, the mechanism's absolute path, the chosen settings
    assert sorted(x.name for x in out.iterdir()) == ["estimator.yaml", "plant.yaml", "synth.json"]
    assert json.loads((out / "synth.json").read_text())["consistency"] == c
    path = str((DATA_DIR / "four_bar.yaml").resolve())
    plant, est = _params(out / "plant.yaml"), _params(out / "estimator.yaml")
    assert plant["mechanism"] == path == est["mechanism"] and load_mechanism(path).name == mech.name
    assert est["n_substeps"] == p["substeps"] and est["predictor"] == "rk4"
    shipped = _params(synth._shipped_config("flexobs_plant", "plant.yaml"))
    assert set(plant) == set(shipped)
    assert {k for k in plant if plant[k] != shipped[k]} == {"mechanism"}   # joint motion: its own


def test_written_estimator_yaml_is_an_estimator_config(four_bar):
    """Every EstimatorConfig field of the file (same names) builds the live estimator's
    observer, and that observer runs the predictor the consistency run checked."""
    _, rep, out = four_bar
    est = _params(out / "estimator.yaml")
    names = {f.name for f in dataclasses.fields(EstimatorConfig)}
    cfg = EstimatorConfig.from_dict({k: v for k, v in est.items() if k in names})
    cfg.validate()
    assert cfg.mechanism == rep["file"] and cfg.n_substeps == rep["predictor"]["substeps"]
    obs = make_core_observer(cfg)
    assert obs.predictor_detail == rep["predictor"]["detail"] and obs.nz == rep["state_dim"]


def test_single_link_criteria_hold(capsys, tmp_path):
    rc, out, err = _run(capsys, str(DATA_DIR / "single_link.yaml"), "--duration", RUN_S, "--out",
                        str(tmp_path))
    assert rc == 0, out + err
    lines = out.splitlines()
    assert lines[-3] == "ok" and all(f"[ok] {d}" in out for d in synth.CRITERIA.values())
    assert f"--estimator-params {tmp_path / 'estimator.yaml'}" in lines[-1]
    rep = json.loads((tmp_path / "synth.json").read_text())
    assert rep["ok"] and rep["consistency"]["joints"]["q1"]["ratio"] < 1.0
    assert _params(tmp_path / "estimator.yaml")["mechanism"] == str((DATA_DIR / "single_link.yaml").resolve())


def test_defaults_file_and_a_failed_criterion(capsys, tmp_path, monkeypatch):
    """A single link without motion: and noise (the defaults apply: excursion, encoder step); a
    tip criterion no filter meets (error <= 1e-6 x the signal) is exit 1 and named."""
    d = yaml.safe_load((DATA_DIR / "single_link.yaml").read_text())
    d.pop("motion")
    for ch in d["sensors"] + d["actuators"]:
        ch.pop("sigma", None)
    f = tmp_path / "bare.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    monkeypatch.setattr(synth, "TIP_RATIO_MAX", 1e-6)
    rc, out, err = _run(capsys, str(f), "--duration", "0.4", "--json")
    assert rc == 1, err
    rep = json.loads(out)
    assert rep["failed"] == ["tip_elastic_error_ratio"] and not rep["ok"]
    assert rep["consistency"]["joints"]["q1"]["sigma_rad"] == pytest.approx(2 * 3.141592653589793 / 4096)
    assert "files" not in rep
    assert synth.format_report(rep).splitlines()[-1] == (
        f"NOT ok: {synth.CRITERIA['tip_elastic_error_ratio']} failed")


def test_semicircle_plant_settings_are_the_files():
    """The plant node takes a semicircle's radius and duration from its parameters: the written
    plant.yaml carries the file's (two-link arm: 0.1 m, 1.5 s, not the six-bar's defaults)."""
    mech = load_mechanism(DATA_DIR / "two_link_arm.yaml")
    vals = synth.plant_params(mech)
    assert vals["motion_radius"] == mech.motion["radius"] == 0.1
    assert vals["motion_duration"] == mech.motion["duration"] == 1.5
    src = synth._shipped_config("flexobs_plant", "plant.yaml")
    got = yaml.safe_load(synth._set_params(src.read_text(), vals, "x"))["/**"]["ros__parameters"]
    assert {k: got[k] for k in vals} == vals
    with pytest.raises(ValueError, match="no single 'nonexistent:' line"):
        synth._set_params(src.read_text(), {"nonexistent": 1}, "x")


def _err(capsys, *argv):
    rc, out, err = _run(capsys, *argv)
    assert rc == 2 and out == "", (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexobs synth: error: "), err
    return lines[0]


def test_bad_input_is_one_line_exit_2(capsys, tmp_path):
    d = yaml.safe_load((DATA_DIR / "four_bar.yaml").read_text())
    d["sensors"][1]["sigma"] = -1.0
    f = tmp_path / "mech.yaml"
    f.write_text(yaml.safe_dump(d, sort_keys=False))
    line = _err(capsys, str(f), "--out", str(tmp_path / "o"))
    assert "mech.yaml" in line and "gamma_coupler" in line and "sigma" in line
    assert not (tmp_path / "o").exists()
    line = _err(capsys, str(tmp_path / "missing.yaml"))
    assert "missing.yaml" in line and "not found" in line
    line = _err(capsys, str(DATA_DIR / "four_bar.yaml"), "--duration", "0")
    assert "--duration" in line
