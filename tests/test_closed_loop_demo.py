"""`./flexobs demo --closed-loop` (issue 9): the JSON contract, offline and live over ROS.

Offline (no ROS, deterministic): keys `open_loop` / `closed_loop` with the two metrics, the
figure written.  Live (slow): plant + estimator + controller, then the open loop, each for the
whole motion + settle, the closed loop in lock-step (deterministic whatever the load): every
sample answered and the numbers those of the offline run with the same seed.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("tip_tracking_rms_m", "tip_residual_vibration_rms_m")


def _run(args, tmp_path, timeout):
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "flexobs_bringup.demo", "--closed-loop", "--json",
                        "--log-dir", str(tmp_path / "logs"), "--png", str(tmp_path / "cl.png"), *args],
                       capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)
    return r


def test_offline_closed_loop_json_and_figure(tmp_path):
    r = _run(["--offline", "--motion", "1.0", "--settle", "1.0"], tmp_path, 600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    for k in ("open_loop", "closed_loop"):
        for m in KEYS:
            assert res[k][m] > 0, (k, m)
        assert res[k]["samples"] == 1001
    assert res["residual_reduction_percent"] >= 50.0
    assert (tmp_path / "cl.png").stat().st_size > 10_000
    assert "open_loop" in r.stderr and "closed_loop" in r.stderr   # the summary


def test_bad_arguments_exit_2(tmp_path):
    r = _run(["--motion", "-1"], tmp_path, 120)
    assert r.returncode == 2 and "--motion" in r.stderr
    r = _run(["--realtime-priority", "99"], tmp_path, 120)
    assert r.returncode == 2 and "--realtime-priority" in r.stderr
    r = _run(["--payload-factor", "-0.5"], tmp_path, 120)
    assert r.returncode == 2 and "--payload-factor" in r.stderr
    r = _run(["--run-in", "-1"], tmp_path, 120)
    assert r.returncode == 2 and "--run-in" in r.stderr


def test_offline_payload_mismatch_changes_only_the_plant(tmp_path):
    """--payload-factor: the truth's payload only (the controller and observer keep the nominal
    model): the open loop, which feeds the nominal computed torques, misses the path by far
    more than with the nominal payload (0.341 mm)."""
    r = _run(["--offline", "--motion", "1.0", "--settle", "0.5", "--payload-factor", "1.2"],
             tmp_path, 600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert res["open_loop"]["tip_tracking_rms_m"] > 5e-3
    assert res["closed_loop"]["tip_tracking_rms_m"] < res["open_loop"]["tip_tracking_rms_m"]


@pytest.mark.slow
def test_live_closed_loop_over_ros(tmp_path):
    """Live, lock-step (the demo's default): every sample answered, and the result is the
    offline closed_loop_run's with the same seed (same models, same latency, same noise)."""
    domain = 60 + os.getpid() % 40
    r = _run(["--motion", "1.0", "--settle", "1.0", "--domain-id", str(domain)], tmp_path, 900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    assert res["pacing"] == "lockstep" and res["torque_input"] == "applied"
    for k in ("open_loop", "closed_loop"):
        assert res[k]["samples"] == 1001, (k, res[k]["samples"])
        for m in KEYS:
            assert res[k][m] > 0
    c = res["closed_loop"]
    assert c["commands"] >= 1000 and c["nan_commands"] == 0   # the last answer may come after the stop
    assert "missed 0 " in c["plant_summary"], c["plant_summary"]
    assert res["open_loop"]["tip_tracking_rms_m"] < 1e-3           # the plant's own reference
    off = _run(["--offline", "--motion", "1.0", "--settle", "1.0", "--log-dir", str(tmp_path / "off")],
               tmp_path, 600)
    assert off.returncode == 0, off.stderr[-2000:]
    o = json.loads(off.stdout)
    # (the offline residual uses a 1 s window, the live one min(1 s, settle): tracking compared)
    for k in ("open_loop", "closed_loop"):
        m = "tip_tracking_rms_m"
        assert res[k][m] == pytest.approx(o[k][m], rel=0.02), (k, m, res[k][m], o[k][m])
    assert c["tip_tracking_rms_m"] < res["open_loop"]["tip_tracking_rms_m"]
    assert c["tip_residual_vibration_rms_m"] <= 0.5 * res["open_loop"]["tip_residual_vibration_rms_m"]
    print(json.dumps({k: {m: res[k][m] for m in KEYS} for k in ("open_loop", "closed_loop")}))


def test_analyse_starts_the_metrics_after_the_run_in():
    """analyse(run_in=...): the run-in's samples (at rest) only give run_in_max_motion_m; the
    path is compared from the motion's start, t = stamp - first stamp - run_in."""
    from types import SimpleNamespace

    import numpy as np

    from flexobs_bringup.closed_loop import analyse
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.trajectory import ReferenceMotion

    ref = ReferenceMotion(FullModel(), duration=1.0)
    s0, dt = 10**18, 2_000_000
    truth, tip = {}, {}
    for k in range(50 + 501):                       # 0.1 s at rest, then 1 s along the path
        t = max(0.0, (k - 50) * 2e-3)
        truth[s0 + k * dt] = ([0.0] * 3, [0.0, 0.0])
        tip[s0 + k * dt] = tuple(ref.tip(t) + (1e-4 if k >= 50 else 0.0))  # 0.1 mm off the path
    rec = SimpleNamespace(truth=truth, tip=tip, est={})
    out = analyse(rec, ref, window=0.5, run_in=0.1)
    assert out["samples"] == 501 and out["run_in_max_motion_m"] == 0.0
    assert abs(out["tip_tracking_rms_m"] - np.sqrt(2) * 1e-4) < 1e-9
    assert abs(out["duration_s"] - 1.0) < 1e-9
    shifted = analyse(rec, ref, window=0.5)         # without the run-in: 0.1 s behind the path
    assert shifted["tip_tracking_rms_m"] > 10 * out["tip_tracking_rms_m"]
