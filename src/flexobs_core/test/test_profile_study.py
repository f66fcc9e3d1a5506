"""Offline study on a sensor profile (issue #17): plant streams -> EstimatorCore events."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flexobs_core.estimation.observer import make_observer
from flexobs_core.studies.profile_study import run_profile_study, simulate_profile
from flexobs_core.studies.study import run_study

pytest.importorskip("flexobs_core.reduction.reduced_model")


def test_aligned_profile_study_is_run_study():
    """Same truth bit for bit; the same estimates to round-off: run_study's filter time is
    k * dt in float, the core's (stamp - first stamp) * 1e-9 from integer ns: they differ in
    the last bit at some k (first at k = 12), which moves the estimate by ~1e-11 rad
    (measured 3.9e-11 over 0.6 s).  Bound 1e-7 of each signal's scale, metrics rel 1e-6."""
    a = run_study(make_observer("reduced"), seed=3, duration=1.0, settle=0.2)
    b = run_profile_study(make_observer("reduced"), "aligned", seed=3, duration=1.0, settle=0.2)
    np.testing.assert_allclose(b.t, a.t, rtol=0, atol=1e-12)   # k * dt vs k * 2e6 ns * 1e-9
    for k in a.truth:
        np.testing.assert_array_equal(a.truth[k], b.truth[k])
        scale = np.max(np.abs(a.est[k])) + 1e-12
        np.testing.assert_allclose(b.est[k], a.est[k], rtol=0, atol=1e-7 * scale, err_msg=k)
    for k in a.meas:
        np.testing.assert_array_equal(a.meas[k], b.meas[k])
    for k, v in a.metrics["rms_error"].items():
        assert b.metrics["rms_error"][k] == pytest.approx(v, rel=1e-6), k
    assert b.metrics["nis_mean"] == pytest.approx(a.metrics["nis_mean"], rel=1e-6)
    assert b.metrics["fft_peaks"] == a.metrics["fft_peaks"]
    m = b.metrics
    assert m["sensor_profile"] == "aligned" and m["rates_hz"] == {"angles": 500.0, "curvatures": 500.0,
                                                                  "torques": 500.0}
    assert m["estimates"] == a.t.size == 601 and m["core"]["partial_updates"] == 0


def test_drivers_event_stream_in_stamp_order():
    ev, truth, names = simulate_profile("drivers", duration=0.2, settle=0.0)
    stamps = [e[0] for e in ev]
    assert stamps == sorted(stamps)
    kinds = {k: [e[0] for e in ev if e[1] == k] for k in ("angles", "curvatures", "torques")}
    assert {k: len(v) for k, v in kinds.items()} == {"angles": 201, "curvatures": 100, "torques": 201}
    assert np.all(np.diff(kinds["angles"]) == 1_000_000) and np.all(np.diff(kinds["curvatures"]) == 2_000_000)
    assert kinds["curvatures"][0] - kinds["angles"][0] == 300_000
    assert len(truth) == 301 and names["angles"] == ["q1", "q2", "q3"]


def test_drivers_profile_fused_at_every_stamp():
    """With the asynchronous fusion (#17): an estimate at every angle or curvature stamp
    (1.5 k/s), none lost, no reset; errors within the aligned run's order (seed 0, 1 s motion:
    q1 RMS measured 3.8e-4 (drivers) vs 4.9e-4 rad (aligned) over the full 3.5 s)."""
    b = run_profile_study(make_observer("reduced"), "drivers", seed=0, duration=1.0, settle=0.2)
    m = b.metrics
    assert m["estimates"] == 1201 + 600 and m["core"]["initializations"] == 1
    assert m["core"]["stale_resets"] == 0 and not m["diverged"]
    assert m["estimate_rate_hz"] == pytest.approx(1500.0, rel=0.01)
    assert m["rms_error"]["q1"] < 3.1e-3 / 2     # below half of sigma_q1 (measured ~4e-4)


def _over_seeds(profile, keys, n=10):
    """RMS over n noise seeds of each rms_error key."""
    acc = dict.fromkeys(keys, 0.0)
    for seed in range(n):
        m = run_profile_study(make_observer("reduced"), profile, seed=seed).metrics["rms_error"]
        for k in keys:
            acc[k] += m[k] ** 2
    return {k: float(np.sqrt(v / n)) for k, v in acc.items()}


@pytest.mark.slow
def test_drivers_beat_aligned_over_seeds():
    """Issue #17 acceptance: with the drivers profile (joints + torques 1 kHz, strain 500 Hz
    +0.3 ms) the joint-angle and tip (position) errors are lower than aligned 500 Hz over 10
    seeds.  Measured: q1 3.7e-4 vs 5.2e-4 rad, q2 4.0e-4 vs 5.4e-4, q3 9.7e-4 vs 1.5e-3, tip
    1.9e-4 vs 2.9e-4 m (one seed of ten has q1 above aligned: per seed is not the criterion)."""
    keys = ("q1", "q2", "q3", "tip_position")
    a, d = _over_seeds("aligned", keys), _over_seeds("drivers", keys)
    assert all(d[k] < a[k] for k in keys), (a, d)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the tip *elastic* displacement is worse with drivers (8.1e-6 vs "
                   "6.6e-6 m over 10 seeds; on a common 0.1 ms grid 5.9 vs 5.1 um): a strain update "
                   "0.3 ms from the angle update costs ~15 %, cause open: docs/fusion.md")
def test_drivers_tip_elastic_not_worse_than_aligned():
    keys = ("tip_x", "tip_y")
    a, d = _over_seeds("aligned", keys), _over_seeds("drivers", keys)
    assert all(d[k] <= a[k] for k in keys), (a, d)


@pytest.mark.slow
def test_dropout_profile_estimates_through_both_gaps():
    """Curvatures silent 0.8-1.8 s, torques 2.0-3.0 s: estimates keep coming at the joints'
    rate through both gaps, no re-initialisation, both silences reported."""
    b = run_profile_study(make_observer("reduced"), "dropouts", seed=0)
    m = b.metrics
    assert m["core"]["initializations"] == 1 and m["core"]["stale_resets"] == 0 and not m["diverged"]
    assert m["core"]["stream_silences"] == 2
    for lo, hi in ((0.9, 1.7), (2.1, 2.9)):
        n = np.count_nonzero((b.t >= lo) & (b.t < hi))
        assert n >= 0.95 * 1000 * (hi - lo), (lo, n)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "flexobs_core.studies.cli", "study", *args], capture_output=True,
                          text=True, timeout=600)


def test_cli_study_sensor_profile(tmp_path):
    r = _cli("--sensor-profile", "slow_strain", "--duration", "0.3", "--settle", "0.1", "--json",
             "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["sensor_profile"] == "slow_strain"
    assert m["rates_hz"] == {"angles": 1000.0, "curvatures": 250.0, "torques": 1000.0}
    for k in ("rms_error", "nis_mean", "fft_peaks", "observability_rank_min", "files", "estimates", "parts"):
        assert k in m, k
    assert (tmp_path / "study.json").is_file()


def test_cli_study_bad_profile_one_line_exit_2(tmp_path):
    r = _cli("--sensor-profile", "nope", "--out", str(tmp_path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert r.stderr.startswith("flexobs study: error: sensor profile 'nope'")
    f = tmp_path / "p.yaml"
    f.write_text("joints: {rate_hz: -1}\ncurvatures: {rate_hz: 500}\ntorques: {rate_hz: 500}\n")
    r = _cli("--sensor-profile", str(f), "--out", str(tmp_path))
    assert r.returncode == 2 and "joints.rate_hz: must be > 0" in r.stderr and "Traceback" not in r.stderr
