"""./flexobs tune on the sample bag (issue #20): the files it writes are a working estimator
configuration (read back as the node reads them, re-estimating to the search's best), the
report and PNGs, one-line errors with exit 2."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from flexobs_estimator import bag_tune
from flexobs_estimator.bag_reestimate import load_params

BAG = Path(__file__).resolve().parents[3] / "bags" / "semicircle_3s"


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = bag_tune.main([str(BAG), "--out", str(out), "--tune", "sigma_scale_curvatures",
                            "--budget", "4", "--json", "--quiet"])
    return rc, out, buf.getvalue()


def test_the_node_runs_the_tuned_file(tuned, tmp_path):
    """The estimator node's own code (parameter declaration and validation, CDR parsing, the
    core: ./flexobs reestimate) takes the written file and gives the tuned filter's NIS."""
    from flexobs_estimator.bag_reestimate import reestimate
    rc, out, stdout = tuned
    rep = json.loads(stdout)
    summary = reestimate(BAG, tmp_path / "re", load_params(str(out / "estimator.yaml")))
    assert summary["samples_estimated"] == 1501 and not any(summary["damage"].values())
    # the node's running mean includes the burn-in the criterion leaves out: a few % apart
    assert summary["status"]["nis_mean"] == pytest.approx(rep["verified"]["nis_mean"], rel=0.1)


def test_tune_writes_a_working_configuration(tuned):
    rc, out, stdout = tuned
    assert rc == 0
    rep = json.loads(stdout)
    assert rep == json.loads((out / "tune.json").read_text())
    assert rep["parts"] == {"angles": 1501, "curvatures": 1501, "torques": 1501, "undecodable": 0}
    assert rep["tuned"] == ["sigma_scale_curvatures"] and rep["evaluations"] <= 4
    # the files, read back as the node reads them, re-estimate the bag to the search's best J
    assert rep["verified"]["ok"], rep["verified"]
    params = load_params(str(out / "estimator.yaml"))
    shipped = load_params(None)
    scale = rep["best"]["values"]["sigma_scale_curvatures"]
    assert params["mechanism"] == str((out / "mechanism.yaml").resolve())
    assert params["sigma_scale_R"] == 1.0
    for k in ("gate", "frame_id", "q_model", "q_model_rigid", "max_gap", "sensor_qos_depth"):
        assert params[k] == shipped[k], k            # untouched: as the start (shipped) file
    from flexobs_core.estimation.config import EstimatorConfig
    core, node = bag_tune.split_params(params)
    EstimatorConfig.from_dict(core).validate()
    mech = yaml.safe_load((out / "mechanism.yaml").read_text())
    from flexobs_core.model.mechanism import DEFAULT_MECHANISM
    orig = yaml.safe_load(DEFAULT_MECHANISM.read_text())
    so = {s["name"]: s["sigma"] for s in orig["sensors"]}
    for s in mech["sensors"]:
        want = so[s["name"]] * (scale if s["type"] == "curvature" else 1.0)
        assert s["sigma"] == pytest.approx(want, rel=1e-12), s["name"]
    for f in rep["files"]["png"]:
        assert Path(f).read_bytes()[:4] == b"\x89PNG"
    # the report's NIS statistics: the sample bag is nominal (Table 3 noise, seed 0)
    assert 0.8 <= rep["best"]["nis_ratio"] <= 1.25


@pytest.mark.slow
def test_gain_only_criterion_ends_consistent_and_verified(tmp_path, capsys):
    """--criterion pem: the angle scale is the level (not searched), the best set is scaled to
    NIS = m; the written files re-estimate the bag to the search's best pem."""
    rc = bag_tune.main([str(BAG), "--out", str(tmp_path / "o"), "--tune", "q_model,sigma_scale_angles",
                        "--budget", "4", "--criterion", "pem", "--json", "--quiet"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["criterion_name"] == "pem" and rep["tuned"] == ["sigma_scale_angles", "q_model"]
    assert rep["verified"]["ok"], rep["verified"]
    assert rep["best"]["nis_ratio"] == pytest.approx(1.0, abs=0.03)
    assert set(rep["best"]["criteria"]) >= {"likelihood", "pem", "whiteness"}


@pytest.mark.slow
def test_als_writes_a_verified_configuration(tmp_path, capsys):
    """--criterion als (one fit, the two sensor scales): the report carries the fit, the written
    files re-estimate the bag to the best's J; the sample bag is nominal (Table 3 noise): the
    scales found within 10 % of 1 (measured: see docs/tuning.md)."""
    rc = bag_tune.main([str(BAG), "--out", str(tmp_path / "o"), "--tune",
                        "sigma_scale_angles,sigma_scale_curvatures", "--criterion", "als",
                        "--iterations", "1", "--lags", "5", "--json", "--quiet"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["criterion_name"] == "als" and rep["als"]["iterations"] == 1 and rep["als"]["lags"] == 5
    assert rep["verified"]["ok"], rep["verified"]
    for k in ("sigma_scale_angles", "sigma_scale_curvatures"):
        assert rep["best"]["values"][k] == pytest.approx(1.0, rel=0.10)
    assert 0.8 <= rep["best"]["nis_ratio"] <= 1.25


@pytest.mark.parametrize("argv, msg", [
    (["/nonexistent/bag"], "no bag at /nonexistent/bag"),
    ([str(BAG), "--tune", "q_model,bogus"], "--tune: unknown parameter(s) bogus"),
    ([str(BAG), "--budget", "3"], "--budget must be >= 7 for 5 parameters"),
    ([str(BAG), "--budget", "0"], "argument --budget: must be >= 1"),
    ([str(BAG), "--params", "/nonexistent.yaml"], "no parameter file /nonexistent.yaml"),
    ([str(BAG), "--burn-in", "-1"], "argument --burn-in: must be a finite number >= 0"),
    ([str(BAG), "--criterion", "ml"], "argument --criterion: invalid choice"),
    ([str(BAG), "--lags", "-1"], "argument --lags: must be >= 0"),
    ([str(BAG), "--iterations", "0"], "argument --iterations: must be >= 1"),
])
def test_errors_are_one_line_exit_2(argv, msg, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        raise SystemExit(bag_tune.main([*argv, "--out", str(tmp_path / "o")]))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("flexobs tune: error: ") and msg in err, err
    assert not (tmp_path / "o").exists()


def test_bad_params_are_named(tmp_path, capsys):
    p = tmp_path / "p.yaml"
    p.write_text("q_model: -1.0\n")
    rc = bag_tune.main([str(BAG), "--params", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "parameter 'q_model'" in err and len(err.splitlines()) == 1, err


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        bag_tune.main(["--help"])
    assert e.value.code == 0
    assert "--budget" in capsys.readouterr().out
