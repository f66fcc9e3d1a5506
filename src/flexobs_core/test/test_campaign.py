"""Campaign engines and sweep files (issue 19): spec validation, local engine retries, progress,
a small sweep (its noise scaling against the NIS's expectation), and no Dask unless asked."""
import io
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flexobs_core.studies.campaigns.engines import (
    EngineError,
    LocalEngine,
    Outcome,
    Progress,
    make_engine,
)
from flexobs_core.studies.campaigns.run import _plant_sigma, run_spec
from flexobs_core.studies.campaigns.spec import (
    PARAMETERS,
    CampaignSpecError,
    load_spec,
    parse_spec,
    point_id,
)
from flexobs_core.studies.cli import main

SHIPPED = Path(__file__).resolve().parents[1] / "flexobs_core" / "data" / "campaigns"


# ---------------------------------------------------------------- spec
def test_unknown_parameter_is_rejected_naming_it():
    for where, bad, data in (
            ("grid", "payload_fctor", {"seeds": [0], "grid": {"payload_factor": [1.0], "payload_fctor": [1, 2]}}),
            ("fixed", "q_modell", {"seeds": [0], "fixed": {"q_modell": 1e-6}}),
            ("points[1]", "torque", {"seeds": [0], "points": [{"noise_scale": 1.0}, {"torque": "applied"}]})):
        with pytest.raises(CampaignSpecError) as e:
            parse_spec(data, "s.yaml")
        msg = str(e.value)
        assert msg.startswith(f"s.yaml: {where}: unknown parameter {bad!r}"), msg
        assert "payload_factor" in msg  # the known ones are listed


def test_unknown_parameter_on_the_command_line_is_one_line_exit_2(tmp_path, capsys):
    spec = tmp_path / "bad.yaml"
    spec.write_text("seeds: {start: 0, count: 2}\ngrid:\n  payload_factor: [1, 2]\n  sensor_noise: [1, 2]\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flexobs campaign: error: ") and "'sensor_noise'" in err[0], err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("data, item", [
    ({"grid": {"payload_factor": [1]}}, "'seeds' is missing"),
    ({"seeds": {"start": 0, "count": 0}}, "seeds.count"),
    ({"seeds": [0, 0]}, "seeds repeat"),
    ({"seeds": [0], "grid": {"payload_factor": [1.0, -1.0]}}, "grid.payload_factor[1]"),
    ({"seeds": [0], "grid": {"noise_scale": 2.0}}, "grid.noise_scale: must be a non-empty list"),
    ({"seeds": [0], "grid": {"torque_input": ["measured", "estimated"]}}, "grid.torque_input[1]"),
    ({"seeds": [0], "fixed": {"q_model": True}}, "fixed.q_model"),
    ({"seeds": [0], "fixed": {"q_model": 0.0}}, "fixed.q_model: must be a finite number > 0"),
    ({"seeds": [0], "grid": {"mechanism": ["no_such_mechanism"]}}, "mechanism 'no_such_mechanism'"),
    ({"seeds": [0], "sweep": {}}, "unknown key(s) ['sweep']"),
    ({"seeds": [0], "points": [{"noise_scale": 2}, {"noise_scale": 2.0}]}, "point 1 repeats point 0"),
])
def test_bad_spec_names_the_item(data, item):
    with pytest.raises(CampaignSpecError) as e:
        parse_spec(data, "c.yaml", base=Path("/nonexistent"))
    assert item in str(e.value) and str(e.value).startswith("c.yaml"), str(e.value)


def test_grid_points_and_shipped_examples():
    s = parse_spec({"seeds": {"start": 5, "count": 3}, "fixed": {"duration": 1.0},
                    "grid": {"payload_factor": [1, 2], "noise_scale": [0.5, 1, 2]},
                    "points": [{"mechanism": "four_bar"}]}, "x.yaml")
    assert s.seeds == [5, 6, 7]
    assert len(s.points) == 2 * 3 + 1 and all(p["duration"] == 1.0 for p in s.points)
    assert s.points[0] == {"duration": 1.0, "payload_factor": 1.0, "noise_scale": 0.5}
    assert s.varied == ["payload_factor", "noise_scale", "mechanism"]
    assert Path(s.mechanisms["four_bar"]).name == "four_bar.yaml"
    assert s.resolved(s.points[0])["torque_input"] == PARAMETERS["torque_input"].default
    # the id depends on the parameters only (not on the order they were written in)
    assert point_id({"a": 1, "b": 2}) == point_id({"b": 2, "a": 1}) != point_id({"a": 1, "b": 3})
    shipped = sorted(SHIPPED.glob("*.yaml"))
    assert shipped
    for f in shipped:
        sp = load_spec(f)
        assert sp.varied and len(sp.points) >= 2 and sp.seeds


def test_noise_scales_per_sensor_kind():
    from flexobs_core.model.mechanism import load_mechanism
    from flexobs_core.simulation.sensors import noise_sigma
    mech = load_mechanism()
    obs = SimpleNamespace(full=SimpleNamespace(mech=mech))
    p = {k: v.default for k, v in PARAMETERS.items()}
    assert _plant_sigma(obs, "k-six", p) is None       # all 1: the plant's own default
    base = noise_sigma(mech)
    p.update(noise_scale=2.0, noise_scale_curvature=0.5)
    s = _plant_sigma(obs, "k-six", p)
    kind = {a.name: "torque" for a in mech.actuators} | {x.name: x.type for x in mech.sensors}
    assert set(s) == set(base) and {"torque", "angle", "curvature"} <= set(kind.values())
    for n, v in s.items():
        assert v == pytest.approx(base[n] * (1.0 if kind[n] == "curvature" else 2.0), rel=1e-15)


# ---------------------------------------------------------------- engines
def _dies_once(marker: str, value: int) -> dict:
    """A worker function whose first call kills its own process (a lost worker)."""
    if not os.path.exists(marker):
        Path(marker).write_text("x")
        os._exit(9)
    return {"value": value * value}


def _raises(value: int) -> dict:
    raise ValueError(f"bad value {value}")


def test_local_engine_retries_a_lost_worker_and_reports_a_raising_run(tmp_path):
    marker = str(tmp_path / "died")
    tasks = [(f"t{i}", (marker, i)) for i in range(4)]
    with LocalEngine(workers=2) as eng:
        got = {o.key: o for o in eng.run(_dies_once, tasks)}
    assert sorted(got) == ["t0", "t1", "t2", "t3"]
    assert all(o.error is None and o.result == {"value": int(k[1]) ** 2} for k, o in got.items())
    assert max(o.attempts for o in got.values()) == 2          # the lost ones went to a fresh pool
    with LocalEngine(workers=1) as eng:
        (o,) = list(eng.run(_raises, [("r", (3,))]))
    assert o.result is None and o.attempts == 1 and o.error == "ValueError: bad value 3"


def test_engine_options_are_checked():
    with pytest.raises(EngineError, match="--scheduler needs --engine dask"):
        make_engine("local", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(EngineError, match="--workers sizes a LocalCluster"):
        make_engine("dask", workers=2, scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(EngineError, match="--workers must be >= 1"):
        make_engine("local", workers=0)
    with pytest.raises(EngineError, match="--engine must be one of"):
        make_engine("slurm")


def test_progress_plain_lines_off_a_terminal():
    buf = io.StringIO()
    pr = Progress(20, stream=buf, tty=False)
    pr.update()
    for i in range(20):
        pr.update(Outcome(f"k{i}", None if i == 3 else {}, "x" if i == 3 else None, 2 if i == 5 else 1))
    pr.close()
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue()
    assert 2 <= len(lines) <= 12, lines          # at most one per 10 % (and the first and last)
    assert lines[-1].split()[:7] == ["20/20", "runs", "failed", "1", "retried", "1", lines[-1].split()[6]]
    assert "ETA" in lines[-1]
    tty = io.StringIO()
    pt = Progress(4, stream=tty, tty=True)
    pt.update(Outcome("a", {}, None))
    assert tty.getvalue().startswith("\r  [") and "1/4 runs" in tty.getvalue()


def test_nothing_of_dask_is_imported_unless_asked():
    code = ("import sys\n"
            "from flexobs_core.studies import cli, sensitivity\n"
            "from flexobs_core.studies.campaigns import engines, run, spec\n"
            "cli.build_parser()\n"
            "engines.make_engine('dask')\n"          # built, not entered: nothing started
            "with engines.make_engine('local', workers=1) as e:\n"
            "    assert [o.result for o in e.run(abs, [('a', (-2,))])] == [2]\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed'))\n"
            "print(bad)\n"
            "sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# ---------------------------------------------------------------- a small sweep
def test_small_campaign_runs_resumes_and_scales_the_nis_with_the_noise(tmp_path):
    spec = tmp_path / "noise.yaml"
    spec.write_text("name: noise\nseeds: {start: 0, count: 2}\nfixed: {duration: 0.8, settle: 0.1}\n"
                    "grid:\n  noise_scale: [1.0, 2.0]\n")
    sp = load_spec(spec)
    out = tmp_path / "out"
    s = run_spec(sp, out, LocalEngine(2), progress=False)
    assert s["runs_computed"] == 4 and not s["failed"]
    assert sorted(p.name for p in out.iterdir()) == ["plot_noise_scale.png", "runs", "summary.csv", "summary.json"]
    assert len(list((out / "runs").glob("*.json"))) == 4
    rows = {r["params"]["noise_scale"]: r for r in s["points"]}
    assert all(r["runs"] == 2 and r["diverged"] == 0 for r in rows.values())
    # The observer's R keeps the nominal sigma: with the plant's noise x k the innovation
    # (dominated by the measurement noise, HPH' << R once converged) has k^2 x its covariance,
    # so the mean NIS grows ~ k^2 = 4 (measured 3.97 on the 3 s motion); margin for the
    # state-error part of the innovation, which does not scale with the sensors' noise.
    ratio = rows[2.0]["nis_mean"] / rows[1.0]["nis_mean"]
    assert 3.0 < ratio < 4.6, ratio
    # more noise, larger tip error (eq. 21's mu), far from the 2x of the noise itself
    assert rows[2.0]["mu"]["tip_x"] > 1.3 * rows[1.0]["mu"]["tip_x"]
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith("index,point,noise_scale,runs,diverged,failed,nis_mean,mu_tip_x") and len(csv) == 3
    again = run_spec(sp, out, LocalEngine(2), resume=True, progress=False, plots=False)
    assert again["runs_computed"] == 0
    assert json.dumps(again["points"], sort_keys=True) == json.dumps(s["points"], sort_keys=True)


def test_scale_one_is_the_plain_study(tmp_path):
    """noise_scale 1 (sigma None) and a neighbouring scale differ only by the noise: the same
    seed at scale 1 reproduces the sensitivity run of payload 1 exactly (same code path)."""
    from flexobs_core.studies.campaigns.run import run_point
    from flexobs_core.studies.sensitivity import run_one
    p = {k: v.default for k, v in PARAMETERS.items()} | {"duration": 0.6, "settle": 0.1}
    a = run_point(p, None, 3)
    b = run_one(1.0, 3, 0, None, 0.6, 0.1)
    assert a["seed"] == b["seed"] == 3
    for q, v in b["eq21"].items():
        assert np.isclose(a["eq21"][q]["mu"], v["mu"], rtol=1e-12, atol=0), q


def test_workers_with_other_code_are_refused():
    """An existing cluster whose workers run another flexobs_core (or numpy) is refused in one
    line: their numbers would not be this checkout's."""
    from flexobs_core.studies.campaigns import worker_probe
    from flexobs_core.studies.campaigns.engines import DaskEngine
    mine = worker_probe()
    eng = DaskEngine("tcp://10.0.0.5:8786")
    eng.client = SimpleNamespace(run=lambda fn: {"tcp://a:1": fn(), "tcp://b:2": {**mine, "flexobs_core": "0" * 16}})
    with pytest.raises(EngineError, match=r"1 of 2 workers of tcp://10.0.0.5:8786 differ from this client "
                                          r"\(e.g. tcp://b:2"):
        eng._check_workers()
    eng.client = SimpleNamespace(run=lambda fn: {"tcp://a:1": fn()})
    eng._check_workers()   # the same code: accepted
